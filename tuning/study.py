"""``anfc study``: tune every registered controller with the same budget on the same training
set, score all tuned controllers on one held-out set, report paired differences.

Pipeline (see docs/study.md): validate everything before writing → ``DIR/study_config.json``
(the resolved configuration; a resumed study must match it) → per controller, in registry
order, the start phase of ``anfc-tune``'s engine (``study_tune.prepare_controller``: start
choice on the validation set, global stage if needed, measured costs, the plan) → per
controller ``study_tune.tune_controller`` (Adam and CMA-ES on half of the rest each, the best
validated point kept) → ``study_eval.run`` (held-out chunks) → ``study_report.write_all``
(study.json, summary.md, figures). Every stage is checkpointed; a fresh study refuses a folder
that holds results.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Callable, Optional

from anfc_jax import files
from anfc_jax.config import presets
from anfc_jax.config.fields import integer, number
from anfc_jax.experiments import plant_draws
from anfc_jax.experiments.names import check_controllers
from anfc_jax.sim import controllers

from . import study_budget, study_eval, study_report, study_tune

CONFIG = "study_config.json"
DEFAULT_ROLLOUTS = 60_000  # per controller; sized so a full study fits 45 min on 2 cores (docs/study.md)
QUICK_ROLLOUTS = 400
QUICK = {"train_batch": 4, "train_horizon": 0.5, "val_n": 4, "val_horizon": 1.0, "heldout_horizon": 2.0,
         "transient": 0.5, "popsize": 4, "repeats": 1, "checkpoint_every": 2}


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    n: int = 4096
    budget_unit: str = "rollouts"
    budget: Optional[float] = None  # None: DEFAULT_ROLLOUTS (QUICK_ROLLOUTS with --quick) rollouts
    preset: str = "default"
    seed: int = 0
    train_batch: int = 16  # cases per training minibatch (fresh every step)
    train_horizon: float = 6.0  # s
    val_n: int = 64  # validation cases
    val_horizon: Optional[float] = None  # s; None = the held-out horizon
    heldout_horizon: Optional[float] = None  # s; None = the preset's
    transient: Optional[float] = None  # s; None = the preset's, capped at horizon/2
    variation_pct: float = 20.0
    popsize: int = 16
    sigma: float = 0.5
    repeats: int = 3
    checkpoint_every: int = 10
    grad_cost_ratio: tuple = ()  # ((controller, ρ), ...): charge these ratios instead of measuring
    quick: bool = False
    dtype: str = "float64"
    controllers: tuple = ()  # the controllers to tune and compare, in registry order; () = every one

    @property
    def names(self) -> tuple:
        """The study's controllers (registry order)."""
        return check_controllers("--controllers", self.controllers) if self.controllers else controllers.names()

    def resolved(self) -> "StudyConfig":
        """--quick replaces the sizes by tiny ones (n and a budget given stay); the default budget."""
        c = dataclasses.replace(self, **QUICK) if self.quick else self
        if c.budget is None:
            c = dataclasses.replace(c, budget_unit="rollouts", budget=QUICK_ROLLOUTS if c.quick else DEFAULT_ROLLOUTS)
        return c


# one rule per option (the option constructors of anfc_jax.config.fields); None = the default
RULES = {"n": integer(">= 1"), "seed": integer("in [0, 4294967295]"), "train_batch": integer(">= 1"),
         "val_n": integer(">= 1"), "popsize": integer(">= 2", note="CMA-ES"), "repeats": integer(">= 1"),
         "checkpoint_every": integer(">= 1"), "train_horizon": number("> 0", "s"), "sigma": number("> 0"),
         "heldout_horizon": number("> 0", "s"), "val_horizon": number("> 0", "s")}
FLAGS = {"heldout_horizon": "--horizon"}


