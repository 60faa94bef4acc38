"""`anfc compare` wall time on one device and on the default device setting (one per core),
and whether the two runs.csv are byte-identical.

    python benchmarks/compare_devices.py [--n 4096] [--horizon H] [--repeats 1] --out FILE.json

Each run is a fresh `anfc compare` process (compile included, as a user waits for it), the
one-device run with ``--cpu-devices 1``, the default without the option. The runs alternate
(1, default, 1, default, ...) so that a change in the machine's load hits both; the medians
and their ratio are reported. Target (issue 17): the default ≤ 105 s for N = 4096 on the
2-core machine, runs.csv byte-identical to one device.
"""
from __future__ import annotations

import argparse
import filecmp
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

TARGET_S = 105.0


def _run(n: int, horizon, devices, out: str) -> dict:
    cmd = [sys.executable, "-m", "anfc_jax.cli", "compare", "--n", str(n), "--out", out, "--no-progress",
           "--no-figures"]
    if horizon is not None:
        cmd += ["--horizon", str(horizon)]
    if devices is not None:
        cmd += ["--cpu-devices", str(devices)]
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    t0, c0 = time.perf_counter(), os.times()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall, c1 = time.perf_counter() - t0, os.times()
    if r.returncode:
        raise SystemExit(f"compare failed ({' '.join(cmd)}):\n{r.stderr[-2000:]}")
    line = next((ln for ln in r.stderr.splitlines() if "device(s)" in ln), "")
    return {"wall_s": wall, "cpu_s": (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system),
            "devices_line": line.strip()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--horizon", type=float, default=None, help="s (default: the preset's, 20 s)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", required=True, help="JSON file for the figures")
    a = ap.parse_args(argv)
    runs = {"1": [], "default": []}
    identical = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.repeats):
            outs = {}
            for key, dev in (("1", 1), ("default", None)):
                outs[key] = os.path.join(tmp, f"{key}_{i}")
                rec = _run(a.n, a.horizon, dev, outs[key])
                runs[key].append(rec)
                print(f"  {key:>7}: {rec['wall_s']:.1f} s wall, {rec['cpu_s']:.1f} s CPU  [{rec['devices_line']}]",
                      flush=True)
            identical.append(filecmp.cmp(os.path.join(outs["1"], "runs.csv"), os.path.join(outs["default"], "runs.csv"),
                                         shallow=False))
    med = {k: statistics.median(r["wall_s"] for r in v) for k, v in runs.items()}
    res = {"n": a.n, "horizon": a.horizon, "runs": runs, "median_wall_s": med,
           "speedup": med["1"] / med["default"], "runs_csv_identical": all(identical),
           "target": {"default_wall_s": TARGET_S, "hit": med["default"] <= TARGET_S and all(identical)},
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()}}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump(res, fh, indent=2)
    print(f"anfc compare --n {a.n}: one device {med['1']:.1f} s, default {med['default']:.1f} s "
          f"({res['speedup']:.2f}x), runs.csv identical: {all(identical)}; target <= {TARGET_S:.0f} s: "
          f"{'hit' if res['target']['hit'] else 'missed'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
