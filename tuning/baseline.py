"""The CMA-ES baseline of ``--baseline``: CMA-ES from the same start on the same batch, with
the rollouts the local stage spent (one Adam step = B rollouts, one generation = P·B)."""
from __future__ import annotations

import os

import jax.numpy as jnp

from anfc_jax.config import presets

from . import evaluate, optimize


def run(job, start, state: dict, holdout_set: tuple) -> dict:
    """Run the baseline, write ``baseline_cmaes.toml``; its history.json entry."""
    c, s = job.cfg, job.setup
    pre, ctrl = s.preset, c.controller
    gens = optimize.cmaes_generations(state["step"], c.popsize)
    b = optimize.run_cmaes(start.objective.population_value, start.u0, s.space.lower(), s.space.upper(),
                           c.cmaes_sigma, c.popsize, gens, c.seed)
    params = s.space.apply(jnp.asarray(b["u"]), start.base)
    bp = evaluate.to_preset(pre, ctrl, params, start.gain_form, f"{pre.name}-cmaes-{ctrl}", "CMA-ES baseline")
    presets.save(bp, os.path.join(job.out, "baseline_cmaes.toml"))
    res = {"optimizer": "cmaes", "generations": gens, "popsize": c.popsize, "rollouts": gens * c.popsize * c.batch,
           "best_train_loss": b["loss"], "history": b["history"],
           "holdout": evaluate.holdout(ctrl, bp.params(ctrl), bp.sim, *holdout_set, pre.spec, c.holdout_horizon,
                                       sensor=pre.sensor_params())}
    job.log(f"CMA-ES baseline at {res['rollouts']} rollouts: train loss {b['loss']:.4g} (local stage "
            f"{state['best_loss']:.4g}); held-out violation rate {res['holdout']['violation_rate']:.4f}, "
            f"max|e1| {res['holdout']['max_abs_e1_after']}")
    return res
