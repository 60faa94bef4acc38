"""The tuning pipeline behind ``anfc-tune``, as stages over a small typed state.

    open_job      : validate the options, check --out and the checkpoint; nothing written yet
    choose_start  : "start" (the preset as given), "cascade" (model-based bandwidth cascade,
                    derived gain form; cascade.py) or "auto": the cascade whenever none of its
                    training runs diverges (DSC controllers), else the start with the lower loss
    global_stage  : optional CMA-ES over u (σ = 2 log-units) before the local stage
    local_stage   : optax Adam (default) or CMA-ES at the same number of rollouts
    evaluate_stage: tuned preset, held-out scores before/after, the paper's two cases
    report        : optional CMA-ES baseline and --tighten, figures, history.json

A ``Job`` carries what every stage reads (setup, --out, training batch); a ``Start`` is the
chosen start point with its objective; the optimiser state is ``optimize``'s dict. The
checkpoint (checkpoint.py) holds the start record and that state, so ``resume`` continues
bit-identically.
"""
from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from typing import Any, Callable, Optional

import jax.numpy as jnp
import numpy as np

from anfc_jax import io
from anfc_jax.config import presets
from anfc_jax.sim import controllers

from . import baseline as baseline_mod
from . import cascade, checkpoint, evaluate, optimize, problem
from . import tighten as tighten_mod
from .config import Setup, TuneConfig, fingerprint, validate


@dataclasses.dataclass(frozen=True)
class Job:
    """What every stage reads: the validated setup, the output folder, the training batch."""

    setup: Setup
    out: str
    fp: dict  # config.fingerprint(setup)
    plants: Any  # stacked PlantParams, (B,) leaves
    refs: Any  # stacked RefParams
    log: Callable = print

    @property
    def cfg(self) -> TuneConfig:
        return self.setup.cfg

    def write_history(self, start: dict, state: dict, extra: Optional[dict] = None) -> dict:
        h = {"config": self.fp, "start": start, "steps": state["history"], "stopped": state["stopped"],
             "wall_s": state["elapsed"], **(extra or {})}
        io.write_json(os.path.join(self.out, "history.json"), h)
        return h

    def checkpoint(self, start: dict, state: dict) -> None:
        checkpoint.save(checkpoint.path_in(self.out), self.fp, start, state)
        self.write_history(start, state)


@dataclasses.dataclass(frozen=True)
class Start:
    """The chosen start point and the objective around it."""

    record: dict  # name, gain_form, scores, ..., u0: what history.json and the checkpoint keep
    base: Any  # controller params of the start (entries not tuned keep these values)
    gain_form: str
    objective: problem.Objective
    u0: np.ndarray  # start of the local stage (after the global stage, if any)


def candidates(s: Setup) -> dict:
    """Start candidates: name -> (controller params, gain form)."""
    pre, ctrl = s.preset, s.cfg.controller
    out = {}
    if s.cfg.init in ("auto", "start"):
        out["start"] = (pre.params(ctrl), pre.sim.gain_form)
    if s.cfg.init in ("auto", "cascade") and controllers.get(ctrl).dsc:
        out["cascade"] = (cascade.cascade_params(pre, ctrl), "derived")
    return out


def open_job(c: TuneConfig, out: str, resume: bool, overwrite: bool, log=print):
    """(Job, restored) where restored = (start record, optimiser state) on --resume, else None.

    Every check of the input and of --out comes first; only then is --out created.
    """
    s = validate(c)
    fp = fingerprint(s)
    checkpoint.check_out(out, resume, overwrite)
    restored = None
    if resume:
        restored = checkpoint.restore(checkpoint.path_in(out), fp, s.adam, s.space.size, candidates(s))
    plants, refs = problem.training_set(s.preset, c.batch, c.perturb, c.seed, c.horizon)
    os.makedirs(out, exist_ok=True)
    return Job(s, out, fp, plants, refs, log), restored


def _objective(job: Job, base, gain_form: str) -> problem.Objective:
    return problem.make_objective(job.setup, base, gain_form, job.plants, job.refs, job.setup.preset.spec)


CASCADE_SLACK = 3.0  # auto start: the cascade if its training loss is within this factor of the best
# (measured: default preset 0.55 vs 0.24, cascade kept; realistic 1.06 vs 0.18, its chattering cascade not)


