"""Scoring a tuned controller (held-out cases, the paper's two cases) and writing it as a preset.

Scores are those of the one statistics module of the experiments
(``anfc_jax.experiments.stats.summarize_metrics``: ``violation_rate_runs``,
``max_abs_e1_p95``, ``tv_u_mean``, ``saturated_share_mean``, ``diverged``, ...: percentiles and
means over the non-diverged runs, the diverged count apart), so ``anfc-tune``, ``anfc study``
and ``anfc compare`` report the same numbers for the same runs. Violations are counted against
F1 = the user's specification and, for a controller with funnels of its own (ANFC), F2..F4 =
its own (tuned) ones (``eval_spec``); ``inner_violation_rate_runs`` is the share of runs with a
sample outside one of F2..F4 (a diverged run counts).
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from anfc_jax.config import presets
from anfc_jax.experiments import stats
from anfc_jax.sim import controllers, references, rollout
from anfc_jax.sim.params import FunnelParams


def eval_spec(controller: str, params, spec: FunnelParams) -> FunnelParams:
    """The funnels violations are counted against: F1 = spec; F2..F4 = the controller's own
    where it has them, else the spec's."""
    if not controllers.get(controller).own_funnel:
        return spec
    own = [np.asarray(getattr(params, f), float).copy() for f in FunnelParams._fields]
    for v, s in zip(own, spec):
        v[0] = float(np.asarray(s)[0])
    return FunnelParams(*own)


def score(metrics: dict, own_funnel: bool) -> dict:
    """The statistics of a batch of rollout metrics (leading axis = run)."""
    out = stats.summarize_metrics(metrics)
    if own_funnel:
        per = np.asarray(metrics["violation_fraction_per_surface"])
        div = np.asarray(metrics["diverged"]).astype(bool)
        out["inner_violation_rate_runs"] = float(np.mean(np.any(per[:, 1:] > 0, axis=1) | div))
    out["n_runs"] = int(np.size(np.asarray(metrics["diverged"])))
    return out


def holdout(controller: str, params, sim_cfg, cases, spec: FunnelParams, horizon: float) -> dict:
    """Scores of one parameter set on ``cases`` (``data.Cases``: plants, references and sensors,
    each run with its own noise path) over ``horizon`` s."""
    cfg = sim_cfg.replace(horizon=float(horizon), record=False, remat=False)
    res = rollout.batch_rollout(controller, cfg, params, cases.plants, cases.refs,
                                eval_spec(controller, params, spec), axes=(None, 0, 0, None, 0),
                                sensor=cases.sensors)
    return score(res.metrics, controllers.get(controller).own_funnel)


def paper_cases(controller: str, params, sim_cfg, plant, spec: FunnelParams, ramp: float, sensor=None) -> dict:
    """Records and scores of the paper's two cases on the nominal plant (sim_cfg's horizon)."""
    cfg = sim_cfg.replace(record=True, remat=False)
    spec = eval_spec(controller, params, spec)
    own = controllers.get(controller).own_funnel
    out = {}
    for case in references.PAPER_CASES:
        res = rollout.rollout(controller, params, plant, references.paper_case(case, ramp=ramp), spec, cfg,
                              sensor=sensor)
        m = score(jax.tree_util.tree_map(lambda x: np.asarray(x)[None], res.metrics), own)
        m["violation_fraction_per_surface"] = [float(v) for v in np.asarray(res.metrics["violation_fraction_per_surface"])]
        rec = res.record
        out[case] = {"metrics": m, "t": np.asarray(rec.t), "e": np.asarray(rec.e), "F": np.asarray(rec.F),
                     "diverged": bool(res.diverged)}
    return out


def to_preset(pre: presets.Preset, controller: str, params, gain_form: str, name: str, desc: str) -> presets.Preset:
    """A complete preset whose ``controller`` table holds ``params`` (read back through TOML, so
    what is scored is exactly what the file says). DSC tables take every field the parameter
    pytree carries (a controller without funnels of its own keeps the spec's funnel fields) and
    the ESN's input gain and leak; a table of scalars (PID) takes all of its fields."""
    entry = controllers.get(controller)
    old = getattr(pre, entry.section)
    if dataclasses.is_dataclass(old):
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
    else:
        new = {entry.section: type(old)(**{f: float(np.asarray(getattr(params, f))) for f in old._fields})}
    p = pre.replace(name=name, description=desc, sim=pre.sim.replace(gain_form=gain_form), **new)
    return presets.from_toml(presets.to_toml(p), f"<tuned {controller}>")


def with_spec_f1(pre: presets.Preset, spec: FunnelParams) -> presets.Preset:
    """The preset with F1 (φ0_1, φ∞1) of its specification funnel set from ``spec``.

    The specification funnel is the ``[anfc]`` table's (``Preset.spec``).
    """
    f = pre.anfc
    phi0 = (float(np.asarray(spec.phi0)[0]),) + tuple(f.phi0[1:])
    phiinf = (float(np.asarray(spec.phiinf)[0]),) + tuple(f.phiinf[1:])
    p = pre.replace(anfc=dataclasses.replace(f, phi0=phi0, phiinf=phiinf))
    return presets.from_toml(presets.to_toml(p), "<tuned preset>")
