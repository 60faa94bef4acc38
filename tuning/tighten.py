"""``--tighten``: the smallest tracking funnel a re-tuned controller still keeps.

Level by level φ∞1 and φ0_1 shrink by ``tighten_factor``; at each level the controller is
re-tuned by the engine (start = the last level that passed, ``tighten_steps`` Adam steps on
fresh minibatches, validated against the tighter F1) and scored on the held-out cases. The
search stops at the first level whose held-out share of samples outside F1 is above 1 % (or
with a diverged run); the last level that passed is written to ``tightened.toml``.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from anfc_jax.config import presets
from anfc_jax.sim.params import FunnelParams

from . import evaluate
from .engine import Engine

MAX_VIOLATION = 0.01  # held-out share of samples outside F1 a level may have
MAX_LEVELS = 40
PAPER_PHIINF1 = 0.028  # rad, the paper's φ∞1 (for the report)


def _scaled_spec(spec: FunnelParams, f: float) -> FunnelParams:
    scale = np.array([f, 1.0, 1.0, 1.0])
    return FunnelParams(np.asarray(spec.phi0) * scale, np.asarray(spec.phiinf) * scale, np.asarray(spec.a))


def run(job, tuned_preset: presets.Preset, holdout_set) -> dict:
    """The levels tried (history.json entry ``tighten``); writes ``tightened.toml`` if one passed."""
    c, s = job.cfg, job.setup
    ctrl = c.controller
    spec0 = tuned_preset.spec
    settings = dataclasses.replace(s.settings, init="start", global_stage="none", optimizer="adam",
                                   adam=dataclasses.replace(s.settings.adam, steps=max(c.tighten_steps, 1),
                                                            patience=0))
    T = float(s.preset.sim.horizon if c.holdout_horizon is None else c.holdout_horizon)
    current, levels, best, f = tuned_preset, [], None, 1.0
    for _ in range(MAX_LEVELS):
        f *= c.tighten_factor
        spec = _scaled_spec(spec0, f)
        phi = float(spec.phiinf[0])
        level = evaluate.with_spec_f1(current, spec)
        eng = Engine(level, settings, log=lambda *_: None, progress=False)
        try:
            start = eng.prepare()
        except ValueError as exc:  # the level's start lies outside the bounds
            levels.append({"phiinf1": phi, "error": str(exc)})
            break
        if c.tighten_steps:
            eng.adam(start, None)
        res = eng.result()
        params = start.train.params(np.asarray(res["u"], float))
        cand = evaluate.to_preset(level, ctrl, params, start.gain_form, f"{tuned_preset.name}-tight",
                                  f"{tuned_preset.description}; tightened to phiinf1 = {phi:.4g}")
        ev = evaluate.holdout(ctrl, cand.params(ctrl), cand.sim, holdout_set, spec, T)
        ok = ev["violation_share_samples"] <= MAX_VIOLATION and ev["diverged"] == 0
        levels.append({"phiinf1": phi, "violation_share_samples": ev["violation_share_samples"],
                       "violation_rate_runs": ev["violation_rate_runs"], "diverged": ev["diverged"],
                       "max_abs_e1_after_p95": ev["max_abs_e1_after_p95"], "ok": ok})
        job.log(f"tighten: phiinf1 = {phi:.4g}: held-out share of samples outside F1 "
                f"{ev['violation_share_samples']:.4f}{'' if ok else ' > 1 %: stop'}")
        if not ok:
            break
        current, best = cand, (phi, cand)
    res = {"levels": levels, "paper_phiinf1": PAPER_PHIINF1, "start_phiinf1": float(np.asarray(spec0.phiinf)[0])}
    if best is not None:
        phi, cand = best
        presets.save(cand, os.path.join(job.out, "tightened.toml"))
        res["smallest_phiinf1"] = phi
        res["preset"] = "tightened.toml"
    return res
