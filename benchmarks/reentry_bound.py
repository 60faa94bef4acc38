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
- the first time |θ(t) − x_d(t)| <= F1(t) counts: a controller must also stay inside, which takes longer.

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


def _helping_torque(plants, j) -> float:
    names = ("u_max", "dl_const", "dl_amp", "dl_step", "dm_const", "dm_amp", "dm_step")
    return sum(abs(float(np.asarray(getattr(plants, n))[j])) for n in names)


def bounds(out_dir: str, controllers=("anfc", "anc", "pid"), log=print) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from anfc_jax.experiments import batch, compare

    with open(os.path.join(out_dir, "config.json")) as fh:
        c = json.load(fh)["config"]
    if not c.get("demand"):
        raise SystemExit(f"{out_dir}: not an `anfc compare --demand` run (its config has no demand)")
    names = tuple(c["presets"][k]["name"] for k in ("anfc", "anc", "pid"))
    cfg = compare.CompareConfig(n=c["n"], presets=names, families=tuple(c["families"]), plants=tuple(c["plants"]),
                                variation_pct=c["variation_pct"], seed=c["seed"], horizon=c["horizon"], ramp=c["ramp"],
                                demand=tuple(c["demand"]))
    r = compare.resolve(cfg)
    with open(os.path.join(out_dir, "runs.csv")) as fh:
        rows = list(csv.DictReader(fh))
    out = {}
    for ctl in controllers:
        for D in cfg.demand:
            sel = [x for x in rows if x["controller"] == ctl and float(x["demand"]) == D and x["rest_s"]
                   and float(x["rest_s"]) >= DWELL_S and x["t_over_last"] not in ("", "nan")]
            res = []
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
                    lb = first_entry(t[k:], float(x[0]), float(v0), rec.x_d[j, k:], rec.F[j, k:, 0],
                                     _helping_torque(plants, j) / b, (J_m + J_l) / b)
                    res.append((float(row["t_reenter_f1"]), lb, abs(float(x[0] - rec.x_d[j, k]))))
            a = np.array(res, float).reshape(-1, 3)
            act, lb, lag = a[:, 0], a[:, 1], a[:, 2]
            d = {"dwelling_runs": len(a), "reenter_share": float(np.mean(act <= DWELL_S)),
                 "bound_allows_share": float(np.mean(lb <= DWELL_S)), "bound_over_1s": int(np.sum(lb > DWELL_S)),
                 "faster_than_bound": int(np.sum(act < lb - 1e-9)), "bound_p50": float(np.median(lb)),
                 "bound_max": float(np.max(lb)), "lag_p50": float(np.median(lag)), "lag_max": float(np.max(lag))}
            out.setdefault(ctl, {})[f"{D:g}"] = d
            log(f"{ctl} D={D:g}: {d}")
    return {"out_dir": os.path.abspath(out_dir), "preset": names[0], "n": c["n"], "bounds": out}


def markdown(doc: dict) -> str:
    lines = [f"Re-entry into F1 within {DWELL_S:g} s after the demand (`{doc['preset']}`, N = {doc['n']}), "
             "dwelling runs: measured, and what the rigid-body bound allows from each controller's state",
             "", "| controller | D | dwelling runs | re-entered ≤ 1 s | bound allows | bound > 1 s | bound p50 / max (s) | "
                 "lag at t0 p50 / max (rad) | faster than bound |", "|---|---|---|---|---|---|---|---|---|"]
    for ctl, per in doc["bounds"].items():
        for D, d in per.items():
            lines.append(f"| {ctl.upper()} | {D} | {d['dwelling_runs']} | {100 * d['reenter_share']:.1f} % | "
                         f"{100 * d['bound_allows_share']:.1f} % | {d['bound_over_1s']} | {d['bound_p50']:.2f} / "
                         f"{d['bound_max']:.2f} | {d['lag_p50']:.1f} / {d['lag_max']:.1f} | {d['faster_than_bound']} |")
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
