"""Checks of user-given name lists (reference families, plant draws, controllers)."""
from __future__ import annotations

from ..config.fields import check_names
from ..sim import controllers

__all__ = ["check_controllers", "check_names"]


def check_controllers(what: str, names) -> tuple:
    """Distinct registered controller names (``anfc_jax.sim.controllers.names()``), in registry order."""
    allowed = controllers.names()
    names = check_names(what, "controller", names, allowed)
    return tuple(c for c in allowed if c in names)
