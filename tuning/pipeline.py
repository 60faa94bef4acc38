"""``anfc-tune``: one tuning job of the engine (``engine.py``) with its files.

    open_job       : validate the options, check --out and the checkpoint; nothing written yet
    engine stages  : prepare (validation set, effort budget, start choice) → global (CMA-ES if
                     the start diverges or saturates) → local (Adam / CMA-ES / both, validated)
    evaluate_stage : the selected point as DIR/tuned.toml (the preset as given when nothing
                     validated beat it), held-out scores before/after, the paper's two cases
    report         : optional CMA-ES baseline and --tighten, figures, history.json

The checkpoint (checkpoint.py) holds the engine's state and Adam's, so ``resume`` continues
bit-identically; the CMA-ES stages are not resumable mid-way (they are re-run, deterministic).
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable, Optional

import numpy as np

from anfc_jax import files
from anfc_jax.config import presets

from . import baseline as baseline_mod
from . import checkpoint, data, evaluate
from . import tighten as tighten_mod
from .config import Setup, TuneConfig, fingerprint, validate
from .engine import Engine


@dataclasses.dataclass
class Job:
    """What every stage reads: the validated setup, the output folder, the engine."""

    setup: Setup
    out: str
    fp: dict
    engine: Engine
    log: Callable = print

    @property
    def cfg(self) -> TuneConfig:
        return self.setup.cfg

    def write_history(self, adam_state: Optional[dict], extra: Optional[dict] = None) -> dict:
        st = self.engine.state
        h = {"config": self.fp, "start": st.get("start"), "steps": (adam_state or {}).get("history", []),
             "stopped": (adam_state or {}).get("stopped", ""), "validations": st["validations"],
             "cmaes": st.get("cmaes"), "rollouts": st["rollouts"],
             "wall_s": (adam_state or {}).get("elapsed", 0.0), **(extra or {})}
        files.write_json(os.path.join(self.out, "history.json"), h)
        return h

    def checkpoint(self, adam_state: dict) -> None:
        checkpoint.save(checkpoint.path_in(self.out), self.fp, self.engine.state, adam_state)
        self.write_history(adam_state)


def open_job(c: TuneConfig, out: str, resume: bool, overwrite: bool, log=print, progress: bool = True):
    """(Job, restored) where restored = (engine state, Adam state) on --resume, else None.

    Every check of the input and of --out comes first; only then is --out created.
    """
    s = validate(c)
    fp = fingerprint(s)
    checkpoint.check_out(out, resume, overwrite)
    eng = Engine(s.preset, s.settings, log, progress)
    restored = None
    if resume:
        names = [n for n, _, _ in eng.candidates()]
        restored = checkpoint.restore(checkpoint.path_in(out), fp, eng.adam_config(), s.space.size, names)
    os.makedirs(out, exist_ok=True)
    return Job(s, out, fp, eng, log), restored


def run_engine(job: Job, restored, stop_after: Optional[int]):
    """(start, Adam state or None, finished) of the engine's stages, checkpointed."""
    eng, c = job.engine, job.cfg
    if restored is not None:
        eng.state, adam_state = restored
        start = eng.start_from_record()
    else:
        start = eng.prepare()
        adam_state = None
    start = eng.global_stage(start)
    if adam_state is None:
        from . import optimize

        adam_state = optimize.init_state(np.asarray(start.u0), eng.adam_config())
    job.checkpoint(adam_state)
    if c.optimizer in ("adam", "both"):
        adam_state = eng.adam(start, adam_state, stop_after=stop_after, checkpoint=job.checkpoint,
                              checkpoint_every=c.checkpoint_every)
        if adam_state["step"] < eng.adam_config().steps and not adam_state["stopped"]:
            return start, adam_state, False
    if c.optimizer in ("cmaes", "both"):
        eng.local_cmaes(start)
        job.checkpoint(adam_state)
    return start, adam_state, True


@dataclasses.dataclass(frozen=True)
class Tuned:
    """The tuned controller and its scores."""

    preset: presets.Preset  # the tuned preset (tuned.toml)
    result: dict  # engine.result()
    holdout: dict  # {"before": scores, "after": scores}
    cases: dict  # {"before": paper_cases, "after": paper_cases}
    holdout_set: data.Cases


