"""What ``anfc identify`` writes: the identified preset, report.json and fit.png."""
from __future__ import annotations

import math
import os

import numpy as np

from .. import files
from ..config import presets, schema
from . import fit, model


def identified_preset(preset, res: fit.FitResult, source: str):
    """``preset`` with ``[plant]`` set to the fitted fields (r keeping the backlash's shape, F_s its
    Stribeck ratio) and ``[model]`` to the fitted J_m, J_l, b_m, b_l, k, c_s, and to the fitted backlash α, r
    where the preset's model has one (model alpha > 0: the DSC laws invert it, derivation §4g); validated."""
    pl = preset.plant
    v = {f: float(res.values[f]) for f in res.names}
    kw = dict(v)
    if "alpha" in v:
        ra = float(pl.r * pl.alpha) if pl.alpha > 0 else 2.0
        kw["r"] = min(ra, 2.0) / v["alpha"]
    for side in ("m", "l"):
        fc = f"Fc_{side}"
        if fc in v:
            old = float(getattr(pl, fc))
            ratio = float(getattr(pl, f"Fs_{side}")) / old if old > 0 else 1.0
            kw[f"Fs_{side}"] = ratio * v[fc]
    plant = pl._replace(**kw)
    mdl = preset.model._replace(**{f: v[f] for f in model.MODEL_FIELDS if f in v})
    if "alpha" in v and mdl.alpha > 0:
        mdl = mdl._replace(alpha=float(plant.alpha), r=float(plant.r))
    out = preset.replace(name=f"{preset.name}-identified",
                         description=f"{preset.name} with [plant] and [model] identified from {source} by anfc identify",
                         plant=plant, model=mdl)
    return schema.validate(out)


def report_dict(preset, pb: fit.Problem, res: fit.FitResult, opt: fit.FitOptions, truth=None) -> dict:
    """Everything report.json holds (plain Python)."""
    names = res.names
    params = {}
    for n in (*names, "offset"):
        val = float(res.values[n])
        rel = lambda x: None if n == "offset" or val == 0 else float(x / abs(val))
        params[n] = {"value": val, "unit": model.UNITS[n], "start": res.start.get(n, 0.0),
                     "se": float(res.se[n]), "se_rel": rel(res.se[n]), "se_white": float(res.se_white[n]),
                     "determined": n not in res.flags, "warning": res.flags.get(n)}
    rec = pb.rec
    L = pb.train.U.shape[1]
    d = {
        "data": {"file": rec.source, "samples": len(rec.t), "h": rec.h, "duration_s": rec.duration,
                 "train_samples": pb.n_train, "heldout_samples": len(rec.t) - pb.n_train,
                 "speeds_in_loss": pb.setup.speed_cfg is not None, "delay_samples": pb.delay},
        "preset": preset.name,
        "options": {"fit": list(names), "segment_s": L * rec.h, "segments_train": int(pb.train.U.shape[0]),
                    "segments_heldout": int(pb.test.U.shape[0]), "holdout": opt.holdout, "stages": list(opt.stages),
                    "box": opt.box, "substeps": pb.setup.substeps},
        "parameters": params,
        "sums": {"b_m+b_l": _sum(res, ("b_m", "b_l")), "J_m+J_l": _sum(res, ("J_m", "J_l"))},
        "correlations": {"names": [*names, "offset"], "matrix": np.round(res.corr, 6).tolist()},
        "fit": res.channels,
        "residual_scales": {"theta": np.asarray(res.sc.theta).tolist(), "omega": np.asarray(res.sc.omega).tolist()},
        "residual_correlation_time_samples": res.tau,
        "standard_errors": "Gauss-Newton Hessian of the Huber loss (initial states eliminated by Schur complement), "
                           "σ̂² = Σw·r²/(N − p), times the residuals' integrated autocorrelation time "
                           "(se_white: without it)",
        "warnings": [f"{n}: {w}" for n, w in res.flags.items()],
        "cost": res.cost,
        "wall_s": res.wall_s,
    }
    if truth is not None:
        d["truth"] = truth_dict(pb, res, truth)
    return d


def _sum(res, names):
    if not all(n in res.values for n in names):
        return None
    v = sum(res.values[n] for n in names)
    cov_ok = all(n in res.names for n in names)
    if not cov_ok:
        return {"value": v}
    idx = [res.names.index(n) for n in names]
    se_w = np.array([res.se[n] for n in names])
    c = res.corr[np.ix_(idx, idx)]
    return {"value": float(v), "se": float(math.sqrt(max(se_w @ c @ se_w, 0.0)))}


def truth_dict(pb: fit.Problem, res: fit.FitResult, truth) -> dict:
    """For a recording simulated from a known plant: the fit's relative errors and the held-out
    prediction of the true model next to the fitted one's."""
    err = {}
    for n in res.names:
        tv = float(getattr(truth, n))
        err[n] = {"true": tv, "rel_error": (res.values[n] - tv) / tv if tv else None,
                  "abs_error": res.values[n] - tv}
    for key, names in (("b_m+b_l", ("b_m", "b_l")), ("J_m+J_l", ("J_m", "J_l"))):
        if all(n in res.names for n in names):
            tv = sum(float(getattr(truth, n)) for n in names)
            err[key] = {"true": tv, "rel_error": (sum(res.values[n] for n in names) - tv) / tv}
    ho_true = fit.heldout(fit.Eval(pb, plant=truth))
    ratio = {kind: {c: res.channels["heldout"][kind][c]["rms"] / max(ho_true[kind][c]["rms"], 1e-300)
                    for c in ho_true[kind]} for kind in ho_true}
    return {"errors": err, "heldout_true_model": ho_true, "heldout_rms_ratio_fitted_over_true": ratio}


