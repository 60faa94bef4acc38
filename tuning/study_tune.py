"""Tuning stage of ``anfc study``: one controller, its start point, Adam and CMA-ES under the
study's budget, checkpointed so that a killed study resumes where it stopped.

Files under ``DIR/tune/<ctl>/`` (each written atomically, in this order):

    cost.json    start choice, measured costs (ρ = t(value_and_grad)/t(value)), the plan
    adam.npz     Adam state every few steps (``optimize.state_to_arrays`` + meta)
    cmaes.json   the CMA-ES result (re-run from its seed when missing: it is deterministic)
    result.json  the chosen optimiser, training losses, budget used; DIR/tuned_<ctl>.toml

A resumed controller reuses ``cost.json`` (the measured ratio included), so the resumed
study spends exactly the budget the first one planned and ends with the same numbers.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax import io
from anfc_jax.config import presets
from anfc_jax.sim import controllers

from . import cascade, optimize, problem, study_budget
from .loss import LossConfig
from .space import DEFAULT_PARAMS, make_space
from .study_eval import loop_config


@dataclasses.dataclass(frozen=True)
class TuneSettings:
    """What every controller's tuning shares (one value for all: the comparison's fairness)."""

    budget: study_budget.Budget
    lr: float = 0.03  # Adam rate in log-units, cosine decay to 10 %
    popsize: int = 16  # CMA-ES population
    sigma: float = 0.5  # CMA-ES initial step in log-units
    seed: int = 0  # CMA-ES seed
    repeats: int = 3  # timed calls per cost measurement
    checkpoint_every: int = 10  # Adam steps between checkpoints
    grad_cost_ratio: Optional[dict] = None  # {controller: ρ} charged instead of the measured ρ


def loss_config(controller: str) -> LossConfig:
    """The tuning loss: barrier on F1 for all; a controller with funnels of its own (ANFC) also
    pays the barrier of its inner funnels F2..F4."""
    own = controllers.get(controller).own_funnel
    return LossConfig().replace(surfaces=(1.0, 1.0, 1.0, 1.0) if own else (1.0, 0.0, 0.0, 0.0))


def start_phiinf(params, spec) -> np.ndarray:
    p = np.asarray(getattr(params, "phiinf", spec.phiinf), float).copy()
    p[0] = float(np.asarray(spec.phiinf)[0])
    return p


def candidates(preset, controller: str) -> list:
    """Start candidates (name, params, gain_form): the preset, plus the model-based cascade for
    DSC designs. The same rule for every controller: the lowest training loss wins."""
    out = [("preset", preset.params(controller), preset.sim.gain_form)]
    if controllers.get(controller).dsc:
        out.append(("cascade", cascade.cascade_params(preset, controller), "derived"))
    return out


def objective(space, preset, params, gain_form, train, horizon: float) -> problem.Objective:
    plants, refs, spec = train
    cfg = loop_config(preset, preset.sim.replace(horizon=float(horizon), gain_form=gain_form, record=False,
                                                 remat=False))  # SENSOR: see study_eval.loop_config
    st = problem.Static(space, cfg, loss_config(space.controller), 0, False)
    sensors = problem.batch_sensors(preset, cfg, len(jax.tree_util.tree_leaves(refs)[0]))
    return problem.Objective(st, params, plants, refs, spec, start_phiinf(params, spec), sensors)


def choose_start(space, preset, train, horizon: float, log: Callable) -> tuple:
    """(name, params, gain_form, objective, u0, scores, evaluated) of the best start candidate."""
    scores, best = {}, None
    for name, params, gf in candidates(preset, space.controller):
        try:
            u = space.encode(params)
        except ValueError as exc:
            log(f"  start {name}: skipped ({exc})")
            continue
        obj = objective(space, preset, params, gf, train, horizon)
        val = float(obj.value(jnp.asarray(u))[0])
        scores[name] = val if math.isfinite(val) else None
        if math.isfinite(val) and (best is None or val < best[-1]):
            best = (name, params, gf, obj, u, val)
    if best is None:
        raise ValueError(f"{space.controller}: no start candidate has a finite training loss ({scores})")
    return (*best[:5], scores, len(scores))


def to_preset(pre, controller: str, params, gain_form: str, name: str, desc: str):
    """A complete preset whose ``controller`` section holds the tuned parameters (read back
    through TOML, so the held-out runs use exactly what the file says)."""
    entry = controllers.get(controller)
    old = getattr(pre, entry.section)
    if dataclasses.is_dataclass(old):  # DSC: DSCSpec fields that the parameter pytree carries
        skip = () if entry.own_funnel else ("phi0", "phiinf", "a", "rec_eps", "rec_tau")
        kw = {}
        for f in dataclasses.fields(old):
            if f.name in params._fields and f.name not in skip:
                v = np.asarray(getattr(params, f.name), float)
                kw[f.name] = float(v) if v.ndim == 0 else tuple(tuple(r) for r in v.tolist()) if v.ndim == 2 \
                    else tuple(v.tolist())
        new = {entry.section: dataclasses.replace(old, **kw),
               "esn": dataclasses.replace(pre.esn, input_gain=float(np.asarray(params.esn.input_gain)),
                                          leak=float(np.asarray(params.esn.leak)))}
    else:  # a NamedTuple section (PID)
        new = {entry.section: type(old)(**{f: float(np.asarray(getattr(params, f))) for f in old._fields})}
    p = pre.replace(name=name, description=desc, sim=pre.sim.replace(gain_form=gain_form), **new)
    return presets.from_toml(presets.to_toml(p), f"<tuned {controller}>")


def _load_json(path):
    with open(path) as fh:
        return json.load(fh)


def _adam_checkpoint(path, state):
    meta = {k: state[k] for k in ("step", "best_loss", "since_best", "history", "elapsed", "stopped")}
    io.write_npz(path, meta=np.array(json.dumps(meta, default=float)), **optimize.state_to_arrays(state))


def _adam_restore(path, ac):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return optimize.state_from_arrays(arrays, json.loads(str(arrays.pop("meta"))), ac)


def run_adam(obj, u0, ts: TuneSettings, plan: dict, path: str, hook: Callable, ctl: str, progress: bool):
    from tqdm import tqdm

    ac = optimize.AdamConfig(steps=plan["adam_steps"], lr=ts.lr, schedule="cosine", clip=1.0, patience=0)
    state = _adam_restore(path, ac) if os.path.exists(path) else optimize.init_state(jnp.asarray(u0), ac)
    bar = tqdm(total=ac.steps, initial=state["step"], desc=f"{ctl} adam", unit="step", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)

    def on_step(rec):
        bar.update(1)
        bar.set_postfix_str(f"loss={rec['loss']:.4g}")
        if ts.budget.unit == "seconds" and rec["wall_s"] >= plan["half"]:
            state["stopped"] = "budget: wall-clock share spent"

    def checkpoint(s):
        _adam_checkpoint(path, s)
        hook(f"{ctl}:adam:{s['step']}")

    if state["step"] < ac.steps and not state["stopped"]:
        state = optimize.run_adam(obj.value_and_grad, state, ac, on_step=on_step, checkpoint=checkpoint,
                                  checkpoint_every=ts.checkpoint_every)
    bar.close()
    return state


def run_cmaes(obj, space, u0, ts: TuneSettings, plan: dict, ctl: str, progress: bool) -> dict:
    from tqdm import tqdm

    limit = plan["half"] if ts.budget.unit == "seconds" else None
    metered = study_budget.MeteredPopulation(obj.population_value, max_seconds=limit)
    bar = tqdm(total=plan["cmaes_generations"], desc=f"{ctl} cma-es", unit="gen", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)

    def on_gen(rec):
        bar.update(1)
        bar.set_postfix_str(f"best={rec['best_loss']:.4g}")

    try:
        optimize.run_cmaes(metered, np.asarray(u0), space.lower(), space.upper(), ts.sigma, ts.popsize,
                           plan["cmaes_generations"], ts.seed, on_gen=on_gen)
    except study_budget.Deadline:
        pass
    bar.close()
    return {"u": [float(v) for v in metered.best_u], "loss": metered.best, "generations": metered.generations,
            "seconds": metered.seconds}


def study_space(ctl: str, preset):
    """The tuned entries of a controller: the tuning defaults, and for PID also the velocity and
    acceleration feed-forward when the start has them (a tuned PID is a real competitor)."""
    params = DEFAULT_PARAMS.get(ctl)
    if ctl == "pid" and preset.pid.kv > 0 and preset.pid.ka > 0:
        params = params + ",kv,ka"
    return make_space(ctl, params)


def prepare_controller(ctl: str, preset, train, horizon: float, ts: TuneSettings, out: str,
                       hook: Callable = lambda stage: None, log: Callable = print) -> dict:
    """Choose the start, measure the costs and plan the budget of one controller (cost.json).

    Run for every controller before any optimisation, so a budget too small for some
    controller's measured costs stops the study before anything is optimised.
    """
    d = os.path.join(out, "tune", ctl)
    cost_path = os.path.join(d, "cost.json")
    if os.path.exists(cost_path):
        return _load_json(cost_path)
    space = study_space(ctl, preset)
    batch = int(np.shape(train[0].J_m)[0])
    name, base, gf, obj, u0, scores, n_eval = choose_start(space, preset, train, horizon, log)
    m = study_budget.measure(obj, u0, ts.popsize, ts.repeats)
    ratio = float((ts.grad_cost_ratio or {}).get(ctl, m["ratio"]))
    start_cost = n_eval * (batch if ts.budget.unit == "rollouts" else m["t_value_s"])
    plan = study_budget.plan(ts.budget, batch, ts.popsize, ratio, m, start_cost)
    cost = {"start": name, "gain_form": gf, "start_scores": scores, "start_evaluations": n_eval,
            "start_cost": start_cost, "u0": [float(v) for v in u0], "measured": m, "ratio": ratio,
            "batch": batch, "plan": plan}
    os.makedirs(d, exist_ok=True)
    io.write_json(cost_path, cost)
    hook(f"{ctl}:measured")
    return cost


def tune_controller(ctl: str, preset, train, horizon: float, ts: TuneSettings, out: str,
                    hook: Callable = lambda stage: None, progress: bool = True, log: Callable = print) -> dict:
    """Tune one controller (or continue its checkpoints); write DIR/tuned_<ctl>.toml; return result.json."""
    d = os.path.join(out, "tune", ctl)
    res_path = os.path.join(d, "result.json")
    if os.path.exists(res_path):
        return _load_json(res_path)
    space = study_space(ctl, preset)
    cost = prepare_controller(ctl, preset, train, horizon, ts, out, hook, log)
    base, gf = {n: (p, g) for n, p, g in candidates(preset, ctl)}[cost["start"]]
    obj = objective(space, preset, base, gf, train, horizon)
    u0 = np.asarray(cost["u0"], float)
    plan = cost["plan"]
    log(f"  {ctl}: start {cost['start']}, ρ = {cost['ratio']:.3g}, {plan['adam_steps']} Adam steps, "
        f"{plan['cmaes_generations']} CMA-ES generations of {ts.popsize}")
    adam = run_adam(obj, u0, ts, plan, os.path.join(d, "adam.npz"), hook, ctl, progress)
    cma_path = os.path.join(d, "cmaes.json")
    if not os.path.exists(cma_path):
        io.write_json(cma_path, run_cmaes(obj, space, u0, ts, plan, ctl, progress))
        hook(f"{ctl}:cmaes")
    cma = _load_json(cma_path)
    use_cma = cma["loss"] < adam["best_loss"]  # ties go to Adam
    best_u = np.asarray(cma["u"] if use_cma else adam["best_u"], float)
    tuned = jax.tree_util.tree_map(np.asarray, space.apply(jnp.asarray(best_u), base))
    which = "cmaes" if use_cma else "adam"
    desc = (f"tuned by anfc study from preset {preset.name!r} ({ctl}, start {cost['start']}, {which}, "
            f"budget {ts.budget.amount:g} {ts.budget.unit})")
    tp = to_preset(preset, ctl, tuned, cost["gain_form"], f"{preset.name}-study-{ctl}", desc)
    presets.save(tp, os.path.join(out, f"tuned_{ctl}.toml"))
    result = {"controller": ctl, "optimizer": which, "start": cost["start"], "gain_form": cost["gain_form"],
              "train_loss": {"adam": adam["best_loss"], "cmaes": cma["loss"]},
              "tuned": space.describe(best_u), "budget_used": budget_used(ts, cost, adam, cma)}
    io.write_json(res_path, result)
    hook(f"{ctl}:done")
    return result


def budget_used(ts: TuneSettings, cost: dict, adam: dict, cma: dict) -> dict:
    """What was spent, in both units, per part (rollouts of Adam charged at the ratio ρ)."""
    b, m = cost["batch"], cost["measured"]
    a_roll = study_budget.adam_rollouts(adam["step"], b, cost["ratio"])
    c_roll = study_budget.cmaes_rollouts(cma["generations"], ts.popsize, b)
    s_roll = cost["start_evaluations"] * b
    s_sec = cost["start_evaluations"] * m["t_value_s"]
    return {"unit": ts.budget.unit, "budget": ts.budget.amount, "grad_cost_ratio": cost["ratio"],
            "grad_cost_ratio_measured": m["ratio"], "batch": b,
            "start": {"evaluations": cost["start_evaluations"], "rollouts": s_roll, "seconds": s_sec},
            "adam": {"steps": adam["step"], "rollouts": a_roll, "seconds": adam["elapsed"]},
            "cmaes": {"generations": cma["generations"], "popsize": ts.popsize, "rollouts": c_roll,
                      "seconds": cma["seconds"]},
            "total_rollouts": s_roll + a_roll + c_roll,
            "total_seconds": s_sec + adam["elapsed"] + cma["seconds"],
            "compile_seconds": m["compile_s"]}
