"""Scoring a tuned controller: held-out batch, the paper's two cases, and the tuned preset.

Violations are counted against F1 = the user's specification and, for a controller with
funnels of its own (ANFC), F2..F4 = its own (tuned) ones (``eval_spec``). A diverged run
counts every sample from its divergence on as a violation (``score_batch``).
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from anfc_jax.experiments.engine import run_sensors
from anfc_jax.config import presets
from anfc_jax.sim import controllers, references, rollout
from anfc_jax.sim.params import FunnelParams

from .problem import HOLDOUT_NOISE


def eval_spec(controller: str, params, spec: FunnelParams) -> FunnelParams:
    """The funnels violations are counted against: F1 = spec; F2..F4 = the controller's own
    where it has them, else the spec's."""
    if not controllers.get(controller).own_funnel:
        return spec
    own = [np.asarray(getattr(params, f), float).copy() for f in FunnelParams._fields]
    for v, s in zip(own, spec):
        v[0] = float(np.asarray(s)[0])
    return FunnelParams(*own)


def score_batch(metrics: dict, horizon: float) -> dict:
    """Held-out scores from a batch of rollout metrics (leading axis = run); horizon in s.

    violation_rate is the share of *samples* (over all runs) with |e1| >= F1 (compare's
    summary uses the same key for a share of runs; history.json keeps this meaning).
    Named apart from ``experiments.compare.summarize``, which summarises CSV rows.
    """
    m = {k: np.asarray(v) for k, v in metrics.items()}
    div = m["diverged"].astype(bool)
    t_div = np.where(np.isfinite(m["t_diverged"]), m["t_diverged"], horizon)
    lost = np.clip(1.0 - t_div / horizon, 0.0, 1.0)
    per_surf = m["violation_fraction_per_surface"]  # (B, 4)
    per_surf = np.where(div[:, None], np.maximum(per_surf, lost[:, None]), per_surf)
    e1_after = np.where(div, np.inf, m["max_abs_e1_after"])

    def num(x):
        return float(x) if np.isfinite(x) else None

    return {
        "n_runs": int(div.size),
        "horizon_s": float(horizon),
        "violation_rate": float(np.mean(per_surf[:, 0])),
        "violation_rate_per_surface": [float(v) for v in np.mean(per_surf, axis=0)],
        "runs_with_violation": int(np.sum(per_surf[:, 0] > 0)),
        "runs_with_violation_any_surface": int(np.sum(np.any(per_surf > 0, axis=1))),
        "n_diverged": int(np.sum(div)),
        "max_abs_e1_after": num(np.max(e1_after)),  # None if any run diverged
        "median_max_abs_e1_after": num(np.median(e1_after)),
        "p95_max_abs_e1_after": num(np.percentile(e1_after, 95)),
        # effort over the non-diverged runs: torque total variation and share of saturated samples
        "tv_u_mean": num(np.mean(m["tv_u"][~div])) if (~div).any() else None,
        "saturated_share_mean": num(np.nanmean(m["saturated_share"][~div])) if (~div).any() else None,
        "rms_e1_after_mean": num(np.mean(m["rms_e1_after"][~div])) if (~div).any() else None,
    }


def holdout(controller: str, params, sim_cfg, plants, refs, spec: FunnelParams, horizon: float,
            sensor=None) -> dict:
    """Scores of one parameter set on a stacked batch of (plant, reference) pairs; ``sensor``: the
    preset's SensorParams for a non-ideal ``sim_cfg.sensor`` (each run gets its own noise seed)."""
    cfg = sim_cfg.replace(horizon=float(horizon), record=False, remat=False)
    n = len(jax.tree_util.tree_leaves(refs)[0])
    sens = None if cfg.sensor.ideal else run_sensors(sensor, HOLDOUT_NOISE + np.arange(n))
    res = rollout.batch_rollout(controller, cfg, params, plants, refs, eval_spec(controller, params, spec),
                                axes=(None, 0, 0, None, 0), sensor=sens)
    return score_batch(res.metrics, float(horizon))


def paper_cases(controller: str, params, sim_cfg, plant, spec: FunnelParams, ramp: float, sensor=None) -> dict:
    """Records and scores of the paper's two cases on the nominal plant (sim_cfg's horizon)."""
    cfg = sim_cfg.replace(record=True, remat=False)
    spec = eval_spec(controller, params, spec)
    out = {}
    for case in references.PAPER_CASES:
        res = rollout.rollout(controller, params, plant, references.paper_case(case, ramp=ramp), spec, cfg,
                              sensor=sensor)
        m = score_batch(jax.tree_util.tree_map(lambda x: np.asarray(x)[None], res.metrics), cfg.horizon)
        rec = res.record
        out[case] = {"metrics": m, "t": np.asarray(rec.t), "e": np.asarray(rec.e), "F": np.asarray(rec.F),
                     "diverged": bool(res.diverged)}
    return out


def _floats(x) -> tuple:
    return tuple(float(v) for v in np.asarray(x, float).reshape(-1))


def to_preset(pre: presets.Preset, controller: str, params, gain_form: str, name: str, desc: str) -> presets.Preset:
    """A complete preset with ``controller``'s parameters set to ``params`` (TOML round trip)."""
    entry = controllers.get(controller)
    old = getattr(pre, entry.section)
    kw = {"sim": pre.sim.replace(gain_form=gain_form)}
    if entry.dsc:
        spec = dataclasses.replace(old, k=_floats(params.k), lam=tuple(_floats(r) for r in np.asarray(params.lam)),
                                   m=_floats(params.m), gamma=_floats(params.gamma), sigma=_floats(params.sigma))
        if entry.own_funnel:
            spec = dataclasses.replace(spec, phi0=_floats(params.phi0), phiinf=_floats(params.phiinf),
                                       a=_floats(params.a))
        kw[entry.section] = spec
        kw["esn"] = dataclasses.replace(pre.esn, input_gain=float(np.asarray(params.esn.input_gain)),
                                        leak=float(np.asarray(params.esn.leak)))
    else:  # a table of scalars (PID)
        kw[entry.section] = type(old)(*(float(np.asarray(getattr(params, f))) for f in old._fields))
    p = pre.replace(name=name, description=desc, **kw)
    return presets.from_toml(presets.to_toml(p), "<tuned preset>")


def with_spec_f1(pre: presets.Preset, spec: FunnelParams) -> presets.Preset:
    """The preset with F1 (φ0_1, φ∞1) of its specification funnel set from ``spec``.

    The specification funnel is the ``[anfc]`` table's (``Preset.spec``).
    """
    f = pre.anfc
    phi0 = (float(np.asarray(spec.phi0)[0]),) + tuple(f.phi0[1:])
    phiinf = (float(np.asarray(spec.phiinf)[0]),) + tuple(f.phiinf[1:])
    p = pre.replace(anfc=dataclasses.replace(f, phi0=phi0, phiinf=phiinf))
    return presets.from_toml(presets.to_toml(p), "<tuned preset>")

