"""Benchmarks of anfc-jax: forward throughput, gradient cost, reservoir size, devices, and
the same closed loop in plain NumPy.

    python benchmarks/run.py [--quick] --out FILE.json [--only SECTION ...]

Each section runs in its own worker process (a fresh JAX: its own dtype, device count and
peak-memory reading) and returns one record per measurement; this script prints the table
and writes {"environment", "records", "summary"} to FILE.json. Sections:

- check:     the NumPy reference agrees with the JAX rollout (float64, both paper cases)
- forward:   closed-loop steps/s of ANFC, ANC, PID over batch sizes, float32 and float64, on the
             preset's law (``law = "default"``) and, for the ratios over NumPy, on the law numpy_ref
             implements (``law = "printed"``: ``numpy_ref.implemented_law``, narrowed: the same work)
- numpy:     the NumPy loop per run and vectorised over the batch (the printed law)
- grad:      value_and_grad time over forward time and peak memory against T, ± remat
- grad_tuning: the same for the loss anfc-tune optimises (tuning.problem._value_and_grad over
             _value; default job: preset default, ANFC, its parameter space, CLI segment/truncate)
- reservoir: ANFC forward for reservoir sizes N
- devices:   the batch sharded over 1 and 2 devices (virtual CPU devices on a CPU host)
- original:  the ANFC forward workload on the core as of commit d27640b (from git), for the
             speed-up; skipped with a message where that commit is not in the local history
- ops:       ns per element of the transcendental functions, XLA:CPU vs NumPy
- peer:      the paper's PID loop in python-control (one run, checked against the project's
             PID) and JAX's batched PID beside it; skipped with a message without ``control``
- scale:     ANFC float32 forward over B = 2^k up to 2^20 on a GPU (capped on a CPU host)
             and where throughput saturates

``--device auto|cpu|gpu``: auto takes what JAX finds; cpu sets JAX_PLATFORMS=cpu for every
worker; gpu stops with exit status 2 and one line when JAX sees no GPU.
- roofline:  operations per closed-loop step (jaxpr and optimised HLO) × their measured cost:
             the one-core bound, and the fraction of it the loop reaches (``roofline.py``)

Layout: this file holds the configurations, the orchestration (one worker process per
section and dtype) and the CLI; ``workers.py`` the workers (``opcost.py`` the ops section's,
``roofline.py`` the roofline's), ``report.py`` the summary, table and README block,
``common.py`` the timing protocol and environment record.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from common import commit_available  # noqa: E402
from report import summarise, table, update_readme  # noqa: E402,F401
from workers import WORKERS, log  # noqa: E402

ORIGINAL_COMMIT = "d27640b"  # the core before the performance work of issue 4
SECTIONS = ("check", "forward", "numpy", "grad", "grad_tuning", "reservoir", "devices", "original", "ops",
            "roofline", "peer", "scale")

FULL = {
    # forward: a list of runs, each (dtype, controllers, batches); T = 10,000 steps everywhere
    "forward": {"runs": [{"dtype": "float32", "controllers": ["anfc", "anc", "pid"], "batches": [1, 16, 256, 4096, 16384]},
                         {"dtype": "float32", "controllers": ["anfc"], "batches": [512]},
                         {"dtype": "float32", "controllers": ["anfc"], "batches": [4096], "sensor": "realistic"},
                         {"dtype": "float64", "controllers": ["anfc"], "batches": [1, 16, 256, 512, 4096, 16384]},
                         {"dtype": "float64", "controllers": ["anc", "pid"], "batches": [1, 256, 4096]},
                         # the law numpy_ref implements (the same work as the numpy section): the ratios' JAX side
                         {"dtype": "float64", "controllers": ["anfc"], "batches": [256, 4096, 16384], "law": "printed"},
                         {"dtype": "float32", "controllers": ["anfc"], "batches": [4096], "law": "printed"}],
                "steps": 10_000},
    # NumPy: per-step cost does not depend on T, so fewer steps are timed (the records say how many)
    "numpy": {"batches": [1, 16, 256, 4096, 16384], "steps": 300, "loop_runs": 2, "loop_steps": 500,
              "dtypes": ["float64", "float32"]},
    "grad": {"batch": 256, "steps": [1000, 3000, 10_000], "dtype": "float64", "mem_limit_gb": 6.0},
    "reservoir": {"sizes": [6, 32, 128], "batches": [256], "steps": 10_000, "dtype": "float32"},
    "devices": {"batches": [256, 4096], "steps": 10_000, "dtype": "float32", "counts": [1, 2]},
    "check": {"horizon": 1.0, "tol": 1e-9},
    # throughput does not depend on T at T >= 1000: the original core is timed over 2,000 steps
    "original": {"commit": ORIGINAL_COMMIT, "batches": [512, 4096], "steps": 2000, "dtypes": ["float32", "float64"]},
    "ops": {"reps": 300, "dtypes": ["float32", "float64"]},
    # python-control: one 20 s run of paper case 1; JAX's batched PID beside it (float64, T = 10,000)
    "peer": {"horizon": 20.0, "transient": 2.0, "jax_batches": [1, 4096], "jax_steps": 10_000},
    # B = 2^log2_min ... 2^20 (GPU) or 2^log2_max_cpu; stop when a point exceeds its budget
    "scale": {"dtype": "float32", "steps": 1000, "log2_min": 4, "log2_max_gpu": 20, "log2_max_cpu": 14,
              "point_budget_s": 60.0, "total_budget_s": 400.0, "mem_fraction": 0.5},
    # roofline: op counts of one step (jaxpr, optimised HLO), their costs, the bound against the loop at B
    "roofline": {"controllers": ["anfc", "anc", "pid"], "batch": 4096, "steps": 2000, "reps": 300,
                 "dtypes": ["float32", "float64"]},
    # the anfc-tune loss at T = 10 s / h, B = 256: the CLI's defaults (segment 0), then segment ≈ √T
    "grad_tuning": {"runs": [{"T": 10_000, "batch": 256}, {"T": 10_000, "batch": 256, "segment": 100}],
                    "dtype": "float64"},
}
QUICK = {
    "forward": {"runs": [{"dtype": "float32", "controllers": ["anfc", "pid"], "batches": [1, 4096]},
                         {"dtype": "float32", "controllers": ["anfc"], "batches": [4096], "sensor": "realistic"},
                         {"dtype": "float64", "controllers": ["anfc"], "batches": [1, 4096]},
                         {"dtype": "float64", "controllers": ["anfc"], "batches": [4096], "law": "printed"}], "steps": 1000},
    "numpy": {"batches": [1, 4096], "steps": 100, "loop_runs": 1, "loop_steps": 200, "dtypes": ["float64"]},
    "grad": {"batch": 256, "steps": [1000], "dtype": "float64", "mem_limit_gb": 6.0, "remat": [True]},
    "reservoir": {"sizes": [128], "batches": [256], "steps": 1000, "dtype": "float32"},
    "devices": {"batches": [4096], "steps": 1000, "dtype": "float32", "counts": [1, 2]},
    "check": {"horizon": 1.0, "tol": 1e-9, "random": False},
    "original": {"commit": ORIGINAL_COMMIT, "batches": [4096], "steps": 1000, "dtypes": ["float32"]},
    "ops": {"reps": 50, "dtypes": ["float64"]},
    "peer": {"horizon": 3.0, "transient": 2.0, "jax_batches": [1, 4096], "jax_steps": 2000},
    "scale": {"dtype": "float32", "steps": 1000, "log2_min": 6, "log2_max_gpu": 20, "log2_max_cpu": 12,
              "point_budget_s": 30.0, "total_budget_s": 240.0, "mem_fraction": 0.5},
    "roofline": {"controllers": ["anfc"], "batch": 4096, "steps": 1000, "reps": 100, "dtypes": ["float32"]},
    "grad_tuning": {"runs": [{"T": 1000, "batch": 64}], "dtype": "float64"},
}


# ------------------------------------------------------------------------------ orchestration

def _spawn(section, cfg, dtype, env_extra=None):
    env = dict(os.environ)
    env.update(env_extra or {})
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", section, "--dtype", dtype,
           "--config", json.dumps(cfg)]
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    recs = [json.loads(line[7:]) for line in proc.stdout.splitlines() if line.startswith("RECORD ")]
    if proc.returncode != 0:
        log(f"  worker {section} ({dtype}) exited with status {proc.returncode}")
        recs.append({"section": section, "error": f"worker exited with status {proc.returncode}", "dtype": dtype})
    return recs


def _environment(env_extra=None):
    code = ("import json, sys; sys.path.insert(0, %r); from common import environment; print(json.dumps(environment()))" % HERE)
    env = dict(os.environ)
    env.update(env_extra or {})
    out = subprocess.run([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True, check=True)
    return json.loads(out.stdout)


def run_all(conf, only):
    recs = []
    env0 = _environment()
    cpu = env0["platform"] == "cpu"
    for section in only:
        c = conf[section]
        log(f"[{section}]")
        if section == "forward":
            for dtype in dict.fromkeys(r["dtype"] for r in c["runs"]):
                recs += _spawn("forward", c, dtype)
        elif section in ("numpy", "ops", "roofline"):  # one worker per dtype
            for dtype in c["dtypes"]:
                recs += _spawn(section, c, dtype)
        elif section == "grad":
            for T in c["steps"]:
                for remat in c.get("remat", (False, True)):
                    recs += _spawn("grad", dict(c, T=T, remat=remat), c["dtype"])
        elif section == "reservoir":
            recs += _spawn("reservoir", c, c["dtype"])
        elif section == "devices":
            if cpu:
                for n in c["counts"]:
                    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}").strip()
                    recs += _spawn("devices", c, c["dtype"], {"XLA_FLAGS": flags})
            else:  # accelerators: every local device, unchanged script
                recs += _spawn("devices", c, c["dtype"])
        elif section == "check":
            recs += _spawn("check", c, "float64")
        elif section == "grad_tuning":
            for r in c["runs"]:
                recs += _spawn("grad_tuning", r, c["dtype"])
        elif section == "original":
            if not commit_available(c["commit"]):
                log(f"  skipped: commit {c['commit']} (the original core) is not in the local git history "
                    f"(an sdist or a shallow clone); `git fetch --unshallow` brings it")
                continue
            for dtype in c["dtypes"]:
                recs += _spawn("original", c, dtype)
        elif section == "peer":
            if importlib.util.find_spec("control") is None:
                log("  skipped: python-control is not installed (pip install -e '.[bench]')")
                continue
            recs += _spawn("peer", c, "float64")
        elif section == "scale":
            recs += _spawn("scale", c, c["dtype"])
    return env0, recs


def select_device(device: str):
    """Apply ``--device`` to this process's environment (inherited by the workers); a one-line
    problem, or None. gpu probes JAX in a subprocess and asks for a "gpu" platform."""
    if device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
    elif device == "gpu":
        code = "import jax; d = jax.devices()[0]; print(d.platform, jax.__version__)"
        out = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        found = out.stdout.split() if out.returncode == 0 else ["none", "?"]
        if found[0] not in ("gpu", "cuda", "rocm"):
            why = f"platform {found[0]!r}" if out.returncode == 0 else f"jax failed: {(out.stderr.strip().splitlines() or ['?'])[-1][:160]}"
            return (f"--device gpu: JAX sees no GPU ({why}, JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS', '')!r}); "
                    f"install jax[cuda12] or use --device auto|cpu")
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a subset that finishes in under two minutes")
    ap.add_argument("--out", help="JSON file for the records")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    ap.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--dtype", default="float64", help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--update-readme", metavar="JSON", help="write the table of a results file into benchmarks/README.md")
    ap.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto",
                    help="auto: what JAX finds; cpu: JAX_PLATFORMS=cpu in every worker; gpu: exit 2 without a GPU")
    a = ap.parse_args(argv)
    if a.update_readme:
        return update_readme(a.update_readme)
    if a.worker:
        sys.path.insert(0, HERE)
        WORKERS[a.worker](json.loads(a.config), a.dtype)
        return 0
    if not a.out:
        ap.error("--out FILE.json is required")
    problem = select_device(a.device)
    if problem:
        print(f"run.py: {problem}", file=sys.stderr)
        return 2
    sys.path.insert(0, HERE)
    conf = QUICK if a.quick else FULL
    only = a.only or list(SECTIONS)
    t0 = time.time()
    env, recs = run_all(conf, only)
    env["loadavg_end"] = list(os.getloadavg())
    env["wall_seconds"] = time.time() - t0
    env["mode"] = "quick" if a.quick else "full"
    env["device_option"] = a.device
    env["config"] = {k: conf[k] for k in only}
    summary = summarise(recs)
    text = table(env, recs, summary)
    print(text)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    tmp = a.out + f".tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump({"environment": env, "records": recs, "summary": summary, "table": text}, fh, indent=1)
    os.replace(tmp, a.out)
    log(f"wrote {a.out} ({len(recs)} records, {env['wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
