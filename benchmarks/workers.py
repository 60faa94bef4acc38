"""Benchmark workers: each runs in a fresh process (``run.py --worker SECTION``), imports jax
there (its own dtype, device count and peak-memory reading) and prints one ``RECORD {json}``
line per measurement on stdout; progress goes to stderr.
"""
from __future__ import annotations

import json
import sys
import time

def log(msg):
    print(msg, file=sys.stderr, flush=True)


def emit(rec):
    print("RECORD " + json.dumps(rec), flush=True)


def _setup(dtype):
    import jax
    jax.config.update("jax_enable_x64", dtype == "float64")
    return jax


LAWS = ("default", "printed")  # the preset's DSC law as users run it; the law numpy_ref implements


def law_params(preset, controller, law="default"):
    """``controller``'s params of ``preset`` under ``law``: "default" as the preset has them, "printed"
    through ``numpy_ref.implemented_law`` (the DSC law of SPEC §4 as printed, the work the NumPy
    baseline does; PID unchanged)."""
    p = preset.params(controller)
    if law == "default":
        return p
    if law != "printed":
        raise ValueError(f"law must be one of {LAWS}, got {law!r}")
    import numpy_ref
    return numpy_ref.implemented_law(p)


def _sim(preset, T, controller="anfc", law="default", **kw):
    """The preset's SimConfig over T steps narrowed to the structure of the preset's plant, of the
    sine workload (no chirp) and of ``controller``'s params under ``law`` (static m = 0.5; the
    printed law's static switches: the CTD feed-forward and every switch of ``params.SWITCHES`` off; None: m
    stays a parameter), as ``rollout()`` / ``batch_rollout()`` and the batch engine run it."""
    from anfc_jax.sim.rollout import narrow
    from common import sine_batch
    # model=: where the params are traced (controller None), the preset's model still decides the law's c_s and
    # backlash terms, as in the tuner
    return narrow(preset.sim.replace(horizon=T * preset.sim.h, record=False, **kw), preset.plant, sine_batch(1, preset.ramp),
                  law_params(preset, controller, law) if controller else None, model=preset.model)


def _forward_fn(controller, cfg):
    import jax
    from anfc_jax.sim.rollout import make_rollout
    sensor_axis = () if cfg.sensor.ideal else (0,)  # a sensor: each run its own noise seed
    return jax.jit(jax.vmap(make_rollout(controller, cfg), in_axes=(None, None, 0, None, None, *sensor_axis)))


def _forward_args(preset, controller, B, dtype, law="default"):
    """Inputs of the jitted rollout; the reference trimmed of its empty slots as rollout() and
    batch_rollout() do (the NumPy baseline gets the same trimmed reference)."""
    import jax.numpy as jnp
    from anfc_jax.sim.rollout import trim_reference
    from common import cast, sine_batch
    ref = trim_reference(sine_batch(B, preset.ramp))
    args = (cast(law_params(preset, controller, law), dtype), cast(preset.plant, dtype), cast(ref, dtype),
            cast(preset.spec, dtype), jnp.zeros((4,), dtype))
    if preset.sim.sensor.ideal:
        return args
    import numpy as np
    from anfc_jax.experiments.engine import run_sensors
    s = run_sensors(preset.sensor_params(), np.arange(B))  # noise seeds of runs 0..B-1 (as compare)
    return args + (cast(s, dtype),)


def _with_sensor(preset, name):
    """``preset`` (its plant, gains, funnel) with the [sensor] table of preset ``name`` (None: as it is)."""
    if not name:
        return preset
    from anfc_jax.config import presets
    return preset.replace(sensor=presets.get(name).sensor)