def validate(c: StudyConfig):
    """(config, preset, budget, held-out spec); ValueError naming the field before anything is written."""
    for name, rule in RULES.items():
        v = getattr(c, name)
        if v is not None or name not in ("heldout_horizon", "val_horizon"):
            rule.check(FLAGS.get(name, "--" + name.replace("_", "-")), v)
    try:
        names = c.names  # --controllers: registered names, each once
    except ValueError as exc:
        raise ValueError(str(exc) if str(exc).startswith("--controllers") else f"--controllers: {exc}") from None
    if c.controllers and len(names) < 2:
        raise ValueError(f"--controllers must name at least two controllers to pair, got {','.join(c.controllers)!r}")
    for ctl, rho in c.grad_cost_ratio:
        controllers.check(ctl, "--grad-cost-ratio: controller")
        number("> 0").check(f"--grad-cost-ratio {ctl}", rho)
    plant_draws.check_variation(c.variation_pct)
    budget = study_budget.Budget(c.budget_unit, c.budget).validate()
    pre = presets.load(c.preset).validate()
    horizon = float(pre.sim.horizon if c.heldout_horizon is None else c.heldout_horizon)
    val_h = float(horizon if c.val_horizon is None else c.val_horizon)
    if budget.unit == "rollouts":  # a lower bound before anything is measured: ρ >= 1, three validations
        val_cost = c.val_n * val_h / c.train_horizon
        need = math.ceil(3 * val_cost + 2 * (c.popsize * c.train_batch + 2 * val_cost))
        if budget.amount < need:
            raise ValueError(f"--budget-rollouts {budget.amount:g} is too small for a training batch of "
                             f"{c.train_batch}, {c.val_n} validation cases and a CMA-ES population of "
                             f"{c.popsize}: give at least {need}")
    transient = min(pre.sim.transient, horizon / 2) if c.transient is None else float(c.transient)
    if not 0 <= transient < horizon:
        raise ValueError(f"transient must be in [0, held-out horizon {horizon:g}) s, got {transient!r}")
    for what, h in (("train-horizon", c.train_horizon), ("heldout-horizon", horizon), ("val-horizon", val_h)):
        if pre.sim.replace(horizon=float(h)).n_steps < 1:
            raise ValueError(f"--{what} must be at least one sample h = {pre.sim.h:g} s, got {h!r}")
    ho = study_eval.HeldOut(n=c.n, seed=c.seed + study_eval.HELDOUT_OFFSET, horizon=horizon, transient=transient,
                            ramp=float(pre.ramp), variation_pct=float(c.variation_pct))
    return pre, budget, ho


def tune_settings(c: StudyConfig, budget, ho) -> study_tune.TuneSettings:
    return study_tune.TuneSettings(budget=budget, batch=c.train_batch, horizon=float(c.train_horizon), val_n=c.val_n,
                                   val_horizon=float(ho.horizon if c.val_horizon is None else c.val_horizon),
                                   popsize=c.popsize, sigma=c.sigma, seed=c.seed, variation_pct=float(c.variation_pct),
                                   repeats=c.repeats, checkpoint_every=c.checkpoint_every,
                                   grad_cost_ratio=dict(c.grad_cost_ratio))


def config_record(c: StudyConfig, pre, ho) -> dict:
    return {"kind": "anfc-study", "config": dataclasses.asdict(c), "preset": presets.to_dict(pre),
            "heldout": dataclasses.asdict(ho), "controllers": list(c.names)}


def _check_dir(out: str, record: dict, resume: bool) -> None:
    """A fresh study needs an empty (or new) folder; a resumed one the same configuration."""
    files.check_out(out)
    path = os.path.join(out, CONFIG)
    has = os.path.isdir(out) and bool(set(os.listdir(out)) - {files.LOCK_NAME})
    if not resume:
        if has:
            raise ValueError(f"--out {out!r} already holds results; pass --resume to continue them or "
                             f"choose another folder")
        return
    if not os.path.exists(path):
        raise ValueError(f"--resume: {out!r} holds no study ({CONFIG} not found)")
    with open(path) as fh:
        old = json.load(fh)
    new = json.loads(json.dumps(record, default=float))
    if old != new:
        diff = sorted(k for k in set(old["config"]) | set(new["config"])
                      if old["config"].get(k) != new["config"].get(k)) or ["preset"]
        raise ValueError(f"--resume: {out!r} holds a study of a different configuration ({diff[0]} differs); "
                         f"use a new --out")


