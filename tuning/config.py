"""The options of one tuning job, their validation, and the fingerprint a checkpoint keeps.

``TuneConfig`` is what ``anfc-tune`` parses into (one field per option, same defaults); every
option has one rule in ``RULES`` (the option constructors of ``anfc_jax.config.fields``, the
same that check a preset's fields), and ``validate`` checks all of it once and builds the
frozen ``engine.Settings``. ``fingerprint`` is the part of a configuration that changes the
optimisation; a checkpoint written under another fingerprint is refused on ``--resume``.
"""
from __future__ import annotations

import dataclasses
import json
from typing import Optional

from anfc_jax.config import presets
from anfc_jax.config.fields import choice, flag, integer, number, string
from anfc_jax.experiments import families, plant_draws
from anfc_jax.sim import controllers

from . import engine, select
from . import space as space_mod
from .loss import LossConfig, parse_weights
from .optimize import AdamConfig, cmaes_generations

# Adam rate in log-units per controller, measured (docs/tuning.md): ANFC's stiff cascade
# needs small relative steps; PID needs large moves.
DEFAULT_LR = {"anfc": 0.02, "anc": 0.05, "pid": 0.1}
FALLBACK_LR = 0.05  # a registered controller without a measured rate

# Version of the case streams and checkpoint layout, part of the fingerprint: a checkpoint of
# an older version (other cases, other state) is refused instead of silently resumed.
FORMAT = 3


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    preset: str = "default"
    controller: str = "anfc"
    params: Optional[str] = None  # None: space.DEFAULT_PARAMS[controller]
    bounds: str = ""
    steps: int = 200
    batch: int = 16  # cases per minibatch (fresh at every step)
    horizon: float = 6.0  # s, training horizon (transient + 4 s)
    data: str = "fresh"  # fresh | fixed (the same minibatch at every step)
    families: str = ",".join(families.FAMILIES)
    plants: str = ",".join(plant_draws.PLANT_KINDS)
    plant_variation: float = 20.0  # % of the perturbed plant draws
    val_n: int = 64  # validation cases
    val_horizon: Optional[float] = None  # s; None = the preset's horizon
    val_every: int = 10  # steps (generations) between validations
    lr: Optional[float] = None  # None: DEFAULT_LR[controller]
    schedule: str = "cosine"
    clip: float = 1.0
    patience: int = 6  # validations without a new best before Adam stops (0 = never)
    seed: int = 0
    dtype: str = "float64"
    init: str = "auto"  # auto | start | model
    global_stage: str = "auto"  # auto | none | cmaes
    global_generations: int = 20
    optimizer: str = "adam"  # adam | cmaes | both
    popsize: int = 16
    cmaes_sigma: float = 0.5  # log-units (local); the global stage uses 2
    weights: str = ""
    constraints: str = ""
    tracking: str = "rms"
    aggregate: str = "mean"
    cvar_alpha: float = 0.25
    segment: int = 0  # samples per checkpoint segment (0 = one level)
    truncate: float = 0.0  # s, truncated-backprop window (0 = full horizon)
    reference_file: Optional[str] = None  # CSV/NPZ (t, x_d[, xd_dot[, xd_ddot]]): every case runs it (None: families)
    # not part of the fingerprint (they do not change the optimisation):
    checkpoint_every: int = 10
    holdout: int = 256
    holdout_horizon: Optional[float] = None  # s; None = the preset's horizon
    baseline: bool = False
    tighten: bool = False
    tighten_factor: float = 0.85
    tighten_steps: int = 30
    figures: bool = True

    def replace(self, **kw) -> "TuneConfig":
        return dataclasses.replace(self, **kw)


REPORT_ONLY = ("checkpoint_every", "holdout", "holdout_horizon", "baseline", "tighten", "tighten_factor",
               "tighten_steps", "figures")

