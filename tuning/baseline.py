"""The CMA-ES baseline of ``--baseline``: CMA-ES from the same start on the same training
stream (a generation of P candidates on one fresh minibatch), validated on the same set, at the
rollouts Adam spent (one Adam step = B rollouts, one generation = P·B). It is reported beside the
tuned preset and written to ``baseline_cmaes.toml``; it does not take part in the selection."""
from __future__ import annotations

import os

import numpy as np

from anfc_jax.config import presets

from . import evaluate, optimize, select
from .engine import CMAES_STEP


def run(job, start, adam_state: dict, holdout_set) -> dict:
    """Run the baseline, write ``baseline_cmaes.toml``; its history.json entry."""
    c, s, eng = job.cfg, job.setup, job.engine
    pre, ctrl = s.preset, c.controller
    gens = optimize.cmaes_generations(adam_state["step"], c.popsize)
    records = []

    def validate(where, u):
        records.append(eng.validate(start.val, u, where, keep=False))

    def pop(U, g):
        return start.train.population_value(U, eng.train_batch(CMAES_STEP + g))

    r = optimize.run_cmaes(pop, start.u0, s.space.lower(), s.space.upper(), c.cmaes_sigma, c.popsize, gens,
                           c.seed, validate=validate, val_every=c.val_every, prefix="baseline")
    best = min(records, key=lambda rec: tuple(rec["key"]))
    params = start.train.params(np.asarray(best["u"], float))
    bp = evaluate.to_preset(pre, ctrl, params, start.gain_form, f"{pre.name}-cmaes-{ctrl}", "CMA-ES baseline")
    presets.save(bp, os.path.join(job.out, "baseline_cmaes.toml"))
    T = float(pre.sim.horizon if c.holdout_horizon is None else c.holdout_horizon)
    res = {"optimizer": "cmaes", "generations": gens, "popsize": c.popsize, "rollouts": gens * c.popsize * c.batch,
           "selected": best["where"], "validation": best["summary"], "verdict": best["verdict"],
           "history": r["history"], "holdout": evaluate.holdout(ctrl, bp.params(ctrl), bp.sim, holdout_set,
                                                                pre.spec, T)}
    main = eng.state["best"]
    job.log(f"CMA-ES baseline at {res['rollouts']} rollouts: validation loss {best['summary']['loss']:.4g} "
            f"(selected point {main['summary']['loss']:.4g}; baseline "
            f"{'better' if select.better(best, main) else 'not better'}); held-out runs outside F1 "
            f"{res['holdout']['violation_rate_runs']:.3f}, p95 max|e1| after {res['holdout']['max_abs_e1_after_p95']}")
    return res