def _remove_fresh(out: str, created: bool) -> None:
    """Remove what a fresh study wrote into ``out`` (the folder too if this study created it)."""
    import shutil

    shutil.rmtree(os.path.join(out, "tune"), ignore_errors=True)
    if os.path.exists(os.path.join(out, CONFIG)):
        os.remove(os.path.join(out, CONFIG))
    if created and not set(os.listdir(out)) - {files.LOCK_NAME}:
        shutil.rmtree(out, ignore_errors=True)


def run(c: StudyConfig, out: str, resume: bool = False, chunk: Optional[int] = None, progress: bool = True,
        figures: bool = True, log: Callable = print, hook: Callable = lambda stage: None) -> dict:
    """Run (or resume) a study into ``out``; return the study.json dict.

    ``hook(stage)`` is called after each checkpoint is written (stage names such as
    "anc:adam:20"); tests use it to interrupt a study at a known point.
    """
    c = c.resolved()
    pre, budget, ho = validate(c)
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"--chunk must be an integer > 0, got {chunk!r}")
    record = config_record(c, pre, ho)
    _check_dir(out, record, resume)
    fresh = not os.path.exists(os.path.join(out, CONFIG))
    created = not os.path.exists(out)
    os.makedirs(out, exist_ok=True)
    with files.OutLock(out, "anfc study"):  # one writer per folder (a crashed run's lock is stale)
        return _run_locked(c, out, pre, budget, ho, record, fresh, created, resume, chunk, progress, figures,
                           log, hook)


def _run_locked(c, out, pre, budget, ho, record, fresh, created, resume, chunk, progress, figures, log, hook):
    if fresh:
        files.write_json(os.path.join(out, CONFIG), record)
    ts = tune_settings(c, budget, ho)
    ctls = c.names
    try:  # every controller's start and measured costs first: a budget too small stops here
        for ctl in ctls:
            study_tune.prepare_controller(ctl, pre, ts, out, hook=hook, log=log, progress=progress)
    except ValueError:
        if fresh:  # leave nothing behind for a study that never started
            _remove_fresh(out, created)
        raise
    results = {}
    for ctl in ctls:
        log(f"tuning {ctl} ({budget.amount:g} {budget.unit})")
        results[ctl] = study_tune.tune_controller(ctl, pre, ts, out, hook=hook, progress=progress, log=log)
    tuned = {ctl: presets.load(os.path.join(out, f"tuned_{ctl}.toml")) for ctl in ctls}
    for ctl, tp in tuned.items():  # F1 is the specification: tuning must never move it
        if any(float(getattr(tp.spec, f)[0]) != float(getattr(pre.spec, f)[0]) for f in ("phi0", "phiinf", "a")):
            raise AssertionError(f"the tuned {ctl} preset changed F1, the tracking specification")
    log(f"held-out: N = {ho.n}, {ho.horizon:g} s")
    rows = study_eval.run(pre, tuned, ho, out, c.dtype, chunk, resume, progress, log)
    info = {"preset": pre.name, "n": c.n, "seed": c.seed, "heldout_seed": ho.seed, "train_batch": c.train_batch,
            "train_horizon": c.train_horizon, "val_n": ts.val_n, "val_horizon": ts.val_horizon,
            "heldout_horizon": ho.horizon, "transient": ho.transient,
            "dtype": c.dtype, "unit": budget.unit, "budget": budget.amount, "quick": c.quick}
    return study_report.write_all(out, info, ctls, results, rows, pre.spec, ho.transient, figures)
