"""``anfc excite`` and ``anfc identify``: parse, check everything, then compute and write.

Bad input (a preset, an option, a recording: missing column, a value that is not a finite number,
t not increasing or not uniform, |u| above u_max, a record too short for the preset's band) is a
ValueError raised before the output folder is touched: one line, exit status 2, nothing written.
"""
from __future__ import annotations

import os
import sys


def register(sub) -> None:
    e = sub.add_parser("excite", help="a torque excitation for identification (CSV + plot), from a preset's model",
                       description="Write excitation.csv (t, u) and excitation.png: a slow torque reversal that "
                                   "crosses the backlash and the friction at both signs, plus a Schroeder multisine "
                                   "and a sweep over a band with the model's anti-resonance and resonance inside.")
    e.add_argument("--preset", default="default", help="preset name or TOML path (its [model], u_max, h)")
    e.add_argument("--out", default="out/excite", help="output folder (default out/excite)")
    e.add_argument("--duration", type=float, default=60.0, help="s (default 60)")
    e.add_argument("--seed", type=int, default=0, help="multisine phase offset (default 0)")
    e.add_argument("--speed-share", type=float, default=0.25,
                   help="slow part's speed amplitude as a share of the servo's reference limit v_max (default 0.25)")
    e.add_argument("--peak-share", type=float, default=0.9, help="peak |u| as a share of u_max (default 0.9)")
    e.set_defaults(func=cmd_excite)

    i = sub.add_parser("identify", help="fit [plant] parameters to a recording (t, u, theta_m, theta_l)",
                       description="Fit J_m, J_l, b_m, b_l, k, alpha, Fc_m, Fc_l, c_s by gradient through the "
                                   "project's RK4 plant (multiple shooting, Huber loss, Levenberg-Marquardt); write "
                                   "identified.toml, report.json and fit.png.")
    i.add_argument("--data", required=True, help="recording: CSV (header t,u,theta_m,theta_l[,omega_m,omega_l]; "
                   ".csv.gz too) or NPZ with those arrays")
    i.add_argument("--preset", default="default", help="preset name or TOML path: the start, the sensor, "
                   "the fixed fields (default: default)")
    i.add_argument("--out", default="out/identify", help="output folder (default out/identify)")
    i.add_argument("--fit", default=",".join(_fit_default()), help="comma list of [plant] fields to fit "
                   f"(default {','.join(_fit_default())})")
    i.add_argument("--segment", type=float, default=None, help="s, multiple-shooting segment "
                   "(default: 12 periods of the model's resonance, at most 0.25 s)")
    i.add_argument("--holdout", type=float, default=0.2, help="share at the end kept for the held-out check (0.2)")
    d = _defaults()
    i.add_argument("--stages", default=",".join(d.stages), help=f"comma list of adam, lm, lbfgs (default {','.join(d.stages)})")
    i.add_argument("--adam-steps", type=int, default=d.adam_steps, help=f"(default {d.adam_steps})")
    i.add_argument("--lm-iters", type=int, default=d.lm_iters, help=f"per horizon (default {d.lm_iters})")
    i.add_argument("--lbfgs-iters", type=int, default=d.lbfgs_iters, help=f"(default {d.lbfgs_iters})")
    i.add_argument("--box", type=float, default=10.0, help="each parameter within [start/box, start·box] (10)")
    i.add_argument("--delay", type=int, default=None, help="samples from a logged command to its torque "
                   "(default: the preset's sensor.delay)")
    sp = i.add_mutually_exclusive_group()
    sp.add_argument("--use-speeds", dest="use_speeds", action="store_true", default=None,
                    help="speeds in the loss (default: when the recording has them)")
    sp.add_argument("--no-speeds", dest="use_speeds", action="store_false", help="angles only")
    i.add_argument("--truth", default=None, help="preset name or TOML path whose [plant] generated the recording "
                   "(simulated data): report the errors and the true model's held-out fit")
    i.add_argument("--no-progress", action="store_true", help="no progress bar")
    i.set_defaults(func=cmd_identify)


def _defaults():
    from .fit import FitOptions
    return FitOptions()


def _fit_default():
    from .model import FIT_DEFAULT
    return FIT_DEFAULT


def _log(msg: str) -> None:
    print(msg, file=sys.stderr)


def cmd_excite(args) -> int:
    from .. import files
    from ..config import presets
    from ..cli import common
    from . import excite

    preset = presets.load(args.preset)
    ex = excite.design(preset, args.duration, args.seed, args.speed_share, args.peak_share)
    out = common.prepare_out(args.out)
    written = excite.write(ex, out, preset.name)
    b = ex.band
    files.write_json(os.path.join(out, "excitation.json"), {
        "preset": preset.name, "duration_s": args.duration, "h": float(preset.sim.h), "seed": args.seed,
        "band_hz": [b.f_lo, b.f_hi], "slow_hz": b.f_s, "anti_resonance_hz": b.f_a, "resonance_hz": b.f_r,
        "slow_amplitude": ex.A_s, "multisine_peak": ex.A_m, "u_max": float(preset.plant.u_max),
        "min_record_s": b.min_duration})
    print(f"excitation for {preset.name}: {args.duration:g} s, band {b.f_lo:.3g}–{b.f_hi:.3g} Hz (anti-resonance "
          f"{b.f_a:.3g} Hz, resonance {b.f_r:.3g} Hz), slow reversal {b.f_s:.3g} Hz × {ex.A_s:.3g} N·m, "
          f"peak |u| {max(abs(ex.u)):.3g} of {preset.plant.u_max:g} N·m")
    print(f"wrote {out}/{', '.join(written + ['excitation.json'])}")
    return 0