RULES = {
    "preset": string(), "params": string(), "bounds": string(), "weights": string(), "constraints": string(),
    "families": string(), "plants": string(), "controller": string(), "reference_file": string(),
    "steps": integer(">= 1"), "batch": integer(">= 1"), "val_n": integer(">= 1"), "val_every": integer(">= 1"),
    "popsize": integer(">= 2", note="CMA-ES"), "checkpoint_every": integer(">= 1"), "holdout": integer(">= 1"),
    "segment": integer(">= 0"), "patience": integer(">= 0"), "global_generations": integer(">= 0"),
    "tighten_steps": integer(">= 0"), "seed": integer("in [0, 4294967295]"),
    "horizon": number("> 0", "s"), "val_horizon": number("> 0", "s"), "holdout_horizon": number("> 0", "s"),
    "lr": number("> 0"), "clip": number("> 0"), "cmaes_sigma": number("> 0"),
    "plant_variation": number("in [0, 100)", "%"), "cvar_alpha": number("in (0, 1]"),
    "tighten_factor": number("in (0, 1)"), "truncate": number(">= 0", "s"),
    "data": choice(("fresh", "fixed")), "init": choice(engine.INITS), "global_stage": choice(engine.GLOBAL_MODES),
    "optimizer": choice(engine.OPTIMIZERS), "tracking": choice(("rms", "iae")),
    "aggregate": choice(("mean", "cvar", "worst")), "schedule": choice(("cosine", "constant")),
    "dtype": choice(("float64", "float32")), "baseline": flag(), "tighten": flag(), "figures": flag(),
}
ALIASES = {"init": {"cascade": "model"}}  # former option values, still accepted


def flag_name(name: str) -> str:
    return "--" + {"global_stage": "global"}.get(name, name).replace("_", "-")


@dataclasses.dataclass(frozen=True)
class Setup:
    """A validated job: the options, the preset and the engine's settings."""

    cfg: TuneConfig
    preset: presets.Preset
    settings: engine.Settings

    @property
    def space(self):
        return self.settings.space


CONSTRAINT_KEYS = {"diverged": ("max_diverged", integer(">= 0")), "f1": ("max_f1_runs", number("in [0, 1]")),
                   "inner": ("max_inner_runs", number("in [0, 1]")),
                   "saturation": ("max_saturated", number("in [0, 1]")),
                   "effort": ("effort_factor", number("> 0")), "ref_effort": ("ref_effort_factor", number("> 0"))}


def parse_constraints(text: str) -> select.Constraints:
    """'f1=0.02,saturation=0.001,effort=1.4' -> Constraints."""
    c = select.Constraints()
    kw = {}
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        name, eq, val = item.partition("=")
        name = name.strip()
        if not eq or name not in CONSTRAINT_KEYS:
            raise ValueError(f"--constraints: expected NAME=VALUE with NAME one of {list(CONSTRAINT_KEYS)}, "
                             f"got {item!r}")
        field, rule = CONSTRAINT_KEYS[name]
        try:
            v = int(val) if rule.kind == "integer" else float(val)
        except ValueError:
            raise ValueError(f"--constraints: {name} must be a number, got {val.strip()!r}") from None
        kw[field] = rule.check(f"--constraints {name}", v)
    return c.replace(**kw)


def _names(text: str, what: str, check):
    return check([t.strip() for t in text.split(",") if t.strip()]) if text.strip() else check([])


