"""Search for ANFC gains and a speed estimate that work with real encoders (issue 9, target 1).

Sensor: 64000-count encoders on both shafts, one sample of torque delay, no noise; the speed
kind is searched over. Candidates are drawn (seeded, log-uniform) around the ``default``
preset: stage bandwidths ω_i (k_i = 3·ω_i·φ∞_i, the derived form's small-signal gain
k_i/φ∞_i = 3ω_i), a CTD bandwidth factor c_i per inner stage (λ1, λ2 × c, λ3, λ4 × c²), and the
estimator's bandwidth (observer) or time constant (filter). One vmapped rollout scores a
population on both paper cases; the best feasible candidates (inside F1 throughout,
max|e1| after 2 s ≤ 0.01 rad, peak |u| < u_max) by TV(u) are re-run on the full horizon with
ANC at matched gains (k_anc,i = k_anfc,i/φ∞_i) and PID, under the same sensor.

    python benchmarks/realistic_search.py [--n 32] [--rounds 2] [--horizon 10] [--seed 0]
        [--speeds observer,filter] [--center FILE.json] [--robust] [--e1-cap E] [--out FILE.json]
    python benchmarks/realistic_search.py --candidate 16,10,135,85/1,1.1,1,1/observer/320

Found this way (float64, the searches of the h-sensor branch): observer speeds with
bw = 320 rad/s, ω = (16, 10, 135, 85), CTD factors (1, 1.1, 1, 1); it survives every plant of
``plant_variants`` plus α = 0.03, and on the paper cases (20 s) ANFC keeps max|e1| after 2 s at
0.0028 / 0.0026 rad with TV(u) 508 / 482 N·m (ideal-sensor default ANFC: 298 / 202).

A script for the preset's author, not a test: it prints a table and, with --out, writes JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from anfc_jax.config import presets  # noqa: E402
from anfc_jax.sim import references, sensor, trees  # noqa: E402
from anfc_jax.sim.rollout import batch_rollout, rollout  # noqa: E402

OMEGA = np.array([20.0, 60.0, 150.0, 400.0])
CASES = ("case1", "case2")


def sensor_spec(speed: str, tau=1e-3, bw=500.0, counts=64000, delay=1):
    return SimpleNamespace(encoder_counts_load=counts, encoder_counts_motor=counts, noise_load=0.0,
                           noise_motor=0.0, speed=speed, speed_tau=float(tau), observer_bw=float(bw), delay=delay,
                           seed=0)


def candidate_spec(base, omega, ctd):
    """ANFC and matched ANC DSCSpecs for stage bandwidths ``omega`` and CTD factors ``ctd`` (4,)."""
    phiinf = np.array(base.anfc.phiinf)
    lam = np.array(base.anfc.lam, float)
    lam = np.stack([lam[i] * np.array([c, c, c * c, c * c]) for i, c in enumerate(ctd)])
    lam_t = tuple(tuple(float(v) for v in row) for row in lam)
    k = 3.0 * np.asarray(omega) * phiinf
    anfc = dataclasses.replace(base.anfc, k=tuple(float(v) for v in k), lam=lam_t)
    anc = dataclasses.replace(base.anc, k=tuple(float(v) for v in k / phiinf), lam=lam_t)
    return anfc, anc


def draw(rng, n, spread, center=None):
    """(ω (n,4), CTD factors (n,4), estimator factor (n,)), log-uniform: below the default by up
    to ÷spread (a noisy loop wants lower gains, not higher), or ×/÷spread around ``center``
    (a previous result: ω, CTD factors, estimator factor); the first draw is the centre itself."""
    lo = np.log(1 / spread)
    if center is None:
        om = OMEGA * np.exp(rng.uniform(lo, 0.0, (n, 4)))
        ctd = np.concatenate([np.ones((n, 1)), np.exp(rng.uniform(lo, 0.0, (n, 3)))], axis=1)
        return om, ctd, np.exp(rng.uniform(lo, -lo, n))
    om = np.asarray(center[0]) * np.exp(rng.uniform(lo, -lo, (n, 4)))
    ctd = np.asarray(center[1]) * np.concatenate([np.ones((n, 1)), np.exp(rng.uniform(lo, -lo, (n, 3)))], axis=1)
    est = center[2] * np.exp(rng.uniform(lo, -lo, n))
    om[0], ctd[0], est[0] = center[0], center[1], center[2]
    return om, ctd, est


def plant_variants(pl):
    """Plants a preset should also survive (robust mode): more backlash, heavier load, more friction."""
    return [pl, pl._replace(alpha=0.02, r=100.0), pl._replace(J_l=1.3 * pl.J_l),
            pl._replace(Fc_m=2 * pl.Fc_m, Fc_l=2 * pl.Fc_l, Fs_m=2 * pl.Fs_m, Fs_l=2 * pl.Fs_l)]


def _worst(ms):
    """Element-wise worst case over plant variants of metric dicts."""
    out = {}
    for k in ms[0]:
        v = np.stack([m[k] for m in ms])
        out[k] = v.any(0) if v.dtype == bool else v.max(0)
    return out


def score(base, speed, om, ctd, est, horizon, est0, robust=False):
    """Metrics of ANFC for each candidate on both cases (worst over plant variants if
    ``robust``): dict case -> metric arrays (n,)."""
    out = {}
    sps, params = [], []
    for i in range(len(om)):
        a, _ = candidate_spec(base, om[i], ctd[i])
        params.append(base.replace(anfc=a).params("anfc"))
        s = sensor_spec(speed, tau=est0 * est[i], bw=est0 * est[i]) if speed != "difference" else sensor_spec(speed)
        cfg_s, sp = sensor.from_spec(s)
        sps.append(sp)
    cfg = base.sim.replace(horizon=horizon, record=False, sensor=cfg_s)
    P, S = trees.stack(params), trees.stack(sps, keep_integers=True)  # noise seeds stay integers
    for case in CASES:
        ref = references.paper_case(case, base.ramp)
        ms = []
        for pl in (plant_variants(base.plant) if robust else [base.plant]):
            r = batch_rollout("anfc", cfg, P, pl, ref, base.spec, axes=(0, None, None, None, 0), sensor=S)
            ms.append({k: np.asarray(v) for k, v in r.metrics.items()})
        out[case] = _worst(ms)
    return out


def feasible(m, u_max):
    return (~m["diverged"]) & (m["violation_fraction"] == 0) & (m["max_abs_e1_after"] <= 0.01) & \
        (m["peak_abs_u"] < u_max)


def full_run(base, anfc, anc, spec_s, horizon):
    """Metrics of ANFC, ANC (matched) and PID under the sensor, and ideal default ANFC, per case."""
    cfg_s, sp = sensor.from_spec(spec_s)
    pre = base.replace(anfc=anfc, anc=anc)
    rows = {}
    for case in CASES:
        ref = references.paper_case(case, base.ramp)
        row = {}
        for c in ("anfc", "anc", "pid"):
            r = rollout(c, pre.params(c), base.plant, ref, base.spec,
                        base.sim.replace(horizon=horizon, sensor=cfg_s), sensor=sp)
            row[c] = _figures(r, base)
        r = rollout("anfc", base.params("anfc"), base.plant, ref, base.spec, base.sim.replace(horizon=horizon))
        row["anfc_ideal_default"] = _figures(r, base)
        rows[case] = row
    return rows


def _figures(r, base):
    m = r.metrics
    e1, F1 = np.asarray(r.record.e)[:, 0], np.asarray(r.record.F)[:, 0]
    after = np.asarray(r.record.t) >= base.sim.transient
    return {"max_abs_e1_after": float(m["max_abs_e1_after"]), "violation_share": float(m["violation_fraction"]),
            "violation_share_after": float(np.mean(np.abs(e1[after]) >= F1[after])),
            "peak_abs_u": float(m["peak_abs_u"]), "tv_u": float(m["tv_u"]), "diverged": bool(m["diverged"])}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--full-horizon", type=float, default=20.0)
    ap.add_argument("--spread", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speeds", default="observer,filter")
    ap.add_argument("--center", help="JSON written by --out: search around its result (its speed kind)")
    ap.add_argument("--e1-cap", type=float, default=0.01, help="rank only candidates with max|e1| after 2 s <= this")
    ap.add_argument("--robust", action="store_true", help="score the worst case over plant_variants()")
    ap.add_argument("--candidate", help="OMEGA/CTD/SPEED/ESTIMATOR (e.g. 16,10,135,85/1,1.1,1,1/observer/320): "
                                        "skip the search, run the full check of this one")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    base = presets.get("default")
    est0 = {"observer": 300.0, "filter": 2e-3, "difference": 1.0}
    rng = np.random.default_rng(a.seed)
    best = []
    if a.candidate:
        om, ctd, speed, estv = a.candidate.split("/")
        best = [(0.0, speed, [float(v) for v in om.split(",")], [float(v) for v in ctd.split(",")], float(estv), 0.0)]
        a.rounds = 0
    center, speeds = None, a.speeds.split(",")
    if a.center:
        with open(a.center) as f:
            c = json.load(f)
        speeds = [c["speed"]]
        center = (c["omega"], c["ctd"], 1.0 if c["speed"] == "difference" else c["estimator"] / est0[c["speed"]])
    for speed in speeds:
        for rd in range(a.rounds):
            t0 = time.time()
            om, ctd, est = draw(rng, a.n, a.spread, center)
            res = score(base, speed, om, ctd, est, a.horizon, est0[speed], a.robust)
            tv = np.max([res[c]["tv_u"] for c in CASES], axis=0)
            e1 = np.max([res[c]["max_abs_e1_after"] for c in CASES], axis=0)
            ok = np.logical_and.reduce([feasible(res[c], base.plant.u_max) for c in CASES]) & (e1 <= a.e1_cap)
            for i in np.nonzero(ok)[0]:
                best.append((float(tv[i]), speed, om[i].tolist(), ctd[i].tolist(), float(est0[speed] * est[i]),
                             float(e1[i])))
            print(f"{speed} round {rd}: {int(ok.sum())}/{a.n} feasible, min TV {np.min(np.where(ok, tv, np.inf)):.4g} "
                  f"({time.time() - t0:.0f} s)", flush=True)
    best.sort()
    for b in best[:8]:
        print("TV %.4g  %s  omega=%s ctd=%s est=%.4g  max|e1|=%.4g" % (b[0], b[1], np.round(b[2], 1),
                                                                        np.round(b[3], 3), b[4], b[5]))
    if not best:
        return 1
    tv, speed, om, ctd, estv, _ = best[0]
    anfc, anc = candidate_spec(base, om, ctd)
    rows = full_run(base, anfc, anc, sensor_spec(speed, tau=estv, bw=estv), a.full_horizon)
    print(json.dumps(rows, indent=1))
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"speed": speed, "estimator": estv, "omega": om, "ctd": ctd, "anfc": dataclasses.asdict(anfc),
                       "anc": dataclasses.asdict(anc), "figures": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
