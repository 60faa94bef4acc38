"""Tuning stage of ``anfc study``: the ``anfc-tune`` engine (``engine.py``) run for one
controller under the study's budget, checkpointed so that a killed study resumes where it
stopped.

Every controller gets the tuner's own defaults (its learning rate, its start candidates, its
constraints) and the same budget, counted in forward-equivalent training rollouts
(``study_budget``): the start phase (validations), the global stage when the start diverges or
saturates, then the rest in two halves, Adam and CMA-ES from the same start, each validated;
the best validated point of all of them is the controller's (the engine's selection).

Files under ``DIR/tune/<ctl>/`` (each written atomically, in this order):

    cost.json        the start record, the measured costs (ρ = t(value_and_grad)/t(value)), the plan
    checkpoint.npz   the engine's state and Adam's (every few steps; ``checkpoint.py``)
    result.json      where the selected point came from, its validation record, budget used;
                     DIR/tuned_<ctl>.toml

A resumed controller reuses ``cost.json`` and the checkpoint, so the resumed study spends
exactly the budget the first one planned and ends with the same numbers.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Callable

import numpy as np

from anfc_jax import files
from anfc_jax.config import presets
from anfc_jax.experiments import stats
from anfc_jax.sim import controllers

from . import checkpoint, evaluate, optimize, select, study_budget
from .config import DEFAULT_LR, FALLBACK_LR
from .engine import Engine, Settings
from .loss import LossConfig
from .space import DEFAULT_PARAMS, make_space


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """What every controller's tuning shares (one value for all: the comparison's fairness)."""

    budget: study_budget.Budget
    batch: int = 16  # training minibatch (fresh per step / generation)
    horizon: float = 6.0  # s, training horizon
    val_n: int = 64
    val_horizon: float = 20.0  # s
    val_every: int = 10
    popsize: int = 16  # CMA-ES population
    sigma: float = 0.5  # CMA-ES initial step in log-units
    seed: int = 0  # cases and CMA-ES
    variation_pct: float = 20.0
    repeats: int = 3  # timed calls per cost measurement
    checkpoint_every: int = 10  # Adam steps between checkpoints
    grad_cost_ratio: dict = dataclasses.field(default_factory=dict)  # {controller: ρ} charged instead of measured


def study_space(ctl: str, preset):
    """The tuned entries of a controller: the tuning defaults, and for PID also the velocity and
    acceleration feed-forward (a tuned PID is a real competitor)."""
    params = DEFAULT_PARAMS.get(ctl)
    if ctl == "pid":
        params = params + ",kv,ka"
    return make_space(ctl, params)


def settings(ctl: str, preset, ts: TuneSettings, adam_steps: int = 1, generations: int = 1) -> Settings:
    """The engine's settings of one controller (the tuner's defaults, the study's sizes)."""
    own = controllers.get(ctl).own_funnel
    lc = LossConfig().replace(surfaces=(1.0, 1.0, 1.0, 1.0) if own else (1.0, 0.0, 0.0, 0.0))
    adam = optimize.AdamConfig(steps=max(int(adam_steps), 1), lr=DEFAULT_LR.get(ctl, FALLBACK_LR),
                               val_every=ts.val_every, patience=0)
    return Settings(controller=ctl, space=study_space(ctl, preset), lc=lc, constraints=select.Constraints(),
                    adam=adam, optimizer="both", cmaes_generations=max(int(generations), 1), popsize=ts.popsize,
                    cmaes_sigma=ts.sigma, batch=ts.batch, horizon=ts.horizon, val_n=ts.val_n,
                    val_horizon=ts.val_horizon, seed=ts.seed, variation_pct=ts.variation_pct)


def _load_json(path):
    """A record this study wrote (a resumed one), retired metric names read under today's (one message)."""
    with open(path) as fh:
        return stats.upgrade_names(json.load(fh), path)


def _dir(out, ctl):
    return os.path.join(out, "tune", ctl)


def prepare_controller(ctl: str, preset, ts: TuneSettings, out: str, hook: Callable = lambda stage: None,
                       log: Callable = print, progress: bool = True) -> dict:
    """Start choice, global stage if needed, measured costs and the plan of one controller
    (cost.json; the engine's state in checkpoint.npz).

    Run for every controller before any local optimisation, so a budget too small for some
    controller's measured costs stops the study before the local stages."""
    d = _dir(out, ctl)
    cost_path = os.path.join(d, "cost.json")
    if os.path.exists(cost_path):
        return _load_json(cost_path)
    eng = Engine(preset, settings(ctl, preset, ts), log=log, progress=progress)
    start = eng.global_stage(eng.prepare())
    m = study_budget.measure(start.train, start.u0, eng.train_batch(0), ts.popsize, ts.repeats)
    ratio = float((ts.grad_cost_ratio or {}).get(ctl, m["ratio"]))
    spent = {"start_and_global": eng.spent(), "seconds": m["t_value_s"] * eng.spent() / max(ts.batch, 1)}
    plan = study_budget.plan(ts.budget, ts.batch, ts.popsize, ratio, m, spent, eng.val_cost, ts.val_every)
    cost = {"start": eng.state["start"]["name"], "gain_form": start.gain_form, "measured": m, "ratio": ratio,
            "batch": ts.batch, "plan": plan, "spent_before_local": spent}
    os.makedirs(d, exist_ok=True)
    state = optimize.init_state(np.asarray(start.u0), settings(ctl, preset, ts, plan["adam_steps"]).adam)
    checkpoint.save(checkpoint.path_in(d), {"controller": ctl}, eng.state, state)
    files.write_json(cost_path, cost)
    hook(f"{ctl}:measured")
    return cost


