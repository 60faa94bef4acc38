"""Benchmark report: ratios and targets from the records (``summarise``), the Markdown table
(``table``) and the table block of benchmarks/README.md (``update_readme``).
"""
from __future__ import annotations

import json
import os
import time

from workers import log

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def _find(recs, **kw):
    return [r for r in recs if all(r.get(k) == v for k, v in kw.items())]


def _fmt(v, spec=".3g"):
    return "—" if v is None or v != v else format(v, spec)


def _ideal(recs):
    """Records of the ideal sensor (records written before the sensor field count as ideal)."""
    return [r for r in recs if r.get("sensor", "ideal") == "ideal"]


def _law(r):
    """The DSC law a record ran: "default" (the preset's, as users run it) or "printed" (the law
    numpy_ref implements, ``numpy_ref.implemented_law``); records written before the field: the
    JAX ones ran the default law, the NumPy ones the printed law (all numpy_ref implements)."""
    return r.get("law", "printed" if r.get("section") == "numpy" else "default")


def summarise(recs):
    """Ratios and targets computed from the records.

    JAX over NumPy is the same work only where the JAX record ran the printed law (``law`` =
    "printed", the law numpy_ref implements): the targets over NumPy are taken from those records
    (``same_work``); the default law's ratio is reported beside them, without a target. Every other
    target reads the default law's forward records (what users run)."""
    s = {"ratios_jax_over_numpy": [], "targets": {}}
    real = [r for r in _find(recs, section="forward", controller="anfc", dtype="float32", batch=4096)
            if r.get("sensor", "ideal") != "ideal" and _law(r) == "default"]
    recs = _ideal(recs)
    printed = [r for r in recs if r.get("section") == "forward" and _law(r) == "printed"]
    recs = [r for r in recs if r.get("section") != "forward" or _law(r) == "default"]
    for dtype in ("float64", "float32"):
        loop = _find(recs, section="numpy", impl="numpy-loop", dtype=dtype)
        for r in _find(recs + printed, section="forward", controller="anfc", dtype=dtype):
            vec = _find(recs, section="numpy", impl="numpy-vectorised", dtype=dtype, batch=r["batch"])
            s["ratios_jax_over_numpy"].append({
                "dtype": dtype, "batch": r["batch"], "law": _law(r), "same_work": _law(r) == "printed",
                "jax_steps_per_second": r["steps_per_second"],
                "numpy_vectorised_steps_per_second": vec[0]["steps_per_second"] if vec else None,
                "over_numpy_loop": r["steps_per_second"] / loop[0]["steps_per_second"] if loop else None,
                "over_numpy_vectorised": r["steps_per_second"] / vec[0]["steps_per_second"] if vec else None})
    t = s["targets"]
    f = _find(recs, section="forward", controller="anfc", dtype="float32", batch=4096)
    d = [r for r in _find(recs, section="devices", batch=4096) if r.get("steps_per_second")]
    if f:
        t["anfc_f32_B4096_steps_per_second"] = {"target": 1.2e7, "value": f[0]["steps_per_second"], "devices": 1,
                                                 "hit": f[0]["steps_per_second"] >= 1.2e7}
    if real:
        t["anfc_f32_B4096_realistic_sensor_steps_per_second"] = {
            "target": 1.1e7, "value": real[0]["steps_per_second"], "devices": 1, "sensor": real[0]["sensor"],
            "hit": real[0]["steps_per_second"] >= 1.1e7}
    f64 = _find(recs, section="forward", controller="anfc", dtype="float64", batch=512)
    if f64:  # SPEC §7: "a vmapped float64 forward rollout ran ≈ 2.8e6 steps/s at batch 512": a floor to beat
        t["anfc_f64_B512_vs_spec_floor"] = {"target": 2.8e6, "value": f64[0]["steps_per_second"],
                                             "hit": f64[0]["steps_per_second"] >= 2.8e6}
    if d:
        best = max(d, key=lambda r: r["steps_per_second"])
        t["anfc_f32_B4096_steps_per_second_best_devices"] = {"target": 1e7, "value": best["steps_per_second"],
                                                              "devices": best["devices"], "hit": best["steps_per_second"] >= 1e7}
    for ratio in s["ratios_jax_over_numpy"]:
        if ratio["batch"] != 4096 or ratio["dtype"] != "float64":
            continue
        at = {"law": ratio["law"], "jax_steps_per_second": ratio["jax_steps_per_second"],
              "numpy_vectorised_steps_per_second": ratio["numpy_vectorised_steps_per_second"]}
        if ratio["same_work"]:  # the targets: JAX and NumPy on the same (printed) law
            if ratio["over_numpy_loop"] is not None:
                t["over_numpy_loop_B4096_f64_same_work"] = {"target": 100, "value": ratio["over_numpy_loop"], **at,
                                                            "hit": ratio["over_numpy_loop"] >= 100}
            if ratio["over_numpy_vectorised"] is not None:
                t["over_numpy_vectorised_B4096_f64_same_work"] = {"target": 5, "value": ratio["over_numpy_vectorised"],
                                                                  **at, "hit": ratio["over_numpy_vectorised"] >= 5}
        elif ratio["over_numpy_vectorised"] is not None:  # the default law (more work than NumPy's): no target
            t["default_law_over_numpy_vectorised_B4096_f64"] = {"target": None, "value": ratio["over_numpy_vectorised"],
                                                                 **at, "hit": None}
    g = [r for r in _find(recs, section="grad", kind="value_and_grad", remat=True) if r.get("grad_over_forward")]
    if g:
        big = max(g, key=lambda r: r["steps"])
        t["grad_over_forward_rollout"] = {"target": 4.0, "value": big["grad_over_forward"], "steps": big["steps"],
                                          "batch": big["batch"], "remat": True, "hit": big["grad_over_forward"] <= 4.0}
        t["grad_peak_memory_bytes_rollout"] = {"target": 2 * 2 ** 30, "steps": big["steps"],
                                               "xla_bytes": big["memory_xla_grad"].get("total_bytes"),
                                               "rss_peak_bytes": big.get("rss_peak_bytes"),
                                               "hit": (big.get("rss_peak_bytes") or 0) <= 2 * 2 ** 30}
    t.update(_tuning_grad_targets(recs))
    s["speedup_over_original_core"] = []
    for r in _find(recs, section="original"):
        cur = _find(recs, section="forward", controller="anfc", dtype=r["dtype"], batch=r["batch"])
        if cur:
            s["speedup_over_original_core"].append({"dtype": r["dtype"], "batch": r["batch"], "original": r["steps_per_second"],
                                                    "current": cur[0]["steps_per_second"],
                                                    "speedup": cur[0]["steps_per_second"] / r["steps_per_second"]})
    s["roofline"] = _roofline_summary(recs)
    c = _find(recs, section="check")
    if c:
        t["numpy_agreement"] = {"tol": c[0]["tol"], "value": max(r["max_abs_state_error"] for r in c),
                                "hit": all(r["passed"] for r in c)}
    summarise_peer_scale_compile(recs, s)
    return s