def write_outputs(out: str, preset, pb: fit.Problem, res: fit.FitResult, opt: fit.FitOptions, truth=None) -> dict:
    """identified.toml, report.json and fit.png in ``out``; returns the report."""
    ident = identified_preset(preset, res, pb.rec.source)
    rep = report_dict(preset, pb, res, opt, truth)
    files.write_text(os.path.join(out, "identified.toml"), presets.to_toml(ident))
    files.write_json(os.path.join(out, "report.json"), rep)
    figure(pb, res, os.path.join(out, "fit.png"))
    return rep


def simulated(ev: fit.Eval, D, seg):
    """(angles (S, L, 2), speeds (S, L, 2) or None) as the model predicts the measurements of ``seg``."""
    r = np.asarray(ev.res(D, seg))
    sc = ev.pb.sc
    ang = seg.Y + r[..., :2] * np.asarray(sc.theta)
    w = seg.V + r[..., 2:] * np.asarray(sc.omega) if r.shape[-1] == 4 else None
    return ang, w


def figure(pb: fit.Problem, res: fit.FitResult, path: str) -> None:
    """Measured against simulated on the held-out part (segments from their fitted initial states),
    the twist θm − θl on a zoom (the backlash), and the residuals."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import jax.numpy as jnp

    ev = fit.Eval(pb, res.g)
    seg = pb.test
    D = ev.solve_states(jnp.zeros((seg.X0.shape[0], 4)), seg, iters=8, grow=True)
    ang, w = simulated(ev, D, seg)
    S, L = seg.U.shape
    h = pb.rec.h
    t = (seg.start[:, None] + np.arange(L)[None, :]) * h + pb.rec.t[0]
    brk = lambda a: np.concatenate([a, np.full((S, 1), np.nan)], axis=1).ravel()  # gaps between segments
    tt = brk(t)
    off = res.values.get("offset", 0.0)
    rows = 4 if w is not None else 3
    fig, ax = plt.subplots(rows, 1, figsize=(10, 2.6 * rows))
    for i, (lab, c) in enumerate((("θl", "C0"), ("θm", "C1"))):
        ax[0].plot(tt, brk(seg.Y[..., i]), color=c, lw=1.0, label=f"{lab} measured")
        ax[0].plot(tt, brk(ang[..., i]), color="k", lw=0.6, ls="--", label=f"{lab} simulated" if i else "simulated")
    ax[0].set(ylabel="rad", title=f"held-out part ({S} segments of {L * h * 1e3:.0f} ms, initial states fitted, "
              "parameters frozen)")
    ax[0].legend(fontsize=7, ncol=3, loc="upper right")
    # zoom: the segment with the widest twist range
    tw_m = seg.Y[..., 1] - seg.Y[..., 0] - off
    tw_s = ang[..., 1] - ang[..., 0] - off
    j = int(np.argmax(np.ptp(tw_m, axis=1)))
    a = res.values.get("alpha")
    ax[1].plot(t[j], tw_m[j], lw=1.0, label="θm − θl − offset measured")
    ax[1].plot(t[j], tw_s[j], "k--", lw=0.7, label="simulated")
    if a is not None:
        for s_ in (-1, 1):
            ax[1].axhline(s_ * a, color="r", lw=0.6, ls=":")
        ax[1].text(t[j][0], a, "±α", color="r", fontsize=8, va="bottom")
    ax[1].set(ylabel="rad", title="twist on one segment (backlash gap ±α)")
    ax[1].legend(fontsize=7, loc="upper right")
    for i, (lab, c) in enumerate((("θl", "C0"), ("θm", "C1"))):
        ax[2].plot(tt, brk(ang[..., i] - seg.Y[..., i]), color=c, lw=0.5, label=f"{lab}: RMS "
                   f"{res.channels['heldout']['fitted_states']['theta_' + 'lm'[i]]['rms']:.2g} rad")
    ax[2].set(ylabel="rad", title="residuals (simulated − measured)")
    ax[2].legend(fontsize=7, loc="upper right")
    if w is not None:
        for i, (lab, c) in enumerate((("ω̂l", "C0"), ("ω̂m", "C1"))):
            ax[3].plot(t[j], seg.V[j, :, i], color=c, lw=1.0, label=f"{lab} measured")
            ax[3].plot(t[j], w[j, :, i], color="k", lw=0.6, ls="--")
        ax[3].set(ylabel="rad/s", title="speed estimates on the same segment (dashed: simulated)")
        ax[3].legend(fontsize=7, loc="upper right")
    ax[-1].set_xlabel("t (s)")
    fig.tight_layout()
    files.save_figure(fig, path, dpi=110)
    plt.close(fig)
