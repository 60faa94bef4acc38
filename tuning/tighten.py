"""``--tighten``: the smallest tracking funnel a re-tuned controller still keeps.

Level by level φ∞1 and φ0_1 shrink by ``tighten_factor``; at each level the controller is
re-tuned for ``tighten_steps`` Adam steps against the tighter spec and scored on the
held-out set. The search stops at the first level with a held-out violation rate above
1 % (or a diverged run); the last level that passed is written to ``tightened.toml``.
"""
from __future__ import annotations

import dataclasses
import os

import jax.numpy as jnp
import numpy as np

from anfc_jax.config import presets
from anfc_jax.sim import controllers
from anfc_jax.sim.params import FunnelParams

from . import evaluate, optimize, problem

MAX_VIOLATION = 0.01  # held-out share of samples outside F1 a level may have
MAX_LEVELS = 40
PAPER_PHIINF1 = 0.028  # rad, the paper's φ∞1 (for the report)


def _scaled_spec(spec: FunnelParams, f: float) -> FunnelParams:
    scale = np.array([f, 1.0, 1.0, 1.0])
    return FunnelParams(np.asarray(spec.phi0) * scale, np.asarray(spec.phiinf) * scale, np.asarray(spec.a))


def _with_f1(params, spec: FunnelParams, own_funnel: bool):
    """Controller params whose own F1 (if it has funnels) is the spec's."""
    if not own_funnel:
        return params
    return params._replace(phi0=np.r_[float(spec.phi0[0]), np.asarray(params.phi0)[1:]],
                           phiinf=np.r_[float(spec.phiinf[0]), np.asarray(params.phiinf)[1:]])


def _retune(s, base, u, gain_form: str, plants, refs, spec: FunnelParams):
    """Best parameters after ``tighten_steps`` Adam steps from u (of ``base``) against ``spec``.

    The leaves keep the types of ``base`` (no conversion of the whole tree), so every level
    reuses the compiled objective of the main stage."""
    adam = dataclasses.replace(s.adam, steps=s.cfg.tighten_steps, patience=0)
    obj = problem.make_objective(s, base, gain_form, plants, refs, spec)
    st = optimize.run_adam(obj.value_and_grad, optimize.init_state(jnp.asarray(u), adam), adam)
    return s.space.apply(jnp.asarray(st["best_u"]), base)


def run(s, tuned_preset: presets.Preset, gain_form: str, plants, refs, holdout_set: tuple, out: str, log) -> dict:
    """The levels tried (history.json entry ``tighten``); writes ``tightened.toml`` if one passed."""
    c, ctrl = s.cfg, s.cfg.controller
    own = controllers.get(ctrl).own_funnel
    spec0 = tuned_preset.spec
    params, levels, best, f = tuned_preset.params(ctrl), [], None, 1.0
    for _ in range(MAX_LEVELS):
        f *= c.tighten_factor
        spec = _scaled_spec(spec0, f)
        phi = float(spec.phiinf[0])
        base = _with_f1(params, spec, own)
        try:
            u = s.space.encode(base)
        except ValueError as exc:  # the level's start lies outside the bounds
            levels.append({"phiinf1": phi, "error": str(exc)})
            break
        cand = _retune(s, base, u, gain_form, plants, refs, spec)
        ev = evaluate.holdout(ctrl, cand, tuned_preset.sim, *holdout_set, spec, c.holdout_horizon,
                             sensor=tuned_preset.sensor_params())
        ok = ev["violation_rate"] <= MAX_VIOLATION and ev["n_diverged"] == 0
        levels.append({"phiinf1": phi, "violation_rate": ev["violation_rate"], "n_diverged": ev["n_diverged"],
                       "max_abs_e1_after": ev["max_abs_e1_after"], "ok": ok})
        log(f"tighten: phiinf1 = {phi:.4g}: held-out violation rate {ev['violation_rate']:.4f}"
            f"{'' if ok else ' > 1 %: stop'}")
        if not ok:
            break
        params, best = cand, (phi, cand, spec)
    res = {"levels": levels, "paper_phiinf1": PAPER_PHIINF1, "start_phiinf1": float(np.asarray(spec0.phiinf)[0])}
    if best is not None:
        phi, cand, spec = best
        tp = evaluate.to_preset(tuned_preset, ctrl, cand, gain_form, f"{tuned_preset.name}-tight",
                                f"{tuned_preset.description}; tightened to phiinf1 = {phi:.4g}")
        presets.save(evaluate.with_spec_f1(tp, spec), os.path.join(out, "tightened.toml"))
        res["smallest_phiinf1"] = phi
        res["preset"] = "tightened.toml"
    return res