def _roofline_summary(recs):
    """Per (controller, dtype): ops per step and sample (jaxpr, optimised HLO), the one-core bound,
    and the fraction of it (and of two cores') the loop reaches, in the roofline's own timing and
    in the forward section's at the same B where that ran."""
    out = []
    for r in (r for r in _find(recs, section="roofline") if "error" not in r):
        fw = [q for q in _find(recs, section="forward", controller=r["controller"], dtype=r["dtype"], batch=r["batch"])
              if q.get("steps_per_second")]
        e = {"controller": r["controller"], "dtype": r["dtype"], "batch": r["batch"], "steps_per_second": r["steps_per_second"],
             "cores_used": r["cores_used"], "forward_steps_per_second": fw[0]["steps_per_second"] if fw else None}
        for src in ("jaxpr", "hlo"):
            f = r[src]
            e[src] = {**f["totals"],
                      "bound_ns_per_step": f["bound_ns_per_step"], "bound_steps_per_second_1core": f["bound_steps_per_second_1core"],
                      "fraction_of_1core_bound": f["fraction_of_1core_bound"], "fraction_of_2core_bound": f["fraction_of_2core_bound"],
                      "fraction_of_bound_at_cores_used": f["fraction_of_bound_at_cores_used"],
                      "forward_fraction_of_1core_bound": fw[0]["steps_per_second"] * f["bound_ns_per_step"] / 1e9 if fw else None}
        out.append(e)
    return out