def choose_start(job: Job) -> Start:
    """Score each candidate on the training batch and pick one (see the module docstring)."""
    s, init = job.setup, job.cfg.init
    scores, notes, diverging, found = {}, {}, {}, {}
    for name, (params, gf) in candidates(s).items():
        try:
            u = s.space.encode(params)
        except ValueError as exc:
            if init != "auto":
                raise
            notes[name] = str(exc)
            continue
        obj = _objective(job, params, gf)
        val, parts = obj.value(jnp.asarray(u))
        scores[name] = float(val)
        diverging[name] = float(parts["diverged_runs"]) > 0
        found[name] = (params, gf, obj, u)
    if not scores:
        raise ValueError(f"no start point lies inside the bounds: {notes}")
    best = min(scores, key=lambda k: scores[k] if math.isfinite(scores[k]) else math.inf)
    if ("cascade" in scores and math.isfinite(scores["cascade"]) and not diverging["cascade"]
            and scores["cascade"] <= CASCADE_SLACK * scores[best]):
        name = "cascade"  # measured: it generalises where other starts over-fit (docs/tuning.md)
    else:  # e.g. under real sensors the cascade's ideal-sensor bandwidths chatter (loss 6× the preset's)
        name = best
    params, gf, obj, u = found[name]
    job.log(f"start point: {name} (loss {scores[name]:.4g}; candidates {scores})")
    record = {"name": name, "gain_form": gf, "scores": scores, "diverging": diverging, "notes": notes,
              "u0": [float(v) for v in u]}
    return Start(record, params, gf, obj, np.asarray(u, float))


def resume_start(job: Job, record: dict) -> Start:
    """The Start of a checkpoint's start record (its u0 already includes the global stage)."""
    params, gf = candidates(job.setup)[record["name"]]
    return Start(record, params, gf, _objective(job, params, gf), np.asarray(record["u0"], float))


def global_stage(job: Job, start: Start) -> Start:
    """CMA-ES (σ = 2) from the start; its best point replaces u0 only if it beats the start."""
    c, sp = job.cfg, job.setup.space
    if c.global_stage != "cmaes" or not c.global_generations:
        return start
    g = optimize.run_cmaes(start.objective.population_value, start.u0, sp.lower(), sp.upper(), sigma=2.0,
                           popsize=c.popsize, generations=c.global_generations, seed=c.seed)
    job.log(f"global CMA-ES stage: best loss {g['loss']:.4g}")
    better = g["loss"] < start.record["scores"][start.record["name"]]
    u0 = np.asarray(g["u"], float) if better else start.u0
    record = {**start.record, "u0": [float(v) for v in u0],
              "global": {"best_loss": g["loss"], "history": g["history"],
                         "rollouts": c.global_generations * c.popsize * c.batch}}
    return dataclasses.replace(start, record=record, u0=u0)


def adam_stage(job: Job, start: Start, state: dict, stop_after: Optional[int], progress: bool) -> dict:
    """Adam steps from ``state`` with a progress bar, checkpointing every --checkpoint-every."""
    from tqdm import tqdm

    c = job.cfg
    bar = tqdm(total=c.steps, initial=state["step"], disable=not progress, desc=f"tune {c.controller}",
               dynamic_ncols=True, file=sys.stderr)

    def on_step(rec):
        bar.update(1)
        bar.set_postfix_str(f"loss={rec['loss']:.4g} bar={rec['barrier']:.3g} trk={rec['track']:.3g} "
                            f"eff={rec['effort']:.2g} div={rec['diverged']:.2g} |g|={rec['grad_norm']:.2g}")

    state = optimize.run_adam(start.objective.value_and_grad, state, job.setup.adam, stop_after=stop_after,
                              on_step=on_step, checkpoint=lambda st: job.checkpoint(start.record, st),
                              checkpoint_every=c.checkpoint_every)
    bar.close()
    return state


def cmaes_stage(job: Job, start: Start, state: dict) -> dict:
    """CMA-ES at Adam's budget: steps // popsize generations of popsize candidates. Its best
    point replaces the start only if it is better (as in the global stage)."""
    c, sp = job.cfg, job.setup.space
    if state["step"] >= c.steps:
        return state
    r = optimize.run_cmaes(start.objective.population_value, np.asarray(state["u"]), sp.lower(), sp.upper(),
                           c.cmaes_sigma, c.popsize, optimize.cmaes_generations(c.steps, c.popsize), c.seed)
    start_loss = float(start.objective.value(jnp.asarray(start.u0))[0])
    better = r["loss"] <= start_loss
    state["best_u"] = jnp.asarray(r["u"] if better else start.u0)
    state["best_loss"] = r["loss"] if better else start_loss
    state["step"] = c.steps
    state["history"] = [{"step": h["generation"], "loss": h["best_loss"], "gen_median": h["gen_median"],
                         "wall_s": h["wall_s"], "rollouts": (h["generation"] + 1) * c.popsize * c.batch}
                        for h in r["history"]]
    state["stopped"] = "cmaes: generations done" + ("" if better else "; no candidate beat the start")
    job.checkpoint(start.record, state)
    return state


def local_stage(job: Job, start: Start, state: dict, stop_after: Optional[int], progress: bool):
    """(state, rollouts spent) of the local optimiser."""
    c = job.cfg
    if c.optimizer == "adam":
        state = adam_stage(job, start, state, stop_after, progress)
        return state, state["step"] * c.batch
    state = cmaes_stage(job, start, state)
    return state, optimize.cmaes_generations(c.steps, c.popsize) * c.popsize * c.batch