def validate(c: TuneConfig) -> Setup:
    """All checks of the user's input; raises ValueError naming option, value and what is allowed."""
    c = c.replace(**{k: m[getattr(c, k)] for k, m in ALIASES.items() if getattr(c, k) in m})
    for name, rule in RULES.items():
        v = getattr(c, name)
        if v is not None or name not in ("params", "lr", "val_horizon", "holdout_horizon", "reference_file"):
            rule.check(flag_name(name), v)
    controllers.check(c.controller, "--controller")
    fams = _names(c.families, "--families", families.check_families)
    kinds = _names(c.plants, "--plants", plant_draws.check_kinds)
    entry = controllers.get(c.controller)
    lr = DEFAULT_LR.get(c.controller, FALLBACK_LR) if c.lr is None else c.lr
    if c.init == "model" and not entry.dsc and c.controller != "pid":
        raise ValueError(f"--init model has no model-based start for {c.controller}; use --init start")
    pre = presets.load(c.preset)
    h = pre.sim.h
    val_h = float(pre.sim.horizon if c.val_horizon is None else c.val_horizon)
    for what, T in (("--horizon", c.horizon), ("--val-horizon", val_h)):
        if pre.sim.replace(horizon=float(T)).n_steps < 1:
            raise ValueError(f"{what} must be at least one sample ({h} s), got {T!r}")
    if c.truncate and c.truncate < h:
        raise ValueError(f"--truncate must be >= one sample h = {h} s, got {c.truncate!r}")
    if c.reference_file is not None and fams != families.FAMILIES:
        raise ValueError("--families does not apply with --reference-file (every case runs the file)")
    table = None if c.reference_file is None else load_reference(c, pre, val_h)
    sp = space_mod.make_space(c.controller, c.params, space_mod.parse_bounds(c.bounds))
    surfaces = (1.0, 1.0, 1.0, 1.0) if entry.own_funnel else (1.0, 0.0, 0.0, 0.0)
    lc = parse_weights(c.weights, LossConfig()).replace(
        tracking=c.tracking, aggregate=c.aggregate, cvar_alpha=float(c.cvar_alpha), surfaces=surfaces)
    if c.init == "start":
        sp.encode(pre.params(c.controller))  # the start point must lie inside the bounds
    steps = max(c.steps // 2, 1) if c.optimizer == "both" else c.steps  # "both": half the steps each
    adam = AdamConfig(steps=steps, lr=float(lr), schedule=c.schedule, clip=float(c.clip), patience=c.patience,
                      val_every=c.val_every)
    seg = int(round(c.truncate / h)) if c.truncate else c.segment
    gens = cmaes_generations(steps, c.popsize)
    st = engine.Settings(
        controller=c.controller, space=sp, lc=lc, constraints=parse_constraints(c.constraints), adam=adam,
        optimizer=c.optimizer, cmaes_generations=gens, popsize=c.popsize, cmaes_sigma=float(c.cmaes_sigma),
        global_stage=c.global_stage, global_generations=c.global_generations, init=c.init, batch=c.batch,
        horizon=float(c.horizon), val_n=c.val_n, val_horizon=val_h, seed=c.seed, fixed=c.data == "fixed",
        families=fams, kinds=kinds, variation_pct=float(c.plant_variation), segment=seg,
        truncate=bool(c.truncate), table=table)
    return Setup(c, pre, st)


def load_reference(c: TuneConfig, pre, val_h: float):
    """The --reference-file table, checked: it covers the training, validation and held-out horizons,
    and (a controller with its own funnels) starts inside the preset's funnels with the plant at rest."""
    from anfc_jax.experiments.setup import load_for_runs

    hold_h = float(pre.sim.horizon if c.holdout_horizon is None else c.holdout_horizon)
    default = " (default: the preset's sim.horizon)"
    own = controllers.get(c.controller).own_funnel
    return load_for_runs(c.reference_file, "--reference-file",
                         [("--horizon", c.horizon), ("--val-horizon" + default, val_h),
                          ("--holdout-horizon" + default, hold_h)],
                         pre.params(c.controller) if own else None, pre.sim, who=c.controller)


def fingerprint(s: Setup) -> dict:
    """The options that change the optimisation, with the preset's full content (JSON types)."""
    d = {k: v for k, v in dataclasses.asdict(s.cfg).items() if k not in REPORT_ONLY}
    d["preset"] = json.loads(json.dumps(presets.to_dict(s.preset), default=float))
    d["params"] = s.space.names
    d["lr"] = s.settings.adam.lr
    d["val_horizon"] = s.settings.val_horizon
    d["format"] = FORMAT
    if s.cfg.reference_file is None:
        d.pop("reference_file")  # the fingerprint of a job without a file is what it was before the option
    else:
        from anfc_jax.sim import ref_table
        d["reference_file"] = {"path": s.cfg.reference_file, "sha256": ref_table.digest(s.settings.table)}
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
