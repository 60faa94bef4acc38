"""How fast could any controller re-enter F1 after the torque demand? A lower bound for `anfc compare --demand`.

    python benchmarks/reentry_bound.py OUT_DIR [--controllers anfc,anc,pid] [--out FILE.json]

OUT_DIR is the folder of an `anfc compare --demand ...` run (its config.json and runs.csv). For every
dwelling run (``rest_s`` >= 1 s: the reference rests for 1 s or longer after its last over-limit
sample, the runs issue 19's re-entry target counts), the run is re-simulated with its recorded
trajectory, and from the state at the last over-limit sample t0 this script computes the earliest time
at which *any* torque history within the limit could bring the load inside F1, on a rigid body that is
faster than the servo in every respect:

- one inertia J = J_m + J_l moving at the momentum-weighted speed (J_m·θ̇m + J_l·θ̇l)/J from the load
  angle θl(t0);
- the whole torque u_max toward the reference from t0 on, every disturbance torque of the plant draw
  added in the helping direction at its largest size, Coulomb and Stribeck friction left out (they only
  slow a motion), viscous friction b_m + b_l kept (it caps the speed at (u_max + disturbances)/b);
- ``first_entry``: the first time |θ(t) − x_d(t)| <= F1(t) (the first touch, at full speed);
- ``first_settle``: the first time from which it could be inside F1 *and stay* (what ``t_reenter_f1``
  counts): the one-switch bang-bang arc, all the torque toward the reference and then all of it (with the
  largest friction and every disturbance) against, arriving within F1 slowly enough to shed its speed
  inside the funnel's width. It is the tighter bound; the JSON has both, per run.

So a run whose bound exceeds 1 s cannot re-enter F1 within 1 s under any controller, from where that
controller was at t0 (the shaft's twist and the backlash move the load by a few hundredths of a radian at
most, against lags of radians; each table row checks that no run re-entered faster than its bound).
Prints a Markdown table per controller and demand: the dwelling runs, the share that re-entered within
1 s, the share the bound allows, the bound's median and maximum, the lag at t0.
A script for the documentation, not a test.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

DWELL_S = 1.0  # the re-entry target's window and dwell (issue 19, target 1)


def first_entry(t, theta0, v0, x_d, F, V, tau):
    """Earliest t - t[0] at which the rigid body θ(t) = θ0 + s·V·τ' + (v0 − s·V)·τ·(1 − e^(−τ'/τ)),
    τ' = t − t[0], s = the direction of the reference at t[0] (full torque toward it, terminal speed V,
    time constant τ = J/b), lies within F(t) of x_d(t); inf if it never does on the grid."""
    t = np.asarray(t, float)
    tt = t - t[0]
    s = np.sign(x_d[0] - theta0) or 1.0
    theta = theta0 + s * V * tt + (v0 - s * V) * tau * (1.0 - np.exp(-tt / tau))
    inside = np.abs(theta - np.asarray(x_d)) <= np.asarray(F)
    return float(tt[int(np.argmax(inside))]) if inside.any() else np.inf


def first_settle(t, theta0, v0, x_d, F, U_a, U_b, J, b, a_rel):
    """Earliest t − t[0] from which the rigid body J·θ̈ = u − b·θ̇ could be inside F(t) of x_d(t) *and stay
    there*: a lower bound on the re-entry time as ``t_reenter_f1`` counts it (inside to the end of the run),
    which ``first_entry`` (the first touch, at full speed) is not. Necessary at that time τ, in the frame
    where the reference lies ahead (s = the direction of x_d(t[0]) − θ0):

    - the body is at least x_d(τ) − F(τ) far, and no faster than ẋ_d(τ) + v(τ), v = √(4·a_rel·F(τ)): a body
      faster than that relative to the reference cannot shed the excess speed within the funnel's width 2F
      at a relative deceleration a_rel (an upper bound on |θ̈ − ẍ_d| that the caller gives);
    - the most distance with such a terminal speed is a single switch, torque U_a toward the reference and
      then U_b against (the reachable set of this linear system is convex and bounded by one-switch
      bang-bang arcs; the largest θ(τ) with θ̇(τ) at most a given value lies on the accelerate-then-brake
      arc), whose switch has the closed form below.

    U_a: the accelerating torque (u_max and every disturbance helping); U_b: the braking one (u_max, the
    disturbances and the largest friction, all helping). ẋ_d is taken from x_d by finite differences on the
    grid. inf if it never holds on the grid."""
    t = np.asarray(t, float)
    tt = t - t[0]
    x_d = np.asarray(x_d, float)
    s = np.sign(x_d[0] - theta0) or 1.0
    y = s * (x_d - theta0)  # the reference ahead of the start, in the frame where it lies ahead
    dy = np.gradient(y, t)
    w0 = s * v0
    tau = J / b
    Va, Vb = U_a / b, -U_b / b  # terminal speeds of the two arcs
    vf = dy + np.sqrt(4.0 * a_rel * np.asarray(F, float))  # the most speed that can still stay inside
    decay = np.exp(-tt / tau)
    q = (vf - Vb - (w0 - Va) * decay) / (Va - Vb)  # e^(−r/τ) of the braking arc's length r that ends at vf
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(q >= 1.0, 0.0, -tau * np.log(np.where(q > 0.0, q, 1.0)))
    ok = (q > 0.0) & (r <= tt)  # some switch in [0, τ] ends at or below vf
    sw = np.clip(tt - r, 0.0, None)
    ws = Va + (w0 - Va) * np.exp(-sw / tau)
    ps = Va * sw + (w0 - Va) * tau * (1.0 - np.exp(-sw / tau))
    p = ps + Vb * r + (ws - Vb) * tau * (1.0 - np.exp(-r / tau))
    inside = ok & (p >= y - np.asarray(F, float))
    return float(tt[int(np.argmax(inside))]) if inside.any() else np.inf


def _friction_max(plants, j) -> float:
    g = lambda n: abs(float(np.asarray(getattr(plants, n))[j]))
    return max(g("Fs_m"), g("Fc_m")) + max(g("Fs_l"), g("Fc_l"))


def _helping_torque(plants, j) -> float:
    names = ("u_max", "dl_const", "dl_amp", "dl_step", "dm_const", "dm_amp", "dm_step")
    return sum(abs(float(np.asarray(getattr(plants, n))[j])) for n in names)


def bounds(out_dir: str, controllers=("anfc", "anc", "pid"), log=print) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from anfc_jax.config import presets
    from anfc_jax.experiments import batch, compare

    with open(os.path.join(out_dir, "config.json")) as fh:
        c = json.load(fh)["config"]
    if not c.get("demand"):
        raise SystemExit(f"{out_dir}: not an `anfc compare --demand` run (its config has no demand)")
    # the run's presets as it recorded them (complete; a preset file's name is its base's, not the file)
    names = tuple(c["presets"][k]["name"] for k in ("anfc", "anc", "pid"))
    with tempfile.TemporaryDirectory(prefix="reentry_bound_") as tmp:
        paths = tuple(os.path.join(tmp, f"{k}.toml") for k in ("anfc", "anc", "pid"))
        for k, path in zip(("anfc", "anc", "pid"), paths):
            presets.save(presets.from_dict(c["presets"][k]), path)
        cfg = compare.CompareConfig(n=c["n"], presets=paths, families=tuple(c["families"]), plants=tuple(c["plants"]),
                                    variation_pct=c["variation_pct"], seed=c["seed"], horizon=c["horizon"],
                                    ramp=c["ramp"], demand=tuple(c["demand"]))
        r = compare.resolve(cfg)
    with open(os.path.join(out_dir, "runs.csv")) as fh:
        rows = list(csv.DictReader(fh))
    out = {}
    for ctl in controllers:
        for D in cfg.demand:
            sel = [x for x in rows if x["controller"] == ctl and float(x["demand"]) == D and x["rest_s"]
                   and float(x["rest_s"]) >= DWELL_S and x["t_over_last"] not in ("", "nan")]
            res, cases = [], []
            for lo in range(0, len(sel), 64):
                part = sel[lo:lo + 64]
                idx = np.array([int(x["case"]) for x in part])
                refs, plants, meta = compare.case_inputs(r, idx)
                rec = batch.record_runs(ctl, r.sims[ctl], batch.tile(r.loaded[ctl].params(ctl), len(idx)), plants, refs,
                                        r.spec, sensor=batch.run_sensors(r.sensor, idx))
                for j, row in enumerate(part):
                    t = rec.t[j]
                    k = int(round(float(row["t_over_last"]) / (t[1] - t[0])))
                    J_m, J_l = (float(np.asarray(getattr(plants, n))[j]) for n in ("J_m", "J_l"))
                    b = float(np.asarray(plants.b_m)[j]) + float(np.asarray(plants.b_l)[j])
                    x = rec.x[j, k]
                    v0 = (J_m * x[3] + J_l * x[1]) / (J_m + J_l)
                    U_a = _helping_torque(plants, j)
                    lb = first_entry(t[k:], float(x[0]), float(v0), rec.x_d[j, k:], rec.F[j, k:, 0], U_a / b,
                                     (J_m + J_l) / b)
                    xd = rec.x_d[j, k:]
                    xd1 = np.gradient(xd, t[k:])
                    U_b = U_a + _friction_max(plants, j)
                    w_max = max(float(np.max(np.abs(xd1))), abs(float(v0)), U_a / b)
                    a_rel = (U_b + b * w_max) / (J_m + J_l) + float(np.max(np.abs(np.gradient(xd1, t[k:]))))
                    ls = first_settle(t[k:], float(x[0]), float(v0), xd, rec.F[j, k:, 0], U_a, U_b, J_m + J_l, b,
                                      a_rel)
                    res.append((float(row["t_reenter_f1"]), lb, abs(float(x[0] - rec.x_d[j, k])), ls))
                    cases.append(int(row["case"]))
            a = np.array(res, float).reshape(-1, 4)
            act, lb, lag, ls = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
            d = {"dwelling_runs": len(a), "reenter_share": float(np.mean(act <= DWELL_S)),
                 "bound_allows_share": float(np.mean(lb <= DWELL_S)), "bound_over_1s": int(np.sum(lb > DWELL_S)),
                 "faster_than_bound": int(np.sum(act < lb - 1e-9)), "bound_p50": float(np.median(lb)),
                 "bound_max": float(np.max(lb)), "lag_p50": float(np.median(lag)), "lag_max": float(np.max(lag)),
                 "settle_bound_allows_share": float(np.mean(ls <= DWELL_S)),
                 "settle_bound_over_1s": int(np.sum(ls > DWELL_S)), "faster_than_settle_bound": int(np.sum(act < ls - 1e-9)),
                 "settle_bound_p50": float(np.median(ls)), "settle_bound_max": float(np.max(ls)),
                 "runs": {"case": cases, **{n: [v if np.isfinite(v) else None for v in col.tolist()]  # inf: never
                                            for n, col in (("t_reenter_f1", act), ("bound", lb), ("settle_bound", ls),
                                                           ("lag", lag))}}}
            out.setdefault(ctl, {})[f"{D:g}"] = d
            log(f"{ctl} D={D:g}: { {k: v for k, v in d.items() if k != 'runs'} }")
    return {"out_dir": os.path.abspath(out_dir), "preset": names[0], "n": c["n"], "bounds": out}


def markdown(doc: dict) -> str:
    lines = [f"Re-entry into F1 within {DWELL_S:g} s after the demand (`{doc['preset']}`, N = {doc['n']}), "
             "dwelling runs: measured, and what the rigid-body bounds allow from each controller's state "
             "(first touch: `first_entry`; inside to stay: `first_settle`)",
             "", "| controller | D | dwelling runs | re-entered ≤ 1 s | first touch allows | inside to stay allows | "
                 "its bound > 1 s | its p50 / max (s) | lag at t0 p50 / max (rad) | faster than a bound |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for ctl, per in doc["bounds"].items():
        for D, d in per.items():
            lines.append(f"| {ctl.upper()} | {D} | {d['dwelling_runs']} | {100 * d['reenter_share']:.1f} % | "
                         f"{100 * d['bound_allows_share']:.1f} % | {100 * d['settle_bound_allows_share']:.1f} % | "
                         f"{d['settle_bound_over_1s']} | {d['settle_bound_p50']:.2f} / {d['settle_bound_max']:.2f} | "
                         f"{d['lag_p50']:.1f} / {d['lag_max']:.1f} | "
                         f"{d['faster_than_bound'] + d['faster_than_settle_bound']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--controllers", default="anfc,anc,pid")
    ap.add_argument("--out", default=None, help="write the figures here (JSON)")
    a = ap.parse_args(argv)
    doc = bounds(a.out_dir, tuple(a.controllers.split(",")), log=lambda *_: None)
    print(markdown(doc))
    if a.out:
        from anfc_jax import files

        files.write_json(a.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