def _roofline_table(recs, summary) -> list:
    """Lines of the roofline table and the op costs it used (none without roofline records)."""
    L = []
    if not summary.get("roofline"):
        return L
    L += ["", "| roofline | dtype | count | transcendental | arithmetic | movement | ns/step (1 core) | bound steps/s, 1 core | "
          "2 cores | loop steps/s (cores used) | of 1-core bound | of 2-core bound | at the cores used |",
          "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for q in summary["roofline"]:
        for src in ("jaxpr", "hlo"):
            f = q[src]
            L.append(f"| {q['controller']} B={q['batch']} | {q['dtype']} | {src} | {f['transcendental']:.0f} | {f['arithmetic']:.0f} | "
                     f"{f['other']:.0f} | {f['bound_ns_per_step']:.0f} | {_fmt(f['bound_steps_per_second_1core'])} | "
                     f"{_fmt(2 * f['bound_steps_per_second_1core'])} | {_fmt(q['steps_per_second'])} ({q['cores_used']:.2f}) | "
                     f"{f['fraction_of_1core_bound']:.2f} | {f['fraction_of_2core_bound']:.2f} | "
                     f"{f['fraction_of_bound_at_cores_used']:.2f} |")
    for r in {r["dtype"]: r for r in _find(recs, section="roofline") if "error" not in r}.values():
        L.append(f"\nCosts used ({r['dtype']}, ns per element, one core): "
                 + ", ".join(f"{k} {v:.3f}" for k, v in r["ns_per_element"].items()))
    return L


def _tuning_grad_targets(recs) -> dict:
    """Targets of the loss anfc-tune optimises (section grad_tuning, the CLI's default job, the
    largest T then B): value_and_grad over forward, its run-time peak memory, its compile time."""
    g = [r for r in _find(recs, section="grad_tuning", kind="value_and_grad", cli_defaults=True)
         if r.get("grad_over_forward")]
    if not g:
        return {}
    big = max(g, key=lambda r: (r["steps"], r["batch"]))
    at = {"steps": big["steps"], "batch": big["batch"], "dtype": big["dtype"], "segment": big["segment"]}
    fw = _find(recs, section="grad_tuning", kind="forward", cli_defaults=True, steps=big["steps"], batch=big["batch"])
    rss = big.get("rss_peak_bytes")
    return {
        "grad_over_forward": {"target": 4.0, "value": big["grad_over_forward"], **at,
                              "path": "tuning.problem._value_and_grad / _value", "hit": big["grad_over_forward"] <= 4.0},
        "grad_peak_memory_bytes": {"target": 2 * 2 ** 30, "value": rss, **at, "rss_peak_bytes": rss,
                                   "rss_at_reset_bytes": big.get("rss_at_reset_bytes"),
                                   "xla_bytes": big["memory_xla_grad"].get("total_bytes"),
                                   "hit": rss is not None and rss <= 2 * 2 ** 30},
        "compile_seconds_tuning_grad": {"target": None, "value": big["compile_seconds"], **at,
                                        "forward_compile_seconds": fw[0]["compile_seconds"] if fw else None,
                                        "hit": None},
    }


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
            sensor = "" if r.get("sensor", "ideal") == "ideal" else f" ({r['sensor']} sensor)"
            sensor += " (printed law)" if r.get("law") == "printed" else ""
            L.append(f"| {r['section']} | {r['impl']} | {r['controller']}{sensor} | {r['dtype']} | {r['batch']} | {r['steps']} | "
                     f"{r['reservoir_size']} | {r['devices']} | {_fmt(r['seconds'], '.3f')} | {_fmt(r['steps_per_second'])} | "
                     f"{_fmt(r.get('compile_seconds'), '.1f')} |")
    ratios = summary["ratios_jax_over_numpy"]
    if ratios:
        L += ["", "| dtype | B | JAX law | JAX ANFC steps/s | JAX / NumPy loop | JAX / NumPy vectorised |",
              "|---|---:|---|---:|---:|---:|"]
        for q in ratios:
            law = q.get("law", "default")
            law = "printed (same work as NumPy)" if law == "printed" else law + " (more work than NumPy)"
            L.append(f"| {q['dtype']} | {q['batch']} | {law} | {_fmt(q['jax_steps_per_second'])} | "
                     f"{_fmt(q['over_numpy_loop'], '.0f')} | {_fmt(q['over_numpy_vectorised'], '.1f')} |")
    ops = _find(recs, section="ops")
    if ops:
        L += ["", "| op (ns per element, 4096) | dtype | XLA:CPU | XLA:CPU one core, throughput | NumPy |", "|---|---|---:|---:|---:|"]
        for r in ops:
            L.append(f"| {r['op']} | {r['dtype']} | {r['ns_per_element']:.2f} | {_fmt(r.get('core_ns_per_element'), '.3f')} | "
                     f"{r['numpy_ns_per_element']:.2f} |")
    L += _roofline_table(recs, summary)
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
    gt = _find(recs, section="grad_tuning", kind="value_and_grad")
    if gt:
        L += ["", "| anfc-tune loss: T | B | dtype | segment | forward s | value_and_grad s | ratio | compile s (fwd / grad) "
              "| XLA buffers MiB (grad) | peak RSS MiB (held before) |", "|---:|---:|---|---:|---:|---:|---:|---|---:|---:|"]
        mib = lambda b: _fmt(b / 2 ** 20 if b else None, ".0f")  # noqa: E731
        for r in gt:
            fw = _find(recs, section="grad_tuning", kind="forward", steps=r["steps"], batch=r["batch"], segment=r["segment"])
            fw = fw[0] if fw else {}
            L.append(f"| {r['steps']} | {r['batch']} | {r['dtype']} | {r['segment']} | {_fmt(fw.get('seconds'), '.3f')} | "
                     f"{_fmt(r['seconds'], '.3f')} | {_fmt(r.get('grad_over_forward'), '.2f')} | "
                     f"{_fmt(fw.get('compile_seconds'), '.1f')} / {_fmt(r['compile_seconds'], '.1f')} | "
                     f"{mib(r['memory_xla_grad'].get('total_bytes'))} | {mib(r.get('rss_peak_bytes'))} "
                     f"({mib(r.get('rss_at_reset_bytes'))}) |")
    c = _find(recs, section="check")
    if c:
        L += ["", "| check | NumPy loop | controller | references | B | T | max abs state error | tol | passed |",
              "|---|---|---|---|---:|---:|---:|---:|---|"]
        for r in c:
            L.append(f"| numpy vs jax | {r.get('numpy_loop', 'generic')} | {r['controller']} | {r['references']} | {r['batch']} | {r['steps']} | "
                     f"{r['max_abs_state_error']:.2e} | {r['tol']:g} | {r['passed']} |")
    L += table_peer_scale(recs, summary)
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


# ------------------------------------------------------------------ peer, scale, compile time

def summarise_peer_scale_compile(recs, s):
    """Add to summary ``s``: compile_seconds_rollout (target < 10 s), pid_jax_batched_over_python_control
    and scale_saturation (its 1e9 steps/s target counted only on a GPU)."""
    from scale import saturation
    t = s["targets"]
    comp = {}
    for dt in ("float32", "float64"):
        fw = _find(recs, section="forward", impl="jax", controller="anfc", dtype=dt, batch=4096)
        if fw and fw[0].get("compile_seconds") is not None:
            comp[dt] = fw[0]["compile_seconds"]
    if comp:
        val = comp.get("float64", comp.get("float32"))
        t["compile_seconds_rollout"] = {"target": 10.0, "value": val, "dtype": "float64" if "float64" in comp else "float32",
                                        "batch": 4096, "by_dtype": comp, "hit": val < 10.0}
    peer = _find(recs, section="peer", impl="python-control")
    jx = [r for r in _find(recs, section="peer", impl="jax", batch=4096) if r.get("steps_per_second")]
    if peer and peer[0].get("steps_per_second"):
        p = peer[0]
        s["python_control_pid"] = {"steps_per_second": p["steps_per_second"], "steps": p["steps"],
                                   "max_abs_e1_after": p["max_abs_e1_after"], "transient": p["transient"]}
        if jx:
            s["pid_jax_batched_over_python_control"] = {
                "value": jx[0]["steps_per_second"] / p["steps_per_second"], "batch": 4096, "dtype": "float64",
                "jax_steps_per_second": jx[0]["steps_per_second"], "python_control_steps_per_second": p["steps_per_second"]}
    sat = saturation(recs)
    if sat:
        s["scale_saturation"] = sat
        if sat["target_applicable"]:
            t["scale_anfc_f32_max_steps_per_second"] = {"target": sat["target"], "value": sat["max_steps_per_second"],
                                                        "batch": sat["max_batch"], "hit": sat["hit"]}


def table_peer_scale(recs, summary) -> list:
    """Markdown lines of the peer and scale sections (empty where neither ran)."""
    L = []
    peer = _find(recs, section="peer")
    if peer:
        L += ["", "| peer | impl | dtype | B | T | seconds | steps/s | compile s | case-1 max\\|e1\\| after transient, rad |",
              "|---|---|---|---:|---:|---:|---:|---:|---|"]
        for r in peer:
            e = r.get("max_abs_e1_after")
            cell = (f"{e['python_control']:.6g} (anfc-jax PID {e['anfc_jax']:.6g}, agree to 4 digits: {e['agree_4_digits']})"
                    if e else "")
            L.append(f"| pid | {r['impl']} | {r['dtype']} | {r['batch']} | {r['steps']} | {_fmt(r['seconds'], '.3f')} | "
                     f"{_fmt(r['steps_per_second'])} | {_fmt(r.get('compile_seconds'), '.1f')} | {cell} |")
        q = summary.get("pid_jax_batched_over_python_control")
        if q:
            L += ["", f"JAX batched PID (B = 4096, float64) over python-control: **{q['value']:.3g}×** "
                      f"({q['jax_steps_per_second']:.3g} / {q['python_control_steps_per_second']:.3g} steps/s)."]
    sc = _find(recs, section="scale")
    if sc:
        L += ["", "| scale B | T | seconds | steps/s | compile s | XLA MiB | note |", "|---:|---:|---:|---:|---:|---:|---|"]
        for r in sc:
            xb = r.get("xla_bytes")
            L.append(f"| 2^{r['log2_batch']} = {r['batch']} | {r['steps']} | {_fmt(r['seconds'], '.3f')} | "
                     f"{_fmt(r['steps_per_second'])} | {_fmt(r.get('compile_seconds'), '.1f')} | "
                     f"{_fmt(xb / 2 ** 20 if xb else None, '.1f')} | {r.get('stopped') or ''} |")
        q = summary.get("scale_saturation")
        if q:
            goal = (f"target {q['target']:.0e} steps/s: {'hit' if q['hit'] else 'missed'}" if q["target_applicable"]
                    else f"the {q['target']:.0e} steps/s target applies on a GPU only")
            L += ["", f"Saturation ({q['platform']} '{q['device']}', {q['dtype']}, T = {q['steps']}): B = {q['saturation_batch']} "
                      f"is within {q['within']:.0%} of the sweep's best {q['max_steps_per_second']:.3g} steps/s "
                      f"(at B = {q['max_batch']}); {q['cap']}; {goal}."]
    return L
