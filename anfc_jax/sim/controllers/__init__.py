"""The controller registry: one entry per controller, and every list of names derives from it.

An entry carries the controller's name, its pure ``init`` / ``step`` pair, the preset table
its parameters live in, how those parameters are built from a preset, whether it has
funnels of its own, and how its state is split component-wise for the scan carry (and
joined again around ``step``). Adding a controller means writing its module next to
``dsc.py`` / ``pid.py`` and one ``register(...)`` call below; the preset schema, the CLIs,
compare, sweep and tuning read names and tables from here.

The preset argument of ``from_preset`` is duck-typed (attributes ``anfc``, ``anc``, ``pid``,
``esn``, ``model``): the simulator does not import the configuration layer above it.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from ..esn import make_esn
from ..params import REF_FF, SWITCHES, DSCParams
from . import dsc, pid
from .base import Controller, Info, Measurement


def _identity(state):
    return state


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str  # "anfc"
    law: Controller  # the (init, step) pair
    section: str  # preset table of its parameters ("anfc", "anc", "pid")
    from_preset: Callable  # preset -> parameter pytree
    description: str
    own_funnel: bool = False  # its surfaces 2..4 have funnels of its own (tuning barrier, violations)
    dsc: bool = False  # a DSC design (CTDs, ESN, nominal model; cascade start for tuning)
    split: Callable = _identity  # state -> scan-carry form
    join: Callable = _identity  # scan-carry form -> state

    # the pair, under the names the rollout uses
    @property
    def init(self):
        return self.law.init

    @property
    def step(self):
        return self.law.step


def dsc_params(preset, which: str) -> DSCParams:
    """DSC parameters of ``which`` ("anfc" or "anc") from a preset.

    ANC has no funnel: it carries the ANFC funnel fields only so both share one pytree type.
    """
    s = getattr(preset, which)
    e = preset.esn
    f = preset.anfc
    return DSCParams(
        k=np.array(s.k, float), lam=np.array(s.lam, float), m=np.array(s.m, float),
        phi0=np.array(f.phi0, float), phiinf=np.array(f.phiinf, float), a=np.array(f.a, float),
        gamma=np.array(s.gamma, float), sigma=np.array(s.sigma, float),
        rec_eps=float(f.rec_eps), rec_tau=float(f.rec_tau), aw=float(s.aw), adapt_gate=float(s.adapt_gate),
        brake=float(f.brake), brake_gate=float(f.brake_gate),
        adapt_leak=float(f.adapt_leak), inner_floor=float(f.inner_floor), brake_ahead=float(f.brake_ahead), ff=float(REF_FF.index(s.ref_ff)),
        esn=make_esn(e.n, e.seed, e.rho, e.input_gain, e.input_scale, e.C, e.leak), model=preset.model)


def dsc_switches(preset) -> dict:
    """{name: (ANFC's value, ANC's)} of the DSC laws' static switches (``params.SWITCHES``) in ``preset``:
    ``rollout.narrow(..., switches=)`` where the params will be traced (the tuner), so that a switch is left
    out only where both DSC controllers have it at 0."""
    both = dsc_params(preset, "anfc"), dsc_params(preset, "anc")
    return {name: tuple(getattr(p, name) for p in both) for name in SWITCHES}


REGISTRY: dict[str, Entry] = {}


def register(entry: Entry) -> Entry:
    if entry.name in REGISTRY:
        raise ValueError(f"controller {entry.name!r} is registered twice")
    REGISTRY[entry.name] = entry
    return entry


register(Entry("anfc", dsc.ANFC, "anfc", lambda p: dsc_params(p, "anfc"),
               "adaptive neural funnel control (DSC + funnels + CTDs + ESN)", own_funnel=True, dsc=True,
               split=dsc.split_state, join=dsc.join_state))
register(Entry("anc", dsc.ANC, "anc", lambda p: dsc_params(p, "anc"),
               "the same design without the funnel", dsc=True, split=dsc.split_state, join=dsc.join_state))
register(Entry("pid", pid.PID, "pid", lambda p: p.pid, "PID on the load angle with anti-windup"))


def names() -> tuple:
    """Registered controller names, in registration order (the order of every table)."""
    return tuple(REGISTRY)


def get(name) -> Entry:
    """The entry of a controller name (an Entry is returned as it is)."""
    if isinstance(name, Entry):
        return name
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"controller must be one of {list(REGISTRY)}, got {name!r}") from None


def check(name, where: str = "controller") -> str:
    """``name`` if registered, else ValueError naming ``where``."""
    if name not in REGISTRY:
        raise ValueError(f"{where} must be one of {list(REGISTRY)}, got {name!r}")
    return name


__all__ = ["Controller", "Entry", "Info", "Measurement", "REGISTRY", "check", "dsc_params", "get", "names",
           "register"]