def cmd_identify(args) -> int:
    from ..cli import common
    from ..config import presets
    from . import data, fit, report

    common.enable_x64("float64")  # the fit needs float64 (encoder counts of 1e-4 rad on angles of rad)
    preset = presets.load(args.preset)
    truth = None
    if args.truth is not None:
        try:
            truth = presets.load(args.truth).plant
        except ValueError as exc:
            raise ValueError(f"--truth: {exc}") from None
    names = tuple(x.strip() for x in args.fit.split(",") if x.strip())
    stages = tuple(x.strip() for x in args.stages.split(",") if x.strip())
    opt = fit.FitOptions(fit=names, segment=args.segment, holdout=args.holdout, stages=stages,
                         adam_steps=args.adam_steps, lm_iters=args.lm_iters, lbfgs_iters=args.lbfgs_iters,
                         box=args.box, delay=args.delay, use_speeds=args.use_speeds,
                         progress=not args.no_progress).check()
    rec = data.load(args.data, u_max=float(preset.plant.u_max))
    pb = fit.prepare(preset, rec, opt)  # every check of the data and the options happens here
    out = common.prepare_out(args.out)
    _log(f"anfc identify: {len(rec.t)} samples of {rec.h:g} s ({rec.duration:.4g} s), preset {preset.name}, "
         f"fit {','.join(names)}, {pb.train.U.shape[0]} + {pb.test.U.shape[0]} segments of "
         f"{pb.train.U.shape[1]} samples, speeds {'in' if pb.setup.speed_cfg is not None else 'not in'} the loss")
    res = fit.solve(pb, opt, log=_log)
    rep = report.write_outputs(out, preset, pb, res, opt, truth)
    print(summary(rep))
    print(f"wrote {out}/identified.toml, report.json, fit.png ({res.wall_s:.1f} s)")
    return 0


def summary(rep: dict) -> str:
    """A few lines: each parameter with its relative standard error (and error against a truth)."""
    truth = rep.get("truth", {}).get("errors", {})
    lines = []
    for n, p in rep["parameters"].items():
        se = f"± {100 * p['se_rel']:.2g} %" if p["se_rel"] is not None else f"± {p['se']:.2g}"
        t = truth.get(n, {}).get("rel_error")
        err = f"  (vs truth {100 * t:+.2f} %)" if t is not None else ""
        warn = f"  WARNING: {p['warning']}" if p["warning"] else ""
        lines.append(f"  {n:7s} {p['value']:.6g} {p['unit']} {se}{err}{warn}")
    ho = rep["fit"]["heldout"]["fitted_states"]
    lines.append("  held-out RMS: " + ", ".join(f"{c} {v['rms']:.3g}" for c, v in ho.items()))
    if "truth" in rep:
        r = rep["truth"]["heldout_rms_ratio_fitted_over_true"]["fitted_states"]
        lines.append("  held-out RMS fitted/true model: " + ", ".join(f"{c} {v:.3f}" for c, v in r.items()))
    return "\n".join(lines)


def simulate_torque_file(preset, path: str, out_dir: str) -> int:
    """``anfc simulate --torque-file``: the open-loop experiment of ``record.simulate``."""
    import numpy as np

    from .. import files
    from ..cli import common
    from ..config import presets
    from . import data, record

    cols = data.read_columns(path)
    where = f"--torque-file {path!r}"
    for c in ("t", "u"):
        if c not in cols:
            raise ValueError(f"{where}: column {c!r} is missing (columns found: {', '.join(cols) or 'none'})")
    t, u = cols["t"], cols["u"]
    if len(t) != len(u) or len(t) < 2:
        raise ValueError(f"{where}: columns 't' and 'u' need the same number of rows (>= 2), got {len(t)} and {len(u)}")
    for c, a in (("t", t), ("u", u)):
        bad = np.nonzero(~np.isfinite(a))[0]
        if bad.size:
            raise ValueError(f"{where}: column {c!r} row {bad[0] + 1}: {float(a[bad[0]])!r} is not a finite number")
    h = float(preset.sim.h)
    dev = np.abs(t - (t[0] + h * np.arange(len(t))))
    bad = np.nonzero(dev > 1e-6 * h + 1e-9 * np.abs(t))[0]
    if bad.size:
        raise ValueError(f"{where}: column 't' row {bad[0] + 1}: t = {float(t[bad[0]])!r} s is off the preset's sample grid "
                         f"t0 + k·h with h = sim.h = {h:g} s")
    out = common.prepare_out(out_dir)
    rec, truth = record.simulate(preset, u)
    rec = data.Recording(t, u, rec.theta_m, rec.theta_l, rec.omega_m, rec.omega_l, rec.source)
    data.write(os.path.join(out, "recording.csv"), rec)
    files.write_npz(os.path.join(out, "trajectory.npz"), t=t, x=truth["x"], u=truth["u_applied"], u_cmd=u,
                 x_meas=np.column_stack([rec.theta_l, rec.omega_l, rec.theta_m, rec.omega_m]))
    files.write_text(os.path.join(out, "preset.toml"), presets.to_toml(preset))
    sat = float(np.mean(np.abs(u) > preset.plant.u_max))
    print(f"open loop on {preset.name}: {len(t)} samples of {h:g} s, peak |u| {np.max(np.abs(u)):.4g} N·m "
          f"({100 * sat:.3g} % above u_max, limited), |θl| ≤ {np.max(np.abs(truth['x'][:, 0])):.4g} rad")
    print(f"wrote {out}/recording.csv, trajectory.npz, preset.toml")
    return 0