def _time_forward(preset, controller, B, T, dtype, repeats, section, n_res=None, devices=1, shard=None,
                  sensor_name=None, law="default"):
    import jax
    from anfc_jax.sim.params import SWITCHES
    from common import jax_sync, record, time_calls
    cfg = _sim(preset, T, controller, law)
    args = _forward_args(preset, controller, B, dtype, law)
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
                 compile_seconds=compile_s, repeats=walls, cpu_seconds=cpu, diverged=n_div,
                 sensor="ideal" if cfg.sensor.ideal else sensor_name, law=law,
                 law_structure={"ref_ff": cfg.ref_ff, **{name: getattr(cfg, name) for name in SWITCHES},
                                "ctd_m": cfg.ctd_m, "model_damping": cfg.model_damping,
                                "model_backlash": cfg.model_backlash})
    log(f"  {section} jax {controller} {dtype} B={B} T={T} N={rec['reservoir_size']} dev={devices} "
        f"sensor={rec['sensor']} law={law}: "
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
        p = _with_sensor(preset, run.get("sensor"))  # e.g. "realistic": the default plant, real sensors
        for controller in run["controllers"]:
            for B in run["batches"]:
                emit(_time_forward(p, controller, B, cfg["steps"], dtype, _repeats(B, cfg["steps"]), "forward",
                                   sensor_name=run.get("sensor"), law=run.get("law", "default")))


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
    sim = _sim(preset, T, None, remat=remat)  # m stays a (differentiated) parameter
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
    # numpy_ref implements the printed law whatever the switches say; its params say so too
    return (nr.to_numpy(law_params(preset, controller, "printed"), dt), nr.to_numpy(preset.plant, dt),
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
    narrowed = _sim(preset, 1)  # the structure the timed loops run
    paper = references.stack([references.paper_case(c, preset.ramp) for c in references.PAPER_CASES])
    cases = [("paper cases", paper)] + ([("8 random sines", sine_batch(8, preset.ramp, seed=1))] if cfg.get("random", True) else [])
    for name, ref in cases:
        for controller in ("anfc", "anc"):
            p = nr.implemented_law(preset.params(controller))  # the law numpy_ref implements (both sides)
            r = batch_rollout(controller, sim, p, preset.plant, ref, preset.spec, axes=(None, None, 0, None))
            # the NumPy loop with every term (independent of the narrowing), and narrowed as timed
            for numpy_loop, kw in (("generic", {}), ("narrowed", _numpy_structure(narrowed))):
                o = nr.simulate(nr.to_numpy(p), nr.to_numpy(preset.plant), nr.to_numpy(ref), nr.to_numpy(preset.spec),
                                sim.n_steps, h=sim.h, substeps=sim.substeps, ctd_substeps=sim.ctd_substeps,
                                funnel_on=controller == "anfc", recovery=sim.recovery, gain_form=sim.gain_form,
                                transient=sim.transient, record=True, **kw)
                xj = np.moveaxis(np.asarray(r.record.x), 1, 0)  # (T, B, 4)
                err = np.abs(xj - o.traj)
                err_final = float(np.max(np.abs(np.asarray(r.x_final) - o.x)))
                worst = max(float(err.max()), err_final)
                metric_err = max(float(np.max(np.abs(np.asarray(r.metrics[k]) - o.metrics[k])
                                              / np.maximum(np.abs(o.metrics[k]), 1e-300)))
                                 for k in ("max_abs_e1", "rms_e1", "peak_abs_u"))
                B = int(np.shape(ref.amp)[0])
                ok = worst <= cfg["tol"]
                emit(record("check", "numpy-vectorised", controller, "float64", B, sim.n_steps, preset.esn.n, 1,
                            float("nan"), references=name, numpy_loop=numpy_loop, max_abs_state_error=worst,
                            max_abs_state_error_per_component=err.max(axis=(0, 1)).tolist(),
                            max_rel_metric_error=metric_err, tol=cfg["tol"], passed=ok))
                log(f"  check {controller} {name} ({numpy_loop} NumPy loop): max |x_jax − x_numpy| over "
                    f"{cfg['horizon']} s = {worst:.2e} ({'ok' if ok else 'FAIL'} ≤ {cfg['tol']:g}); "
                    f"metrics rel. err {metric_err:.1e}")


def _numpy_structure(cfg):
    """The NumPy loop's keyword arguments for the structure of a narrowed SimConfig."""
    st = cfg.plant_structure
    return {"structure": (st.stribeck, st.backlash, st.disturbance, st.shaft_damping), "chirp": cfg.chirp,
            "ctd_m": cfg.ctd_m}


def worker_numpy(cfg, dtype):
    """The NumPy loops on the law numpy_ref implements (records ``law = "printed"``): the same work as
    the forward section's ``law = "printed"`` JAX records, checked against them by the check section."""
    import numpy_ref as nr
    from anfc_jax.config import presets
    from common import record, time_calls
    preset = presets.get("default")
    sim = _sim(preset, 1)  # the work the timed JAX loop does (narrowed structure), same arithmetic
    kw = dict(h=sim.h, substeps=sim.substeps, ctd_substeps=sim.ctd_substeps, recovery=sim.recovery,
              gain_form=sim.gain_form, transient=sim.transient, **_numpy_structure(sim))
    import numpy as np
    dt = np.dtype(dtype).type
    runs, T = cfg["loop_runs"], cfg["loop_steps"]
    args = _numpy_inputs(preset, "anfc", runs, dtype)
    med, walls, cpu = time_calls(lambda: nr.run_loop(*args, T, dtype=dt, **kw), 2)
    emit(record("numpy", "numpy-loop", "anfc", dtype, runs, T, preset.esn.n, 1, med, repeats=walls, cpu_seconds=cpu,
                law="printed"))
    log(f"  numpy-loop anfc {dtype}: {runs} runs × {T} steps in {med:.2f} s = {runs * T / med:.3g} steps/s")
    T = cfg["steps"]
    for B in cfg["batches"]:
        args = _numpy_inputs(preset, "anfc", B, dtype)
        reps = 3 if B <= 256 else 2
        med, walls, cpu = time_calls(lambda: nr.run_vectorised(*args, T, dtype=dt, **kw), reps)
        emit(record("numpy", "numpy-vectorised", "anfc", dtype, B, T, preset.esn.n, 1, med, repeats=walls, cpu_seconds=cpu,
                    law="printed"))
        log(f"  numpy-vectorised anfc {dtype} B={B} T={T}: {med:.2f} s = {B * T / med:.3g} steps/s")


def worker_original(cfg, dtype):
    """The same ANFC forward workload on the core as of ORIGINAL_COMMIT (from git), for the speed-up."""
    import importlib
    jax = _setup(dtype)
    import jax.numpy as jnp
    from anfc_jax.config import presets
    from common import cast, jax_sync, record, sine_batch, time_calls
    from common import extract_commit
    sys.path.insert(0, extract_commit(cfg["commit"]))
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


def worker_ops(cfg, dtype):
    from opcost import worker
    worker(cfg, dtype)


def worker_roofline(cfg, dtype):
    from roofline import worker
    worker(cfg, dtype)


WORKERS = {"ops": worker_ops, "original": worker_original, "forward": worker_forward, "reservoir": worker_reservoir, "devices": worker_devices,
           "grad": worker_grad, "check": worker_check, "numpy": worker_numpy, "roofline": worker_roofline}


# sections kept in their own modules (their workers import this one lazily)
from peer_control import worker_peer  # noqa: E402
from scale import worker_scale  # noqa: E402

WORKERS.update(peer=worker_peer, scale=worker_scale)
from workers_tuning import worker_grad_tuning  # noqa: E402 - the anfc-tune loss path (its own file)

WORKERS["grad_tuning"] = worker_grad_tuning