def tune_controller(ctl: str, preset, ts: TuneSettings, out: str, hook: Callable = lambda stage: None,
                    progress: bool = True, log: Callable = print) -> dict:
    """Tune one controller (or continue its checkpoints); write DIR/tuned_<ctl>.toml; return result.json."""
    d = _dir(out, ctl)
    res_path = os.path.join(d, "result.json")
    if os.path.exists(res_path):
        return _load_json(res_path)
    cost = prepare_controller(ctl, preset, ts, out, hook, log, progress)
    plan = cost["plan"]
    s = settings(ctl, preset, ts, plan["adam_steps"], plan["cmaes_generations"])
    eng = Engine(preset, s, log=log, progress=progress)
    ck = checkpoint.path_in(d)
    eng.state, adam_state = checkpoint.restore(ck, {"controller": ctl}, s.adam, s.space.size,
                                               [n for n, _, _ in eng.candidates()])
    start = eng.start_from_record()
    start = dataclasses.replace(start, u0=np.asarray(eng.state["start"]["u0"], float))
    log(f"  {ctl}: start {cost['start']}, ρ = {cost['ratio']:.3g}, {plan['adam_steps']} Adam steps, "
        f"{plan['cmaes_generations']} CMA-ES generations of {ts.popsize}")

    def save(st):
        checkpoint.save(ck, {"controller": ctl}, eng.state, st)
        hook(f"{ctl}:adam:{st['step']}")

    adam_state = eng.adam(start, adam_state, checkpoint=save, checkpoint_every=ts.checkpoint_every)
    eng.local_cmaes(start)
    checkpoint.save(ck, {"controller": ctl}, eng.state, adam_state)
    hook(f"{ctl}:cmaes")
    res = eng.result()
    given = res["is_given"] or not res["beats_given"]  # never worse than the preset as given
    params = preset.params(ctl) if given else start.train.params(np.asarray(res["u"], float))
    desc = (f"tuned by anfc study from preset {preset.name!r} ({ctl}, start {cost['start']}, selected "
            f"{res['where']}, budget {ts.budget.amount:g} {ts.budget.unit})")
    tp = evaluate.to_preset(preset, ctl, params, preset.sim.gain_form if given else start.gain_form,
                            f"{preset.name}-study-{ctl}", desc)
    presets.save(tp, os.path.join(out, f"tuned_{ctl}.toml"))
    result = {"controller": ctl, "start": cost["start"], "gain_form": start.gain_form, "selected": res["where"],
              "optimizer": res["where"].split(":")[0], "line": res["line"], "validation": res["summary"],
              "verdict": res["verdict"], "tuned": s.space.describe(np.asarray(res["u"], float)),
              "budget_used": budget_used(ts, cost, eng, adam_state)}
    files.write_json(res_path, result)
    hook(f"{ctl}:done")
    return result


def budget_used(ts: TuneSettings, cost: dict, eng: Engine, adam_state: dict) -> dict:
    """What was spent, in forward-equivalent training rollouts per part (Adam steps charged at ρ)."""
    r = eng.state["rollouts"]
    b = cost["batch"]
    steps = adam_state["step"]
    a_roll = study_budget.adam_rollouts(steps, b, cost["ratio"])
    gens = (eng.state.get("cmaes") or {}).get("generations", 0)
    c_roll = study_budget.cmaes_rollouts(gens, ts.popsize, b)
    g_roll = r.get("global", 0.0)
    v_roll = r.get("validation", 0.0)
    return {"unit": ts.budget.unit, "budget": ts.budget.amount, "grad_cost_ratio": cost["ratio"],
            "grad_cost_ratio_measured": cost["measured"]["ratio"], "batch": b,
            "validation": {"rollouts": v_roll, "validations": len(eng.state["validations"])},
            "global": {"rollouts": g_roll},
            "adam": {"steps": steps, "rollouts": a_roll, "seconds": adam_state["elapsed"]},
            "cmaes": {"generations": gens, "popsize": ts.popsize, "rollouts": c_roll},
            "total_rollouts": v_roll + g_roll + a_roll + c_roll,
            "compile_seconds": cost["measured"]["compile_s"]}