@dataclasses.dataclass(frozen=True)
class Tuned:
    """The tuned controller and its scores."""

    preset: presets.Preset  # the tuned preset (tuned.toml)
    holdout: dict  # {"before": scores, "after": scores}
    cases: dict  # {"before": paper_cases, "after": paper_cases}
    holdout_set: tuple  # (plants, refs)


def evaluate_stage(job: Job, start: Start, state: dict) -> Tuned:
    """Write tuned.toml; score start and tuned parameters on the held-out set and paper cases."""
    s, c = job.setup, job.cfg
    pre, ctrl = s.preset, c.controller
    tuned = s.space.apply(jnp.asarray(state["best_u"]), start.base)
    desc = (f"tuned by anfc-tune from preset {pre.name!r} ({ctrl}, start {start.record['name']}, "
            f"gain_form {start.gain_form}, {state['step']} {c.optimizer} steps, batch {c.batch})")
    tp = evaluate.to_preset(pre, ctrl, tuned, start.gain_form, f"{pre.name}-tuned-{ctrl}", desc)
    presets.save(tp, os.path.join(job.out, "tuned.toml"))
    h_set = problem.holdout_set(pre, c.holdout, c.perturb, c.seed, c.holdout_horizon)
    pairs = {"before": (pre.params(ctrl), pre.sim), "after": (tp.params(ctrl), tp.sim)}
    sens = pre.sensor_params()
    ev = {k: evaluate.holdout(ctrl, p, sim, *h_set, pre.spec, c.holdout_horizon, sensor=sens)
          for k, (p, sim) in pairs.items()}
    cases = {k: evaluate.paper_cases(ctrl, p, sim, pre.plant, pre.spec, pre.ramp, sensor=sens)
             for k, (p, sim) in pairs.items()}
    b, a = ev["before"], ev["after"]
    job.log(f"held-out ({c.holdout} runs, {c.holdout_horizon:g} s): violation rate {b['violation_rate']:.4f} -> "
            f"{a['violation_rate']:.4f}, max|e1| after transient {b['max_abs_e1_after']} -> "
            f"{a['max_abs_e1_after']}, diverged {b['n_diverged']} -> {a['n_diverged']}")
    return Tuned(tp, ev, cases, h_set)


def report(job: Job, start: Start, state: dict, rollouts: int, tuned: Tuned) -> dict:
    """Baseline and tighten (if asked), figures, and the final history.json entries."""
    c, s = job.cfg, job.setup
    extra = {"tuned": s.space.describe(jnp.asarray(state["best_u"])), "best_train_loss": state["best_loss"],
             "rollouts": rollouts, "holdout": tuned.holdout,
             "paper_cases": {k: {case: v["metrics"] for case, v in cs.items()} for k, cs in tuned.cases.items()},
             "tuned_preset": "tuned.toml"}
    base_res = None
    if c.baseline:
        base_res = extra["baseline"] = baseline_mod.run(job, start, state, tuned.holdout_set)
    if c.tighten:
        extra["tighten"] = tighten_mod.run(s, tuned.preset, start.gain_form, job.plants, job.refs,
                                           tuned.holdout_set, job.out, job.log)
    if c.figures:
        from . import report as figures

        figures.loss_curve(state["history"], base_res, os.path.join(job.out, "loss.png"), c.batch)
        figures.before_after(tuned.cases["before"], tuned.cases["after"], c.controller,
                             os.path.join(job.out, "before_after.png"), (s.preset.name, tuned.preset.name))
    return extra


def tune(c: TuneConfig, out: str, resume: bool = False, overwrite: bool = False,
         stop_after: Optional[int] = None, progress: bool = True, log=print) -> dict:
    """Run (or resume) a tuning job writing into ``out``; returns the history dict."""
    t_wall = time.perf_counter()
    job, restored = open_job(c, out, resume, overwrite, log)
    with io.OutLock(out, "anfc-tune"):  # one writer per folder (a crashed run's lock is stale)
        return _tune(job, restored, c, stop_after, progress, log, t_wall)


def _tune(job, restored, c: TuneConfig, stop_after, progress, log, t_wall) -> dict:
    if restored is not None:
        start, state = resume_start(job, restored[0]), restored[1]
    else:
        start = global_stage(job, choose_start(job))
        state = optimize.init_state(jnp.asarray(start.u0), job.setup.adam)
    state, rollouts = local_stage(job, start, state, stop_after, progress)
    if state["step"] < c.steps and not state["stopped"]:
        log(f"stopped after step {state['step']} of {c.steps} (--stop-after); continue with --resume")
        return job.write_history(start.record, state)
    tuned = evaluate_stage(job, start, state)
    extra = report(job, start, state, rollouts, tuned)
    extra["total_wall_s"] = time.perf_counter() - t_wall
    return job.write_history(start.record, state, extra)
