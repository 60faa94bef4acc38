"""Checks of user-given name lists (reference families, plant draws, controllers)."""
from __future__ import annotations

from ..sim import controllers


def check_names(what: str, noun: str, names, allowed) -> tuple:
    """A non-empty tuple of distinct names from ``allowed``, or ValueError saying which is wrong."""
    names = tuple(names)
    if not names:
        raise ValueError(f"{what}: give at least one of {list(allowed)}")
    for n in names:
        if n not in allowed:
            raise ValueError(f"unknown {noun} {n!r}; choose from {list(allowed)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{what}: each {noun} at most once, got {list(names)}")
    return names


def check_controllers(what: str, names) -> tuple:
    """Distinct registered controller names (``anfc_jax.sim.controllers.names()``), in registry order."""
    allowed = controllers.names()
    names = check_names(what, "controller", names, allowed)
    return tuple(c for c in allowed if c in names)
