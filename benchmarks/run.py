"""Benchmarks of anfc-jax: forward throughput, gradient cost, reservoir size, devices, and
the same closed loop in plain NumPy.

    python benchmarks/run.py [--quick] --out FILE.json [--only SECTION ...]

Each section runs in its own worker process (a fresh JAX: its own dtype, device count and
peak-memory reading) and returns one record per measurement; this script prints the table
and writes {"environment", "records", "summary"} to FILE.json. Sections:

- check:     the NumPy reference agrees with the JAX rollout (float64, both paper cases)
- forward:   closed-loop steps/s of ANFC, ANC, PID over batch sizes, float32 and float64
- numpy:     the NumPy loop per run and vectorised over the batch
- grad:      value_and_grad time over forward time and peak memory against T, ± remat
- reservoir: ANFC forward for reservoir sizes N
- devices:   the batch sharded over 1 and 2 devices (virtual CPU devices on a CPU host)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

def worker_ops(cfg, dtype):
    """ns per element of the transcendental functions the loop is made of, XLA:CPU vs NumPy, on
    4096-element arrays (what bounds the loop: ≈ 90 transcendental evaluations per step)."""
    jax = _setup(dtype)
    import jax.numpy as jnp
    import numpy as np
    from common import jax_sync, time_calls
    n, reps = 4096, cfg["reps"]
    ops = {"tanh": (jnp.tanh, np.tanh), "exp": (lambda x: jnp.exp(-x), lambda x: np.exp(-x)),
           "log": (lambda x: jnp.log(x + 1.5), lambda x: np.log(x + 1.5)), "sin": (jnp.sin, np.sin),
           "pow": (lambda x: jnp.power(x + 1.5, 0.25), lambda x: np.power(x + 1.5, 0.25)),
           "divide": (lambda x: 1.0 / (x + 2.0), lambda x: 1.0 / (x + 2.0))}
    for name, (jf, nf) in ops.items():
        def chain(x, f=jf):
            def body(i, x):
                for _ in range(10):
                    x = f(x)
                return x
            return jax.lax.fori_loop(0, reps, body, x)
        x = jnp.linspace(0.1, 0.9, n, dtype=dtype)
        c = jax.jit(chain).lower(x).compile()
        t_x, _, _ = time_calls(lambda: c(x), 3, jax_sync)
        xn = np.linspace(0.1, 0.9, n).astype(dtype)

        def npchain(x=xn, f=nf):
            for _ in range(reps // 10):
                for _ in range(10):
                    x = f(x)
            return x
        t_n, _, _ = time_calls(npchain, 3)
        emit({"section": "ops", "impl": "jax", "op": name, "dtype": dtype, "ns_per_element": t_x / (reps * 10 * n) * 1e9,
              "numpy_ns_per_element": t_n / (reps // 10 * 10 * n) * 1e9})
        log(f"  ops {dtype} {name}: XLA {t_x / (reps * 10 * n) * 1e9:.2f} ns, NumPy {t_n / (reps // 10 * 10 * n) * 1e9:.2f} ns per element")


ORIGINAL_COMMIT = "d27640b"  # the core before the performance work of issue 4
SECTIONS = ("check", "forward", "numpy", "grad", "reservoir", "devices", "original", "ops")

FULL = {
    # forward: a list of runs, each (dtype, controllers, batches); T = 10,000 steps everywhere
    "forward": {"runs": [{"dtype": "float32", "controllers": ["anfc", "anc", "pid"], "batches": [1, 16, 256, 4096, 16384]},
                         {"dtype": "float32", "controllers": ["anfc"], "batches": [512]},
                         {"dtype": "float64", "controllers": ["anfc"], "batches": [1, 16, 256, 512, 4096, 16384]},
                         {"dtype": "float64", "controllers": ["anc", "pid"], "batches": [1, 256, 4096]}],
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
}
QUICK = {
    "forward": {"runs": [{"dtype": "float32", "controllers": ["anfc", "pid"], "batches": [1, 4096]},
                         {"dtype": "float64", "controllers": ["anfc"], "batches": [1, 4096]}], "steps": 1000},
    "numpy": {"batches": [1, 4096], "steps": 100, "loop_runs": 1, "loop_steps": 200, "dtypes": ["float64"]},
    "grad": {"batch": 256, "steps": [1000], "dtype": "float64", "mem_limit_gb": 6.0, "remat": [True]},
    "reservoir": {"sizes": [128], "batches": [256], "steps": 1000, "dtype": "float32"},
    "devices": {"batches": [4096], "steps": 1000, "dtype": "float32", "counts": [1, 2]},
    "check": {"horizon": 1.0, "tol": 1e-9, "random": False},
    "original": {"commit": ORIGINAL_COMMIT, "batches": [4096], "steps": 1000, "dtypes": ["float32"]},
    "ops": {"reps": 50, "dtypes": ["float64"]},
}


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def emit(rec):
    print("RECORD " + json.dumps(rec), flush=True)


# ------------------------------------------------------------------------------ workers
# Each worker runs in a fresh process; jax is imported only there.

def _setup(dtype):
    import jax
    jax.config.update("jax_enable_x64", dtype == "float64")
    return jax


def _forward_fn(controller, cfg):
    import jax
    from anfc_jax.sim.rollout import make_rollout
    return jax.jit(jax.vmap(make_rollout(controller, cfg), in_axes=(None, None, 0, None, None)))


def _forward_args(preset, controller, B, dtype):
    """Inputs of the jitted rollout; the reference trimmed of its empty slots as rollout() and
    batch_rollout() do (the NumPy baseline gets the same trimmed reference)."""
    import jax.numpy as jnp
    from anfc_jax.sim.rollout import trim_reference
    from common import cast, sine_batch
    ref = trim_reference(sine_batch(B, preset.ramp))
    return (cast(preset.params(controller), dtype), cast(preset.plant, dtype), cast(ref, dtype),
            cast(preset.spec, dtype), jnp.zeros((4,), dtype))


def _time_forward(preset, controller, B, T, dtype, repeats, section, n_res=None, devices=1, shard=None):
    import jax
    from common import jax_sync, record, time_calls
    cfg = preset.sim.replace(horizon=T * preset.sim.h, record=False)
    args = _forward_args(preset, controller, B, dtype)
    if shard is not None:
        args = shard(args)
    fn = _forward_fn(controller, cfg)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    med, walls, cpu = time_calls(lambda: compiled(*args), repeats, jax_sync)
    out = compiled(*args)
    n_div = int(jax.numpy.sum(out.diverged))
    rec = record(section, "jax", controller, dtype, B, T, n_res or preset.esn.n, devices, med,
                 compile_seconds=compile_s, repeats=walls, cpu_seconds=cpu, diverged=n_div)
    log(f"  {section} jax {controller} {dtype} B={B} T={T} N={rec['reservoir_size']} dev={devices}: "
        f"{med:.3f} s, {rec['steps_per_second']:.3g} steps/s (compile {compile_s:.1f} s)")
    return rec


def _repeats(B, T):
    """Fewer repeats for the long runs (the median of 3 otherwise)."""
    return 3 if B * T <= 4096 * 10_000 else 2


def worker_forward(cfg, dtype):
    _setup(dtype)
    from anfc_jax.config import presets
    preset = presets.get("default")
    for run in cfg["runs"]:
        if run["dtype"] != dtype:
            continue
        for controller in run["controllers"]:
            for B in run["batches"]:
                emit(_time_forward(preset, controller, B, cfg["steps"], dtype, _repeats(B, cfg["steps"]), "forward"))


def worker_reservoir(cfg, dtype):
    import dataclasses
    _setup(dtype)
    from anfc_jax.config import presets
    base = presets.get("default")
    for n in cfg["sizes"]:
        preset = base.replace(esn=dataclasses.replace(base.esn, n=n))
        for B in cfg["batches"]:
            emit(_time_forward(preset, "anfc", B, cfg["steps"], dtype, _repeats(B, cfg["steps"]), "reservoir", n_res=n))


def worker_devices(cfg, dtype):
    jax = _setup(dtype)
    from jax.sharding import NamedSharding, PartitionSpec as P
    from anfc_jax.config import presets
    preset = presets.get("default")
    D = len(jax.devices())
    import numpy as np
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("b",))
    batch, repl = NamedSharding(mesh, P("b")), NamedSharding(mesh, P())

    def shard(args):
        params, plant, ref, spec, x0 = args
        put = lambda tree, s: jax.tree_util.tree_map(lambda a: jax.device_put(a, s), tree)
        return put(params, repl), put(plant, repl), put(ref, batch), put(spec, repl), put(x0, repl)

    for B in cfg["batches"]:
        emit(_time_forward(preset, "anfc", B, cfg["steps"], dtype, _repeats(B, cfg["steps"]), "devices",
                           devices=D, shard=shard))


def worker_grad(cfg, dtype):
    """One (T, remat) point: value_and_grad of the mean RMS tracking error w.r.t. every ANFC parameter."""
    jax = _setup(dtype)
    import jax.numpy as jnp
    from anfc_jax.config import presets
    from anfc_jax.sim.rollout import make_rollout
    from common import jax_sync, memory_analysis, peak_rss_bytes, record, reset_peak_rss, rss_hwm_bytes, time_calls
    preset = presets.get("default")
    B, T, remat = cfg["batch"], cfg["T"], cfg["remat"]
    sim = preset.sim.replace(horizon=T * preset.sim.h, record=False, remat=remat)
    params, plant, ref, spec, x0 = _forward_args(preset, "anfc", B, dtype)
    run = jax.vmap(make_rollout("anfc", sim), in_axes=(None, None, 0, None, None))

    def loss(p):
        return jnp.mean(run(p, plant, ref, spec, x0).metrics["rms_e1"])

    rss0 = peak_rss_bytes()
    fwd = jax.jit(loss).lower(params).compile()
    t0 = time.perf_counter()
    vg = jax.jit(jax.value_and_grad(loss)).lower(params).compile()
    compile_s = time.perf_counter() - t0
    mem_f, mem_g = memory_analysis(fwd), memory_analysis(vg)
    common = dict(remat=remat, memory_xla_forward=mem_f, memory_xla_grad=mem_g, rss_before_bytes=rss0)
    est = mem_g.get("total_bytes", 0)
    if est > cfg["mem_limit_gb"] * 2 ** 30:
        log(f"  grad T={T} remat={remat}: skipped, XLA needs {est / 2 ** 30:.1f} GB > {cfg['mem_limit_gb']} GB")
        emit(record("grad", "jax", "anfc", dtype, B, T, preset.esn.n, 1, float("nan"), kind="value_and_grad",
                    skipped=f"XLA buffers {est / 2 ** 30:.1f} GB > limit {cfg['mem_limit_gb']} GB", **common))
        return
    reps = 3 if T <= 3000 else 2
    rss_compiled = peak_rss_bytes()  # includes the compiler's own peak
    t_f, walls_f, cpu_f = time_calls(lambda: fwd(params), reps, jax_sync)
    # run-time peak of value_and_grad alone: reset the kernel's high-water mark after compiling
    import gc
    gc.collect()
    hwm_ok = reset_peak_rss()
    t_g, walls_g, cpu_g = time_calls(lambda: vg(params), reps, jax_sync)
    val, grads = vg(params)
    gnorm = float(jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree_util.tree_leaves(grads))))
    rss = rss_hwm_bytes() if hwm_ok else peak_rss_bytes()
    common.update(rss_peak_bytes=rss, rss_peak_method="VmHWM after compile (run only)" if hwm_ok else "ru_maxrss (incl. compile)",
                  rss_peak_incl_compile_bytes=max(rss_compiled, peak_rss_bytes()), grad_norm=gnorm, loss=float(val))
    emit(record("grad", "jax", "anfc", dtype, B, T, preset.esn.n, 1, t_f, kind="forward", repeats=walls_f,
                cpu_seconds=cpu_f, **common))
    emit(record("grad", "jax", "anfc", dtype, B, T, preset.esn.n, 1, t_g, kind="value_and_grad", repeats=walls_g,
                cpu_seconds=cpu_g, compile_seconds=compile_s, grad_over_forward=t_g / t_f, **common))
    log(f"  grad T={T} remat={remat}: forward {t_f:.3f} s, value_and_grad {t_g:.3f} s (×{t_g / t_f:.2f}), "
        f"XLA {est / 2 ** 20:.0f} MiB, peak RSS {rss / 2 ** 20:.0f} MiB (before compile {rss0 / 2 ** 20:.0f})")


def _numpy_inputs(preset, controller, B, dtype):
    import numpy as np
    import numpy_ref as nr
    from common import sine_batch
    dt = np.dtype(dtype).type
    from anfc_jax.sim.rollout import trim_reference
    return (nr.to_numpy(preset.params(controller), dt), nr.to_numpy(preset.plant, dt),
            nr.to_numpy(trim_reference(sine_batch(B, preset.ramp)), dt), nr.to_numpy(preset.spec, dt))


def worker_check(cfg, dtype):
    """NumPy reference vs JAX rollout, float64: max |state error| over the horizon."""
    _setup("float64")
    import numpy as np
    import numpy_ref as nr
    from anfc_jax.config import presets
    from anfc_jax.sim import references
    from anfc_jax.sim.rollout import batch_rollout
    from common import record, sine_batch
    preset = presets.get("default")
    sim = preset.sim.replace(horizon=cfg["horizon"])
    paper = references.stack([references.paper_case(c, preset.ramp) for c in references.PAPER_CASES])
    cases = [("paper cases", paper)] + ([("8 random sines", sine_batch(8, preset.ramp, seed=1))] if cfg.get("random", True) else [])
    for name, ref in cases:
        for controller in ("anfc", "anc"):
            p = preset.params(controller)
            r = batch_rollout(controller, sim, p, preset.plant, ref, preset.spec, axes=(None, None, 0, None))
            o = nr.simulate(nr.to_numpy(p), nr.to_numpy(preset.plant), nr.to_numpy(ref), nr.to_numpy(preset.spec),
                            sim.n_steps, h=sim.h, substeps=sim.substeps, ctd_substeps=sim.ctd_substeps,
                            funnel_on=controller == "anfc", recovery=sim.recovery, gain_form=sim.gain_form,
                            transient=sim.transient, record=True)
            xj = np.moveaxis(np.asarray(r.record.x), 1, 0)  # (T, B, 4)
            err = np.abs(xj - o.traj)
            err_final = float(np.max(np.abs(np.asarray(r.x_final) - o.x)))
            worst = max(float(err.max()), err_final)
            metric_err = max(float(np.max(np.abs(np.asarray(r.metrics[k]) - o.metrics[k]) / np.maximum(np.abs(o.metrics[k]), 1e-300)))
                             for k in ("max_abs_e1", "rms_e1", "peak_abs_u"))
            B = int(np.shape(ref.amp)[0])
            ok = worst <= cfg["tol"]
            emit(record("check", "numpy-vectorised", controller, "float64", B, sim.n_steps, preset.esn.n, 1, float("nan"),
                        references=name, max_abs_state_error=worst, max_abs_state_error_per_component=err.max(axis=(0, 1)).tolist(),
                        max_rel_metric_error=metric_err, tol=cfg["tol"], passed=ok))
            log(f"  check {controller} {name}: max |x_jax − x_numpy| over {cfg['horizon']} s = {worst:.2e} "
                f"({'ok' if ok else 'FAIL'} ≤ {cfg['tol']:g}); metrics rel. err {metric_err:.1e}")


def worker_numpy(cfg, dtype):
    import numpy_ref as nr
    from anfc_jax.config import presets
    from common import record, time_calls
    preset = presets.get("default")
    sim = preset.sim
    kw = dict(h=sim.h, substeps=sim.substeps, ctd_substeps=sim.ctd_substeps, recovery=sim.recovery,
              gain_form=sim.gain_form, transient=sim.transient)
    import numpy as np
    dt = np.dtype(dtype).type
    runs, T = cfg["loop_runs"], cfg["loop_steps"]
    args = _numpy_inputs(preset, "anfc", runs, dtype)
    med, walls, cpu = time_calls(lambda: nr.run_loop(*args, T, dtype=dt, **kw), 2)
    emit(record("numpy", "numpy-loop", "anfc", dtype, runs, T, preset.esn.n, 1, med, repeats=walls, cpu_seconds=cpu))
    log(f"  numpy-loop anfc {dtype}: {runs} runs × {T} steps in {med:.2f} s = {runs * T / med:.3g} steps/s")
    T = cfg["steps"]
    for B in cfg["batches"]:
        args = _numpy_inputs(preset, "anfc", B, dtype)
        reps = 3 if B <= 256 else 2
        med, walls, cpu = time_calls(lambda: nr.run_vectorised(*args, T, dtype=dt, **kw), reps)
        emit(record("numpy", "numpy-vectorised", "anfc", dtype, B, T, preset.esn.n, 1, med, repeats=walls, cpu_seconds=cpu))
        log(f"  numpy-vectorised anfc {dtype} B={B} T={T}: {med:.2f} s = {B * T / med:.3g} steps/s")


def worker_original(cfg, dtype):
    """The same ANFC forward workload on the core as of ORIGINAL_COMMIT (from git), for the speed-up."""
    import importlib
    import tempfile
    jax = _setup(dtype)
    import jax.numpy as jnp
    from anfc_jax.config import presets
    from common import cast, jax_sync, record, sine_batch, time_calls
    tmp = tempfile.mkdtemp(prefix="anfc_orig_")
    arch = subprocess.run(["git", "-C", ROOT, "archive", cfg["commit"], "anfc_jax"], stdout=subprocess.PIPE, check=True).stdout
    subprocess.run(["tar", "-x", "-C", tmp], input=arch, check=True)
    os.rename(os.path.join(tmp, "anfc_jax"), os.path.join(tmp, "anfc_orig"))
    sys.path.insert(0, tmp)
    orig = importlib.import_module("anfc_orig.rollout")
    preset = presets.get("default")
    for B in cfg["batches"]:
        T = cfg["steps"]
        sim = preset.sim.replace(horizon=T * preset.sim.h, record=False)
        args = (cast(preset.params("anfc"), dtype), cast(preset.plant, dtype), cast(sine_batch(B, preset.ramp), dtype),
                cast(preset.spec, dtype), jnp.zeros((4,), dtype))
        fn = jax.jit(jax.vmap(orig.make_rollout("anfc", sim), in_axes=(None, None, 0, None, None)))
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        med, walls, cpu = time_calls(lambda: compiled(*args), _repeats(B, T), jax_sync)
        rec = record("original", "jax-original", "anfc", dtype, B, T, preset.esn.n, 1, med, compile_seconds=compile_s,
                     repeats=walls, cpu_seconds=cpu, commit=cfg["commit"])
        emit(rec)
        log(f"  original core ({cfg['commit']}) anfc {dtype} B={B} T={T}: {med:.3f} s, {rec['steps_per_second']:.3g} steps/s")


WORKERS = {"ops": worker_ops, "original": worker_original, "forward": worker_forward, "reservoir": worker_reservoir, "devices": worker_devices,
           "grad": worker_grad, "check": worker_check, "numpy": worker_numpy}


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
        elif section == "numpy":
            for dtype in c["dtypes"]:
                recs += _spawn("numpy", c, dtype)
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
        elif section == "ops":
            for dtype in c["dtypes"]:
                recs += _spawn("ops", c, dtype)
        elif section == "original":
            for dtype in c["dtypes"]:
                recs += _spawn("original", c, dtype)
    return env0, recs


# ------------------------------------------------------------------------------ report

def _find(recs, **kw):
    return [r for r in recs if all(r.get(k) == v for k, v in kw.items())]


def _fmt(v, spec=".3g"):
    return "—" if v is None or v != v else format(v, spec)


def summarise(recs):
    """Ratios and targets computed from the records."""
    s = {"ratios_jax_over_numpy": [], "targets": {}}
    for dtype in ("float64", "float32"):
        loop = _find(recs, section="numpy", impl="numpy-loop", dtype=dtype)
        for r in _find(recs, section="forward", controller="anfc", dtype=dtype):
            vec = _find(recs, section="numpy", impl="numpy-vectorised", dtype=dtype, batch=r["batch"])
            s["ratios_jax_over_numpy"].append({
                "dtype": dtype, "batch": r["batch"], "jax_steps_per_second": r["steps_per_second"],
                "over_numpy_loop": r["steps_per_second"] / loop[0]["steps_per_second"] if loop else None,
                "over_numpy_vectorised": r["steps_per_second"] / vec[0]["steps_per_second"] if vec else None})
    t = s["targets"]
    f = _find(recs, section="forward", controller="anfc", dtype="float32", batch=4096)
    d = [r for r in _find(recs, section="devices", batch=4096) if r.get("steps_per_second")]
    if f:
        t["anfc_f32_B4096_steps_per_second"] = {"target": 1e7, "value": f[0]["steps_per_second"], "devices": 1,
                                                 "hit": f[0]["steps_per_second"] >= 1e7}
    f64 = _find(recs, section="forward", controller="anfc", dtype="float64", batch=512)
    if f64:  # SPEC §7: "a vmapped float64 forward rollout ran ≈ 2.8e6 steps/s at batch 512": a floor to beat
        t["anfc_f64_B512_vs_spec_floor"] = {"target": 2.8e6, "value": f64[0]["steps_per_second"],
                                             "hit": f64[0]["steps_per_second"] >= 2.8e6}
    if d:
        best = max(d, key=lambda r: r["steps_per_second"])
        t["anfc_f32_B4096_steps_per_second_best_devices"] = {"target": 1e7, "value": best["steps_per_second"],
                                                              "devices": best["devices"], "hit": best["steps_per_second"] >= 1e7}
    for ratio in s["ratios_jax_over_numpy"]:
        if ratio["batch"] == 4096 and ratio["dtype"] == "float64":
            if ratio["over_numpy_loop"] is not None:
                t["over_numpy_loop_B4096_f64"] = {"target": 100, "value": ratio["over_numpy_loop"],
                                                  "hit": ratio["over_numpy_loop"] >= 100}
            if ratio["over_numpy_vectorised"] is not None:
                t["over_numpy_vectorised_B4096_f64"] = {"target": 5, "value": ratio["over_numpy_vectorised"],
                                                        "hit": ratio["over_numpy_vectorised"] >= 5}
    g = [r for r in _find(recs, section="grad", kind="value_and_grad", remat=True) if r.get("grad_over_forward")]
    if g:
        big = max(g, key=lambda r: r["steps"])
        t["grad_over_forward"] = {"target": 4.0, "value": big["grad_over_forward"], "steps": big["steps"],
                                  "batch": big["batch"], "remat": True, "hit": big["grad_over_forward"] <= 4.0}
        t["grad_peak_memory_bytes"] = {"target": 2 * 2 ** 30, "steps": big["steps"],
                                       "xla_bytes": big["memory_xla_grad"].get("total_bytes"),
                                       "rss_peak_bytes": big.get("rss_peak_bytes"),
                                       "hit": (big.get("rss_peak_bytes") or 0) <= 2 * 2 ** 30}
    s["speedup_over_original_core"] = []
    for r in _find(recs, section="original"):
        cur = _find(recs, section="forward", controller="anfc", dtype=r["dtype"], batch=r["batch"])
        if cur:
            s["speedup_over_original_core"].append({"dtype": r["dtype"], "batch": r["batch"], "original": r["steps_per_second"],
                                                    "current": cur[0]["steps_per_second"],
                                                    "speedup": cur[0]["steps_per_second"] / r["steps_per_second"]})
    c = _find(recs, section="check")
    if c:
        t["numpy_agreement"] = {"tol": c[0]["tol"], "value": max(r["max_abs_state_error"] for r in c),
                                "hit": all(r["passed"] for r in c)}
    return s


def table(env, recs, summary) -> str:
    L = [f"jax {env['jax']} / jaxlib {env['jaxlib']}, {env['platform']} '{env['device']}' ×{env['device_count']}, "
         f"{env['cpu_count']} cores ({env['cpu_model']}), XLA_FLAGS='{env['xla_flags']}', load avg {env['loadavg'][0]:.1f}, "
         f"commit {env.get('git_commit', '?')}" + (f" + uncommitted {', '.join(env['git_uncommitted_core'])}"
                                                  if env.get("git_uncommitted_core") else ""),
         ""]
    L.append("| section | impl | controller | dtype | B | T | N | dev | seconds | steps/s | compile s |")
    L.append("|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in recs:
        if "error" in r:
            L.append(f"| {r['section']} | ERROR: {r['error']} ({r.get('dtype')}) |")
        elif r.get("section") in ("forward", "numpy", "reservoir", "devices", "original"):
            L.append(f"| {r['section']} | {r['impl']} | {r['controller']} | {r['dtype']} | {r['batch']} | {r['steps']} | "
                     f"{r['reservoir_size']} | {r['devices']} | {_fmt(r['seconds'], '.3f')} | {_fmt(r['steps_per_second'])} | "
                     f"{_fmt(r.get('compile_seconds'), '.1f')} |")
    ratios = summary["ratios_jax_over_numpy"]
    if ratios:
        L += ["", "| dtype | B | JAX ANFC steps/s | JAX / NumPy loop | JAX / NumPy vectorised |", "|---|---:|---:|---:|---:|"]
        for q in ratios:
            L.append(f"| {q['dtype']} | {q['batch']} | {_fmt(q['jax_steps_per_second'])} | {_fmt(q['over_numpy_loop'], '.0f')} | "
                     f"{_fmt(q['over_numpy_vectorised'], '.1f')} |")
    ops = _find(recs, section="ops")
    if ops:
        L += ["", "| op (ns per element, 4096) | dtype | XLA:CPU | NumPy |", "|---|---|---:|---:|"]
        for r in ops:
            L.append(f"| {r['op']} | {r['dtype']} | {r['ns_per_element']:.2f} | {r['numpy_ns_per_element']:.2f} |")
    if summary.get("speedup_over_original_core"):
        L += ["", "| dtype | B | original core steps/s | current steps/s | speed-up |", "|---|---:|---:|---:|---:|"]
        for q in summary["speedup_over_original_core"]:
            L.append(f"| {q['dtype']} | {q['batch']} | {_fmt(q['original'])} | {_fmt(q['current'])} | {q['speedup']:.2f} |")
    g = _find(recs, section="grad")
    if g:
        L += ["", "| T | B | remat | forward s | value_and_grad s | ratio | XLA buffers MiB | peak RSS MiB |",
              "|---:|---:|---|---:|---:|---:|---:|---:|"]
        for r in _find(recs, section="grad", kind="value_and_grad"):
            fw = [q for q in _find(recs, section="grad", kind="forward", steps=r["steps"], remat=r["remat"])]
            xla = r["memory_xla_grad"].get("total_bytes")
            L.append(f"| {r['steps']} | {r['batch']} | {r['remat']} | {_fmt(fw[0]['seconds'] if fw else None, '.3f')} | "
                     f"{_fmt(r['seconds'], '.3f')} | {_fmt(r.get('grad_over_forward'), '.2f')} | "
                     f"{_fmt(xla / 2 ** 20 if xla else None, '.0f')} | "
                     f"{_fmt(r['rss_peak_bytes'] / 2 ** 20 if r.get('rss_peak_bytes') else None, '.0f')} |"
                     + (f" skipped: {r['skipped']}" if r.get("skipped") else ""))
    c = _find(recs, section="check")
    if c:
        L += ["", "| check | controller | references | B | T | max abs state error | tol | passed |", "|---|---|---|---:|---:|---:|---:|---|"]
        for r in c:
            L.append(f"| numpy vs jax | {r['controller']} | {r['references']} | {r['batch']} | {r['steps']} | "
                     f"{r['max_abs_state_error']:.2e} | {r['tol']:g} | {r['passed']} |")
    if summary["targets"]:
        L += ["", "| target | value | goal | hit |", "|---|---:|---:|---|"]
        for k, v in summary["targets"].items():
            val = v.get("value", v.get("rss_peak_bytes"))
            goal = v.get("target", v.get("tol"))
            L.append(f"| {k} | {_fmt(val)} | {_fmt(goal)} | {v['hit']} |")
    return "\n".join(L)


def update_readme(path):
    """Replace the text between the table markers of benchmarks/README.md by the table of ``path``."""
    with open(path) as fh:
        d = json.load(fh)
    readme = os.path.join(HERE, "README.md")
    with open(readme) as fh:
        text = fh.read()
    start, end = "<!-- table:start -->", "<!-- table:end -->"
    if start not in text or end not in text:
        raise SystemExit(f"{readme}: no {start} ... {end} markers")
    env = d["environment"]
    head = (f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(os.path.getmtime(path)))}, mode {env.get('mode')}, "
            f"{env.get('wall_seconds', 0):.0f} s, load average {env['loadavg'][0]:.1f} at start and "
            f"{env.get('loadavg_end', [float('nan')])[0]:.1f} at the end (from `{os.path.relpath(path, ROOT)}`).")
    new = text[:text.index(start) + len(start)] + "\n" + head + "\n\n" + d["table"] + "\n" + text[text.index(end):]
    tmp = readme + f".tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(new)
    os.replace(tmp, readme)
    log(f"updated {readme}")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a subset that finishes in under two minutes")
    ap.add_argument("--out", help="JSON file for the records")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    ap.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--dtype", default="float64", help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--update-readme", metavar="JSON", help="write the table of a results file into benchmarks/README.md")
    a = ap.parse_args(argv)
    if a.update_readme:
        return update_readme(a.update_readme)
    if a.worker:
        sys.path.insert(0, HERE)
        WORKERS[a.worker](json.loads(a.config), a.dtype)
        return 0
    if not a.out:
        ap.error("--out FILE.json is required")
    sys.path.insert(0, HERE)
    conf = QUICK if a.quick else FULL
    only = a.only or list(SECTIONS)
    t0 = time.time()
    env, recs = run_all(conf, only)
    env["loadavg_end"] = list(os.getloadavg())
    env["wall_seconds"] = time.time() - t0
    env["mode"] = "quick" if a.quick else "full"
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
