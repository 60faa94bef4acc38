"""Benchmark worker ``grad_tuning``: the loss ``anfc-tune`` optimises, forward vs value_and_grad.

The objective is built the way ``anfc-tune`` builds it (``tuning.config.validate`` of a
``TuneConfig``, the engine's training objective around the "preset" start candidate, on the
first minibatch of its training stream): preset ``default``, controller ``anfc``, its default
parameter space, the CLI's segment/truncate defaults unless the config overrides them. (The
CLI's ``--init auto`` may start from a model-based start instead: other values, the same
program, gain form "derived" on this preset.) Timed are the one-program forms of the loss
anfc-tune optimises: ``problem._value`` (the forward of the loss) and ``problem._value_and_grad``
(one Adam step), with the protocol of ``common.time_calls``. (anfc-tune's ``Objective`` runs the
same loss in fixed-width shards, ``tuning/shards.py``; ``benchmarks/tune_devices.py`` times that.)
"""
from __future__ import annotations

import time

DEFAULTS = {"preset": "default", "controller": "anfc", "params": None, "segment": None, "truncate": None,
            "repeats": 3}


def build(T: int, B: int, dtype: str, preset: str = "default", controller: str = "anfc", params=None,
          segment=None, truncate=None):
    """(setup, Objective, u0, cases) of the anfc-tune job with horizon T·h and batch B (start
    point: the preset's parameters; cases: minibatch 0 of its training stream).
    params/segment/truncate None: the CLI defaults."""
    import jax.numpy as jnp
    from anfc_jax.config import presets
    from tuning import config
    from tuning.engine import Engine
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        raise ValueError(f"grad_tuning.T must be an integer >= 1 (samples), got {T!r}")
    h = presets.load(preset).sim.h
    kw = {k: v for k, v in (("segment", segment), ("truncate", truncate)) if v is not None}
    c = config.TuneConfig(preset=preset, controller=controller, params=params, horizon=T * h, batch=B,
                          dtype=dtype, init="start", val_n=1, val_horizon=T * h, **kw)
    s = config.validate(c)
    eng = Engine(s.preset, s.settings, log=lambda *_: None, progress=False)
    (name, params, gain_form), = eng.candidates()
    obj = eng.objective(params, gain_form, validation=False)
    return s, obj, jnp.asarray(s.space.encode(params), dtype), eng.train_batch(0)


TRANSCENDENTAL = ("exponential", "exponential-minus-one", "log", "log-plus-one", "tanh", "logistic", "sine",
                  "cosine", "power", "sqrt", "rsqrt", "cbrt", "erf", "atan2")
ARITHMETIC = ("add", "subtract", "multiply", "divide", "negate", "abs", "maximum", "minimum", "select", "compare",
              "and", "or", "not", "is-finite", "clamp", "sign", "floor", "remainder")


def loop_ops(compiled, batch: int) -> list:
    """Per while loop of the optimised HLO: elementwise operations per run and loop iteration
    (elements of each result / batch, through the fusions, producers XLA duplicated into several
    fusions counted each time), split into transcendental and arithmetic; [] if unreadable."""
    import math
    import re
    try:
        text = compiled.as_text()
    except Exception:  # noqa: BLE001 - a backend without HLO text
        return []
    comps, cur = {}, None
    for line in text.splitlines():
        m = None if line.startswith(" ") else re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m:
            cur = comps.setdefault(m.group(1), [])
        elif cur is not None and " = " in line:
            cur.append(line)

    kinds = {**{op: "transcendental" for op in TRANSCENDENTAL}, **{op: "arithmetic" for op in ARITHMETIC}}

    def count(name, acc):
        for line in comps.get(name, ()):
            m = re.search(r"= (\w+)\[([\d,]*)\]\S* ([\w\-]+)\(", line)
            if m and m.group(3) in kinds:
                acc[kinds[m.group(3)]] += math.prod(int(d) for d in m.group(2).split(",") if d) / batch
            if re.search(r" (fusion|call)\(", line):
                for callee in re.findall(r"(?:calls|to_apply)=%?([\w.\-]+)", line):
                    count(callee, acc)
        return acc

    out = []
    for lines in comps.values():
        for line in lines:
            if " while(" in line:
                body = re.search(r"body=%?([\w.\-]+)", line).group(1)
                acc = count(body, {"transcendental": 0.0, "arithmetic": 0.0})
                out.append({k: round(v, 1) for k, v in acc.items()})
    return out


