"""Target 1 of issue 16: parameter recovery by ``anfc identify`` on recordings simulated from a known plant.

    python benchmarks/identify.py [--presets default light heavy soft] [--duration 30] [--seed 0]
                                  [--spread 0.5] [--noise 2e-5] [--out benchmarks/results/identify.json]

For each servo preset (its ``[plant]`` is the truth):

1. the truth with the ``realistic`` preset's sensor (64000-count encoders on both shafts, α-β speed
   observers at 320 rad/s, one sample of delay) plus seeded white angle noise (``--noise`` rad on
   each encoder before quantisation, sensor seed = ``--seed``);
2. a start ("guess"): the truth's ``[model]`` and every fitted ``[plant]`` field off by a seeded
   factor drawn from e^U(−spread, spread) (spread 0.5: up to 1.65× either way), the backlash
   shape r·α and the friction shape F_s/F_c kept;
3. ``anfc excite``'s design from the guess (what a user with only the guess would run), played
   open loop through the truth (``anfc simulate --torque-file``'s ``record.simulate``);
4. ``fit.run`` from the guess (default fields J_m, J_l, b_m, b_l, k, α, Fc_m, Fc_l, c_s; default
   stages), last 20 % held out;
5. the errors against the truth, and the held-out RMS angle error of the fitted model against
   that of the true model on the same held-out segments (each with its segments' initial states
   fitted, parameters frozen).

Pass criteria (the issue's): J_m, J_l, k, b_m + b_l, Fc_m, Fc_l within 5 %; α within 20 % or
flagged; held-out RMS of θl and θm ≤ 2× the true model's.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

CHECKED = ("J_m", "J_l", "k", "b_m+b_l", "Fc_m", "Fc_l")


def realistic_sensor(noise: float, seed: int):
    from anfc_jax.config import presets

    import dataclasses

    s = presets.get("realistic").sensor
    return dataclasses.replace(s, noise_load=noise, noise_motor=noise, seed=seed)


def guess_of(truth, seed: int, spread: float):
    from anfc_jax.ident import model

    return model.perturbed(truth, seed, spread, name=f"{truth.name}-guess")


def one(name: str, duration: float, seed: int, spread: float, noise: float, log) -> dict:
    from anfc_jax.config import presets
    from anfc_jax.ident import excite, fit, record

    base = presets.get(name)
    truth = base.replace(sensor=realistic_sensor(noise, seed))
    guess = guess_of(truth, seed, spread)
    ex = excite.design(guess, duration=duration, seed=seed)
    t0 = time.time()
    rec, info = record.simulate(truth, ex.u)
    x = info["x"]
    tw = x[:, 2] - x[:, 0]
    res, pb = fit.run(guess, rec, fit.FitOptions(progress=False), log=log)
    p = truth.plant
    true = {n: float(getattr(p, n)) for n in res.names}
    true["b_m+b_l"] = float(p.b_m + p.b_l)
    got = dict(res.values)
    got["b_m+b_l"] = got["b_m"] + got["b_l"]
    start = {n: float(pb.setup.space.p0[i]) for i, n in enumerate(res.names)}
    start["b_m+b_l"] = start["b_m"] + start["b_l"]
    rel = {n: (got[n] - true[n]) / true[n] if true[n] else None for n in true}
    ho_fit = res.channels["heldout"]["fitted_states"]
    ho_true = fit.heldout(fit.Eval(pb, plant=p))["fitted_states"]
    ratio = {c: ho_fit[c]["rms"] / ho_true[c]["rms"] for c in ("theta_l", "theta_m")}
    ok = {n: abs(rel[n]) <= 0.05 for n in CHECKED}
    ok["alpha"] = abs(rel["alpha"]) <= 0.2 or "alpha" in res.flags
    ok["heldout"] = all(v <= 2.0 for v in ratio.values())
    return {"preset": name, "duration_s": duration, "samples": len(rec.t),
            "gap_crossed": bool(tw.min() < -p.alpha and tw.max() > p.alpha),
            "true": true, "start": start, "fitted": got, "rel_error": rel,
            "se_rel": {n: (res.se[n] / abs(got[n]) if got[n] else None) for n in res.names},
            "flags": res.flags, "heldout_rms_fitted": {c: ho_fit[c]["rms"] for c in ratio},
            "heldout_rms_true": {c: ho_true[c]["rms"] for c in ratio}, "heldout_ratio": ratio,
            "pass": ok, "all_pass": all(ok.values()), "fit_wall_s": res.wall_s, "wall_s": time.time() - t0}


def table(rows: list) -> str:
    pct = lambda v: "—" if v is None else f"{100 * v:+.2f} %"
    head = "| preset | J_m | J_l | k | b_m + b_l | Fc_m | Fc_l | α | c_s | held-out RMS θl / θm (× true) | fit (s) | pass |"
    out = [head, "|---" * 12 + "|"]
    for r in rows:
        e = r["rel_error"]
        a = pct(e["alpha"]) + (" (flagged)" if "alpha" in r["flags"] else "")
        cs = (f"{r['fitted']['c_s']:.2g} (true 0)" if not r["true"]["c_s"] else pct(e["c_s"])) \
            + (" (flagged)" if "c_s" in r["flags"] else "")
        ho = " / ".join(f"{r['heldout_ratio'][c]:.3f}" for c in ("theta_l", "theta_m"))
        out.append(f"| `{r['preset']}` | {pct(e['J_m'])} | {pct(e['J_l'])} | {pct(e['k'])} | {pct(e['b_m+b_l'])} | "
                   f"{pct(e['Fc_m'])} | {pct(e['Fc_l'])} | {a} | {cs} | {ho} | {r['fit_wall_s']:.0f} | "
                   f"{'yes' if r['all_pass'] else 'NO: ' + ', '.join(k for k, v in r['pass'].items() if not v)} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["default", "light", "heavy", "soft"])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spread", type=float, default=0.5)
    ap.add_argument("--noise", type=float, default=2e-5)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify.json"))
    a = ap.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    log = lambda s: print("   ", s, file=sys.stderr, flush=True)  # noqa: E731
    rows = []
    for name in a.presets:
        print(f"== {name}", file=sys.stderr, flush=True)
        r = one(name, a.duration, a.seed, a.spread, a.noise, log)
        rows.append(r)
        print(table([r]).splitlines()[-1], flush=True)
    doc = {"command": "python benchmarks/identify.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.processor() or platform.platform()}",
           "dtype": "float64", "jax": jax.__version__, "noise_rad": a.noise, "spread": a.spread, "seed": a.seed,
           "rows": rows}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(doc, f, indent=1, default=float)
    print(table(rows))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
