"""The options of one tuning job, their validation, and the fingerprint a checkpoint keeps.

``TuneConfig`` is what ``anfc-tune`` parses into (one field per option, same defaults);
``validate`` checks all of it once and builds the frozen pieces the stages use
(``Setup``: preset, parameter space, loss and Adam configuration). ``fingerprint`` is the
part of a configuration that changes the optimisation; a checkpoint written under another
fingerprint is refused on ``--resume``.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Optional

from anfc_jax.config import presets
from anfc_jax.sim import controllers

from . import space as space_mod
from .loss import LossConfig, parse_weights
from .optimize import AdamConfig

# Adam rate in log-units per controller, measured (docs/tuning.md): ANFC's stiff cascade
# needs small relative steps (0.05 left the funnels on held-out runs); PID needs large moves.
DEFAULT_LR = {"anfc": 0.02, "anc": 0.05, "pid": 0.1}
FALLBACK_LR = 0.05  # a registered controller without a measured rate

# Version of the batch generator and checkpoint layout, part of the fingerprint: a checkpoint
# of an older version (other training batch) is refused instead of silently resumed.
FORMAT = 2


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    preset: str = "paper"
    controller: str = "anfc"
    params: Optional[str] = None  # None: space.DEFAULT_PARAMS[controller]
    bounds: str = ""
    steps: int = 150
    batch: int = 8
    horizon: float = 4.0  # s, training horizon
    lr: Optional[float] = None  # None: DEFAULT_LR[controller]
    schedule: str = "cosine"
    clip: float = 1.0
    patience: int = 40
    seed: int = 0
    dtype: str = "float64"
    init: str = "auto"  # auto | start | cascade
    global_stage: str = "none"  # none | cmaes
    global_generations: int = 20
    optimizer: str = "adam"  # adam | cmaes
    popsize: int = 16
    cmaes_sigma: float = 0.5  # log-units (local); the global stage uses 2
    weights: str = ""
    tracking: str = "rms"
    aggregate: str = "mean"
    cvar_alpha: float = 0.25
    perturb: float = 0.1  # ± fraction of the plant draws
    segment: int = 0  # samples per checkpoint segment (0 = one level)
    truncate: float = 0.0  # s, truncated-backprop window (0 = full horizon)
    # not part of the fingerprint (they do not change the optimisation):
    checkpoint_every: int = 10
    holdout: int = 256
    holdout_horizon: float = 10.0  # s
    baseline: bool = False
    tighten: bool = False
    tighten_factor: float = 0.85
    tighten_steps: int = 30
    figures: bool = True

    def replace(self, **kw) -> "TuneConfig":
        return dataclasses.replace(self, **kw)


REPORT_ONLY = ("checkpoint_every", "holdout", "holdout_horizon", "baseline", "tighten", "tighten_factor",
               "tighten_steps", "figures")

CHOICES = {"init": ("auto", "start", "cascade"), "global_stage": ("none", "cmaes"),
           "optimizer": ("adam", "cmaes"), "tracking": ("rms", "iae"),
           "aggregate": ("mean", "cvar", "worst"), "schedule": ("cosine", "constant"),
           "dtype": ("float64", "float32")}


@dataclasses.dataclass(frozen=True)
class Setup:
    """A validated job: the options and the frozen pieces built from them."""

    cfg: TuneConfig
    preset: presets.Preset
    space: space_mod.ParamSpace
    lc: LossConfig
    adam: AdamConfig


def _flag(name: str) -> str:
    return "--" + {"global_stage": "global"}.get(name, name).replace("_", "-")


def _check_numbers(c: TuneConfig, lr: float) -> None:
    for name in ("steps", "batch", "popsize", "checkpoint_every", "holdout"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{_flag(name)} must be an integer >= 1, got {v!r}")
    for name in ("segment", "patience", "global_generations", "tighten_steps"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{_flag(name)} must be an integer >= 0, got {v!r}")
    for name in ("horizon", "lr", "clip", "holdout_horizon", "cmaes_sigma"):
        v = lr if name == "lr" else getattr(c, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{_flag(name)} must be a finite number > 0, got {v!r}")
    if not 0 <= c.perturb < 1:
        raise ValueError(f"--perturb must be in [0, 1), got {c.perturb!r}")
    if not 0 < c.cvar_alpha <= 1:
        raise ValueError(f"--cvar-alpha must be in (0, 1], got {c.cvar_alpha!r}")
    if not 0 < c.tighten_factor < 1:
        raise ValueError(f"--tighten-factor must be in (0, 1), got {c.tighten_factor!r}")
    if not (math.isfinite(c.truncate) and c.truncate >= 0):
        raise ValueError(f"--truncate must be >= 0 s, got {c.truncate!r}")
    for name, allowed in CHOICES.items():
        if getattr(c, name) not in allowed:
            raise ValueError(f"{_flag(name)} must be one of {list(allowed)}, got {getattr(c, name)!r}")


def validate(c: TuneConfig) -> Setup:
    """All checks of the user's input; raises ValueError naming option, value and what is allowed."""
    controllers.check(c.controller, "--controller")
    entry = controllers.get(c.controller)
    lr = DEFAULT_LR.get(c.controller, FALLBACK_LR) if c.lr is None else c.lr
    _check_numbers(c, lr)
    if c.init == "cascade" and not entry.dsc:
        raise ValueError(f"--init cascade is defined for the DSC controllers "
                         f"{[n for n in controllers.names() if controllers.get(n).dsc]}; "
                         f"use --init start for {c.controller}")
    pre = presets.load(c.preset)
    if pre.sim.replace(horizon=float(c.horizon)).n_steps < 1:
        raise ValueError(f"--horizon must be at least one sample ({pre.sim.h} s), got {c.horizon!r}")
    if c.truncate and c.truncate < pre.sim.h:
        raise ValueError(f"--truncate must be >= one sample h = {pre.sim.h} s, got {c.truncate!r}")
    sp = space_mod.make_space(c.controller, c.params, space_mod.parse_bounds(c.bounds))
    surfaces = (1.0, 1.0, 1.0, 1.0) if entry.own_funnel else (1.0, 0.0, 0.0, 0.0)
    lc = parse_weights(c.weights, LossConfig()).replace(
        tracking=c.tracking, aggregate=c.aggregate, cvar_alpha=float(c.cvar_alpha), surfaces=surfaces)
    if c.init == "start":
        sp.encode(pre.params(c.controller))  # the start point must lie inside the bounds
    adam = AdamConfig(steps=c.steps, lr=float(lr), schedule=c.schedule, clip=float(c.clip), patience=c.patience)
    return Setup(c, pre, sp, lc, adam)


def fingerprint(s: Setup) -> dict:
    """The options that change the optimisation, with the preset's full content (JSON types)."""
    d = {k: v for k, v in dataclasses.asdict(s.cfg).items() if k not in REPORT_ONLY}
    d["preset"] = json.loads(json.dumps(presets.to_dict(s.preset), default=float))
    d["params"] = s.space.names
    d["lr"] = s.adam.lr
    d["format"] = FORMAT
    return d


def first_difference(a: dict, b: dict, prefix: str = "") -> Optional[str]:
    """Dotted name of the first key (sorted) where two nested dicts differ, or None."""
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            return f"{prefix}{k}"
        if isinstance(a[k], dict) and isinstance(b[k], dict):
            d = first_difference(a[k], b[k], f"{prefix}{k}.")
            if d:
                return d
        elif a[k] != b[k]:
            return f"{prefix}{k}"
    return None


def lookup(d: dict, dotted: str):
    """The value at a dotted key of a nested dict ('<absent>' where a part is missing)."""
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return "<absent>"
        d = d[part]
    return d
