"""The references of docs/derivation.md §4b that ask more torque than u_max, and a feasible 4 Hz sine.

    python benchmarks/limits.py [--preset default] [--horizon 10] [--div-error RAD] [--out FILE.json]

Twelve ramped sines and six trains of ±D moves (at 1, 3, 5 and 7 s), each with its rigid-body demand
max_t |(J_m + J_l)·ẍ_d + (b_m + b_l)·ẋ_d| / u_max, plus 0.1 rad at 4 Hz (feasible) and the issue's p2p
(±3 rad in 0.25 s at 1 and 3 s, ≈ 2× u_max). Each is run by ANFC and ANC of the preset, by the same
laws before issue 19 (the CTD feed-forward, no adaptation gate, no braking curve: "printed" here) and with
only the feed-forward switched ("ctd"), and by the preset's PID; the figure is max|e1| after 2 s (rad),
"div." where the run diverged under the preset's rule (|e1| ≥ sim.div_error included). Prints a Markdown
table and, with --out, writes JSON. A script for the documentation, not a test.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

SINES = [(0.5, 3.0), (0.5, 3.5), (0.5, 4.0), (0.5, 4.5), (0.3, 4.0), (0.3, 5.0), (0.3, 5.5), (1.0, 2.2),
         (1.0, 2.5), (2.0, 1.5), (0.2, 6.0), (0.7, 3.0)]
MOVES = [(1.0, 0.18), (2.0, 0.25), (2.0, 0.20), (0.5, 0.12), (0.5, 0.10), (1.0, 0.14)]


def cases():
    """(names, stacked references): the 18 infeasible ones, 0.1 rad at 4 Hz, the issue's p2p."""
    from anfc_jax.sim import references as R

    refs, names = [], []
    slots = [(0.0, 1.0, 0.0)] * 4  # every reference has 4 move slots and one sine slot (one vmap)
    for A, f in SINES + [(0.1, 4.0)]:
        refs.append(R.make_ref([A], [1.0 / f], [0.0], moves=slots, ramp=1.0))
        names.append(f"sine {A:g} rad, {f:g} Hz")
    for D, T in MOVES:
        refs.append(R.make_ref([0.0], [1.0], [0.0], moves=[(1, T, D), (3, T, -D), (5, T, D), (7, T, -D)], ramp=1.0))
        names.append(f"p2p ±{D:g} rad in {T:g} s")
    refs.append(R.make_ref([0.0], [1.0], [0.0], moves=[(1, 0.25, 3.0), (3, 0.25, -3.0)] + slots[:2], ramp=1.0))
    names.append("p2p ±3 rad in 0.25 s (issue 19)")
    return names, R.stack(refs)


def variants(p):
    """{column: (controller, preset)}."""
    def law(**kw):
        anc = {k: v for k, v in kw.items() if k not in ("brake", "brake_ahead")}
        return p.replace(anfc=dataclasses.replace(p.anfc, **kw), anc=dataclasses.replace(p.anc, **anc))
    printed = law(ref_ff="ctd", adapt_gate=0.0, brake=0.0, inner_floor=0.0, brake_ahead=0.0)
    printed = printed.replace(model=printed.model._replace(alpha=0.0))  # and no model backlash (§4g)
    return {"ANFC": ("anfc", p), "ANFC ctd": ("anfc", law(ref_ff="ctd")), "ANFC printed": ("anfc", printed),
            "ANC": ("anc", p), "ANC printed": ("anc", printed), "PID": ("pid", p)}


def run(preset: str = "default", horizon: float = 10.0, div_error=None) -> dict:
    import jax
    jax.config.update("jax_enable_x64", True)
    from anfc_jax.config import presets
    from anfc_jax.experiments import feasibility, plant_draws
    from anfc_jax.sim.rollout import batch_rollout

    p = presets.load(preset)
    names, refs = cases()
    n = len(names)
    demand = feasibility.required_torque(refs, plant_draws.stack([p.plant] * n), horizon) / p.plant.u_max
    out = {"preset": preset, "horizon": horizon, "names": names, "demand": demand.tolist(), "columns": {}}
    t0 = time.time()
    for col, (ctl, q) in variants(p).items():
        cfg = q.sim.replace(horizon=horizon, record=False)
        if div_error is not None:
            cfg = cfg.replace(div_error=float(div_error))
        sens = None if q.sim.sensor.ideal else q.sensor_params()
        m = batch_rollout(ctl, cfg, q.params(ctl), q.plant, refs, q.spec, axes=(None, None, 0, None), sensor=sens).metrics
        out["columns"][col] = {k: np.asarray(m[k]).tolist() for k in ("max_abs_e1_after", "max_abs_e1", "diverged",
                                                                      "saturated_share")}
    out["wall_s"] = round(time.time() - t0, 1)
    return out


def markdown(res: dict) -> str:
    cols = list(res["columns"])
    val = lambda c, j: None if res["columns"][c]["diverged"][j] else res["columns"][c]["max_abs_e1_after"][j]  # noqa: E731
    fmt = lambda v: "div." if v is None else f"{v:.3g}"  # noqa: E731
    lines = ["| reference | demand/u_max | " + " | ".join(cols) + " | ANFC / best(ANC, PID) |",
             "|---|---|" + "---|" * (len(cols) + 1)]
    for j, name in enumerate(res["names"]):
        a, b, c = val("ANFC", j), val("ANC", j), val("PID", j)
        best = min([x for x in (b, c) if x is not None], default=None)
        ratio = "–" if a is None or best is None else f"{a / best:.2f}"
        lines.append(f"| {name} | {res['demand'][j]:.2f} | " + " | ".join(fmt(val(k, j)) for k in cols) + f" | {ratio} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--div-error", type=float, default=None, help="rad (default: the preset's)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    res = run(a.preset, a.horizon, a.div_error)
    print(markdown(res))
    print(f"\n{res['wall_s']} s of runs", file=sys.stderr)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