def tuned_preset(job: Job, start, result: dict, steps: int) -> presets.Preset:
    """The selected point as a complete preset; the preset as given (exactly) if nothing beat it."""
    s, c = job.setup, job.cfg
    pre, ctrl = s.preset, c.controller
    if result["is_given"] or not result["beats_given"]:
        return pre
    params = start.train.params(np.asarray(result["u"], float))
    desc = (f"tuned by anfc-tune from preset {pre.name!r} ({ctrl}, start {start.name}, gain_form "
            f"{start.gain_form}, {c.optimizer}, {steps} steps, batch {c.batch}; selected {result['where']})")
    return evaluate.to_preset(pre, ctrl, params, start.gain_form, f"{pre.name}-tuned-{ctrl}", desc)


def holdout_cases(job: Job) -> tuple[data.Cases, float]:
    s, c = job.setup, job.cfg
    T = float(s.preset.sim.horizon if c.holdout_horizon is None else c.holdout_horizon)
    st = s.settings
    hs = data.holdout_stream(s.preset, c.seed, T, families=st.families, kinds=st.kinds,
                             variation_pct=st.variation_pct, table=st.table)
    return hs.cases(range(c.holdout)), T


def evaluate_stage(job: Job, start, adam_state: dict) -> Tuned:
    """Write tuned.toml; score the preset as given and the tuned one on the held-out cases and
    the paper's two cases."""
    s, c = job.setup, job.cfg
    pre, ctrl = s.preset, c.controller
    res = job.engine.result()
    job.log(res["line"])
    tp = tuned_preset(job, start, res, adam_state["step"])
    presets.save(tp, os.path.join(job.out, "tuned.toml"))
    cases, T = holdout_cases(job)
    pairs = {"before": (pre.params(ctrl), pre.sim), "after": (tp.params(ctrl), tp.sim)}
    ev = {k: evaluate.holdout(ctrl, p, sim, cases, pre.spec, T) for k, (p, sim) in pairs.items()}
    sens = None if pre.sim.sensor.ideal else pre.sensor_params()
    pc = {k: evaluate.paper_cases(ctrl, p, sim, pre.plant, pre.spec, pre.ramp, sensor=sens)
          for k, (p, sim) in pairs.items()}
    b, a = ev["before"], ev["after"]
    job.log(f"held-out ({c.holdout} runs, {T:g} s): runs outside F1 {b['violation_rate_runs']:.3f} -> "
            f"{a['violation_rate_runs']:.3f}, p95 max|e1| after transient {b['max_abs_e1_after_p95']} -> "
            f"{a['max_abs_e1_after_p95']}, mean TV(u) {b['tv_u_mean']} -> {a['tv_u_mean']}, diverged "
            f"{b['diverged']} -> {a['diverged']}")
    return Tuned(tp, res, ev, pc, cases)


def report(job: Job, start, adam_state: dict, tuned: Tuned) -> dict:
    """Baseline and tighten (if asked), figures, and the final history.json entries."""
    c, s = job.cfg, job.setup
    extra = {"result": tuned.result, "tuned": s.space.describe(np.asarray(tuned.result["u"], float)),
             "holdout": tuned.holdout, "tuned_preset": "tuned.toml",
             "paper_cases": {k: {case: v["metrics"] for case, v in cs.items()} for k, cs in tuned.cases.items()}}
    base_res = None
    if c.baseline:
        base_res = extra["baseline"] = baseline_mod.run(job, start, adam_state, tuned.holdout_set)
    if c.tighten:
        extra["tighten"] = tighten_mod.run(job, tuned.preset, tuned.holdout_set)
    if c.figures:
        from . import report as figures

        figures.loss_curve(adam_state.get("history", []), job.engine.state["validations"], base_res,
                           os.path.join(job.out, "loss.png"), c.batch)
        figures.before_after(tuned.cases["before"], tuned.cases["after"], c.controller,
                             os.path.join(job.out, "before_after.png"), (s.preset.name, tuned.preset.name))
    return extra


def tune(c: TuneConfig, out: str, resume: bool = False, overwrite: bool = False,
         stop_after: Optional[int] = None, progress: bool = True, log=print) -> dict:
    """Run (or resume) a tuning job writing into ``out``; returns the history dict."""
    t_wall = time.perf_counter()
    job, restored = open_job(c, out, resume, overwrite, log, progress)
    with files.OutLock(out, "anfc-tune"):  # one writer per folder (a crashed run's lock is stale)
        start, adam_state, finished = run_engine(job, restored, stop_after)
        if not finished:
            log(f"stopped after step {adam_state['step']} of {job.engine.adam_config().steps} (--stop-after); "
                f"continue with --resume")
            return job.write_history(adam_state)
        tuned = evaluate_stage(job, start, adam_state)
        extra = report(job, start, adam_state, tuned)
        extra["total_wall_s"] = time.perf_counter() - t_wall
        return job.write_history(adam_state, extra)
