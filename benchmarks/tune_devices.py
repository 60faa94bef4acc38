"""A tuning step (``Objective.value_and_grad``, what anfc-tune's Adam calls) on 1 and on 2 CPU
devices, and whether the two give the same bits.

    python benchmarks/tune_devices.py [--T 6000] [--batch 16] [--rounds 3] [--repeats 3] --out FILE.json

Defaults: anfc-tune's (preset default, ANFC, its parameter space, a 6 s training horizon =
6000 samples, a minibatch of 16, float64), the objective built as ``workers_tuning.build``
builds it. Each round starts a fresh process per device count (1, 2, 1, 2, ...: a change in
the machine's load hits both); a process compiles, then times ``repeats`` calls of the shard
form's value_and_grad and of its forward (``value``) and, with one device, of the plain form
(``problem._value_and_grad``: the whole batch in one program, what the objective ran before
issue 17's shards). Reported: medians over the rounds of each process's median, the load
average, and whether loss and gradient are bitwise equal between the device counts.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def worker(T: int, B: int, repeats: int, plain: bool, split) -> dict:
    sys.path.insert(0, HERE)
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from tuning import problem, shards
    from workers_tuning import build
    if split:
        shards.SPLIT = int(split)
    s, obj, u, cases = build(T, B, "float64")

    def timed(fn):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first = time.perf_counter() - t0
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t0)
        return out, first, ts

    (res, c_vg, t_vg) = timed(lambda: obj.value_and_grad(u, cases))
    (_, c_f, t_f) = timed(lambda: obj.value(u, cases))
    (L, _), g = res
    out = {"devices": jax.device_count(), "width": shards.width(B, "grad"), "n_shards": shards.layout(B, kind="grad").n_shards,
           "vg_s": t_vg, "vg_first_s": c_vg, "value_s": t_f, "value_first_s": c_f,
           "loss": float(L), "grad": np.asarray(g).tolist()}
    if plain:
        args = obj._args(cases)
        (pres, c_p, t_p) = timed(lambda: problem._value_and_grad(obj.static, jnp.asarray(u), *args))
        (pL, _), pg = pres
        out.update(plain_vg_s=t_p, plain_vg_first_s=c_p, plain_loss=float(pL),
                   plain_grad_rel=float(np.max(np.abs(np.asarray(pg) - np.asarray(g))) / np.max(np.abs(np.asarray(pg)))))
    return out


def _run(devices: int, a) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--T", str(a.T), "--batch", str(a.batch),
           "--repeats", str(a.repeats)] + (["--with-plain"] if devices == 1 and a.plain else []) \
        + (["--split", str(a.split)] if a.split else [])
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    env.pop("ANFC_FAST_COMPILE", None)
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"worker failed ({devices} devices):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--T", type=int, default=6000, help="samples of the training horizon (default 6000: 6 s)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-plain", dest="plain", action="store_false", help="skip the plain one-program form")
    ap.add_argument("--with-plain", action="store_true", help=argparse.SUPPRESS)  # (worker)
    ap.add_argument("--split", type=int, default=None, help=argparse.SUPPRESS)  # shards.SPLIT (exploration)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(a.T, a.batch, a.repeats, a.with_plain, a.split)))
        return 0
    runs = {1: [], 2: []}
    loads = [os.getloadavg()]
    for _ in range(a.rounds):
        for n in (1, 2):
            runs[n].append(_run(n, a))
            loads.append(os.getloadavg())
            r = runs[n][-1]
            print(f"{n} device(s): value_and_grad {statistics.median(r['vg_s']):.3f} s, value "
                  f"{statistics.median(r['value_s']):.3f} s" + (f", plain {statistics.median(r['plain_vg_s']):.3f} s"
                                                               if "plain_vg_s" in r else ""), file=sys.stderr)
    med = lambda n, k: statistics.median(statistics.median(r[k]) for r in runs[n])  # noqa: E731
    summary = {"T": a.T, "batch": a.batch, "width": runs[1][0]["width"], "n_shards": runs[1][0]["n_shards"],
               "vg_1_s": med(1, "vg_s"), "vg_2_s": med(2, "vg_s"), "value_1_s": med(1, "value_s"),
               "value_2_s": med(2, "value_s"),
               "bitwise": all(r["loss"] == runs[1][0]["loss"] and r["grad"] == runs[1][0]["grad"]
                              for n in (1, 2) for r in runs[n]),
               "loadavg": loads, "machine": platform.processor() or platform.machine(), "cores": os.cpu_count()}
    if a.plain:
        summary["plain_vg_1_s"] = med(1, "plain_vg_s")
        summary["plain_grad_rel"] = max(r["plain_grad_rel"] for r in runs[1])
    summary["speedup_2_over_1"] = summary["vg_1_s"] / summary["vg_2_s"]
    print(json.dumps(summary, indent=1))
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"summary": summary, "runs": {str(k): v for k, v in runs.items()}}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