def _compile(fn, st, u, args):
    t0 = time.perf_counter()
    compiled = fn.lower(st, u, *args).compile()
    return compiled, time.perf_counter() - t0


def _timed(compiled, u, args, repeats):
    """(median s, walls, CPU s, VmHWM bytes or None, VmRSS at the reset, last output) of calls
    after a warm-up; the peak-RSS mark is reset first, so the peak is that of running (not
    compiling) this program, on top of what the process already holds (the RSS at the reset)."""
    import gc
    from common import jax_sync, reset_peak_rss, rss_bytes, rss_hwm_bytes, time_calls
    gc.collect()
    ok = reset_peak_rss()
    base = rss_bytes()
    last = {}

    def call():
        last["out"] = compiled(u, *args)
        return last["out"]

    med, walls, cpu = time_calls(call, repeats, jax_sync)
    return med, walls, cpu, rss_hwm_bytes() if ok else None, base, last["out"]


def worker_grad_tuning(cfg, dtype):
    """One (T, B, segment, truncate) point: records kind="forward" and kind="value_and_grad"."""
    from workers import _setup, emit, log
    jax = _setup(dtype)
    import jax.numpy as jnp
    from common import memory_analysis, peak_rss_bytes, record
    from tuning import problem
    c = dict(DEFAULTS, **cfg)
    T, B = int(c["T"]), int(c["batch"])
    s, obj, u, cases = build(T, B, dtype, c["preset"], c["controller"], c["params"], c["segment"], c["truncate"])
    st, args = obj.static, obj._args(cases)
    rss0 = peak_rss_bytes()
    fwd, compile_f = _compile(problem._value, st, u, args)
    vg, compile_g = _compile(problem._value_and_grad, st, u, args)
    mem_f, mem_g = memory_analysis(fwd), memory_analysis(vg)
    rss_compiled = peak_rss_bytes()
    t_f, walls_f, cpu_f, hwm_f, base_f, (val_f, _) = _timed(fwd, u, args, c["repeats"])
    t_g, walls_g, cpu_g, hwm_g, base_g, ((val_g, parts), g) = _timed(vg, u, args, c["repeats"])
    common = dict(params=list(s.space.names), segment=st.segment, truncate=st.truncate, preset=c["preset"],
                  cli_defaults=all(c[k] is None for k in ("params", "segment", "truncate")),
                  loss=float(val_f), loss_from_grad=float(val_g), diverged_runs=float(parts["diverged_runs"]),
                  grad_norm=float(jnp.linalg.norm(g)), grad_finite=bool(jnp.all(jnp.isfinite(g))),
                  memory_xla_forward=mem_f, memory_xla_grad=mem_g, rss_before_bytes=rss0,
                  rss_peak_incl_compile_bytes=max(rss_compiled, peak_rss_bytes()),
                  rss_peak_method="VmHWM reset after compile (run only)" if hwm_g is not None else "none",
                  hlo_loop_ops_forward=loop_ops(fwd, B), hlo_loop_ops_grad=loop_ops(vg, B))
    head = ("grad_tuning", "jax", c["controller"], dtype, B, T, s.preset.esn.n, jax.device_count())
    emit(record(*head, t_f, kind="forward", repeats=walls_f, cpu_seconds=cpu_f, compile_seconds=compile_f,
                rss_peak_bytes=hwm_f, rss_at_reset_bytes=base_f, **common))
    emit(record(*head, t_g, kind="value_and_grad", repeats=walls_g, cpu_seconds=cpu_g, compile_seconds=compile_g,
                rss_peak_bytes=hwm_g, rss_at_reset_bytes=base_g, grad_over_forward=t_g / t_f, **common))
    xla = mem_g.get("total_bytes") or 0
    log(f"  grad_tuning T={T} B={B} segment={st.segment}: forward {t_f:.3f} s, value_and_grad {t_g:.3f} s "
        f"(×{t_g / t_f:.2f}); compile {compile_f:.1f} / {compile_g:.1f} s; XLA grad {xla / 2 ** 20:.0f} MiB, "
        f"peak RSS {(hwm_g or 0) / 2 ** 20:.0f} MiB (held before: {(base_g or 0) / 2 ** 20:.0f} MiB)")
