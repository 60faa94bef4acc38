"""benchmarks/: the python-control peer is the project's PID loop, the scale sweep's CPU path,
the saturation point and the summary targets of issue 10 (targets 4, 6, 7)."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import peer_control  # noqa: E402
from report import summarise  # noqa: E402
from scale import saturation  # noqa: E402

RUN = os.path.join(ROOT, "benchmarks", "run.py")


def _worker(section, dtype, cfg, env):
    """The RECORD lines of one benchmark worker (a process of its own: it sets its dtype before JAX
    starts), with the session's compilation cache (``subprocess_env``): the three scale workers below
    run the same float32 batch-16 program, compiled once."""
    out = subprocess.run([sys.executable, RUN, "--worker", section, "--dtype", dtype, "--config", json.dumps(cfg)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    return [json.loads(line[7:]) for line in out.stdout.splitlines() if line.startswith("RECORD ")]


def test_agree_digits_by_hand():
    assert peer_control.agree_digits(0.121925, 0.1219230)  # |Δ| = 2e-6 ≤ 5e-5 (half a unit of the 4th digit)
    assert not peer_control.agree_digits(0.1220, 0.1219)  # |Δ| = 1e-4
    assert peer_control.agree_digits(1234.4, 1234.0) and not peer_control.agree_digits(1235.0, 1234.0)


@pytest.mark.slow
def test_python_control_pid_is_the_projects_pid(subprocess_env):
    """The peer worker on 0.5 s of paper case 1 (max|e1| over t ≥ 0.25 s).

    Both loops are float64 with the same arithmetic (numpy_ref's plant formula, RK4 with the
    preset's substeps, the same PID and clamping anti-windup); they differ only by the ulp-level
    differences of libm and XLA's tanh/exp, which a stable loop does not amplify over 500
    samples (≈ 1e-16 rad measured, 4e-15 rad over 20 s). 1e-9 rad is the bound the NumPy
    reference is held to (test_benchmarks.py); a 0.1 % change of kd moves max|e1| by ≫ 1e-9
    (checked below), so a loop that differs in any term fails.
    """
    pytest.importorskip("control")
    [rec] = _worker("peer", "float64", {"horizon": 0.5, "transient": 0.25, "jax_batches": [], "jax_steps": 100},
                    subprocess_env)
    assert (rec["section"], rec["impl"], rec["controller"], rec["dtype"], rec["batch"], rec["steps"]) == \
        ("peer", "python-control", "pid", "float64", 1, 500)
    assert rec["steps_per_second"] == pytest.approx(500 / rec["seconds"], rel=1e-12)
    e1 = rec["max_abs_e1_after"]
    assert 1e-3 < e1["anfc_jax"] < 1.0  # a real tracking error, not a trivially equal zero
    assert abs(e1["python_control"] - e1["anfc_jax"]) <= 1e-9
    assert rec["max_abs_x1_difference"] <= 1e-9
    assert e1["agree_4_digits"] is True

    from anfc_jax.config import presets
    from anfc_jax.sim import references
    pre = presets.get("default")
    pid = peer_control.paper_pid(pre.pid)
    ref = references.paper_case("case1", pre.ramp)
    t, x1, _, xd, _ = peer_control.run_case(pre.plant, pid._replace(kd=pid.kd * 1.001), ref, pre.sim.h, pre.sim.substeps, 500)
    assert abs(float(np.max(np.abs(x1 - xd)[t >= 0.25])) - e1["python_control"]) > 1e-6


def test_peer_refuses_a_pid_with_feed_forward():
    pytest.importorskip("control")
    from anfc_jax.config import presets
    pre = presets.get("default")  # its PID has the rigid-body feed-forward kv, ka
    with pytest.raises(ValueError, match="pid.kv, pid.ka and pid.tau_d must be 0"):
        peer_control.pid_system(pre.plant, pre.pid, pre.sim.h, pre.sim.substeps)


def _rec(B, sps, platform="cpu", **kw):
    return {"section": "scale", "impl": "jax", "controller": "anfc", "dtype": "float32", "batch": B, "steps": 1000,
            "seconds": B * 1000 / sps if sps else None, "steps_per_second": sps, "platform": platform,
            "device": platform, "cap": "c", **kw}


def test_saturation_point_on_synthetic_records():
    sps = [1.0e6, 2.0e6, 4.0e6, 7.5e6, 8.0e6, 8.2e6, 6.0e6]  # best 8.2e6 at B = 512; 0.9·8.2e6 = 7.38e6
    recs = [_rec(2 ** k, v) for k, v in zip(range(4, 11), sps)]
    recs.append(_rec(2048, None, skipped="x", stopped="B=2^11: XLA buffers"))
    s = saturation(recs)
    assert (s["saturation_batch"], s["max_batch"], s["max_steps_per_second"]) == (128, 512, 8.2e6)
    assert s["largest_batch"] == 1024 and s["stopped"] == "B=2^11: XLA buffers"
    assert s["target_applicable"] is False and s["hit"] is None
    # within 50 %: 0.5·8.2e6 = 4.1e6, first reached at B = 128 (4e6 at B = 64 is below)
    assert saturation(recs, within=0.5)["saturation_batch"] == 128
    assert saturation(recs, within=0.52)["saturation_batch"] == 64  # 0.48·8.2e6 = 3.94e6 <= 4e6
    gpu = [_rec(2 ** k, v, platform="gpu") for k, v in zip(range(10, 14), [2e8, 6e8, 1.05e9, 1.1e9])]
    g = saturation(gpu)
    assert (g["saturation_batch"], g["target_applicable"], g["hit"]) == (4096, True, True)
    assert saturation([_rec(16, 5e8, platform="gpu")])["hit"] is False
    assert saturation([{"section": "forward", "batch": 1, "steps_per_second": 1.0}]) is None


def test_summary_compile_time_and_pid_ratio():
    fwd = lambda dt, c: {"section": "forward", "impl": "jax", "controller": "anfc", "dtype": dt, "batch": 4096,
                         "steps": 1000, "seconds": 1.0, "steps_per_second": 4.096e6, "compile_seconds": c}
    peer = [{"section": "peer", "impl": "python-control", "controller": "pid", "dtype": "float64", "batch": 1,
             "steps": 2000, "seconds": 0.125, "steps_per_second": 1.6e4, "transient": 2.0,
             "max_abs_e1_after": {"python_control": 0.12, "anfc_jax": 0.12, "agree_4_digits": True}},
            {"section": "peer", "impl": "jax", "controller": "pid", "dtype": "float64", "batch": 4096,
             "steps": 2000, "seconds": 2.048, "steps_per_second": 4e6}]
    s = summarise([fwd("float32", 1.7), fwd("float64", 2.5)] + peer)
    c = s["targets"]["compile_seconds_rollout"]
    assert (c["value"], c["by_dtype"], c["target"], c["hit"]) == (2.5, {"float32": 1.7, "float64": 2.5}, 10.0, True)
    assert s["pid_jax_batched_over_python_control"]["value"] == pytest.approx(250.0)
    assert summarise([fwd("float64", 12.0)])["targets"]["compile_seconds_rollout"]["hit"] is False
    assert "scale_saturation" not in s


def test_summary_targets_over_numpy_are_the_same_work():
    """The f64 over NumPy targets come from the JAX records on the printed law (the law numpy_ref
    implements); the default law's ratio is reported beside them without a target, and the other
    targets (here the f32 throughput) read the default law's records."""
    rec = lambda dt, law, sps, **kw: {"section": "forward", "impl": "jax", "controller": "anfc", "dtype": dt, "batch": 4096,
                                      "steps": 1000, "seconds": 1.0, "steps_per_second": sps, "law": law, **kw}
    numpy = [{"section": "numpy", "impl": "numpy-vectorised", "controller": "anfc", "dtype": "float64", "batch": 4096,
              "steps": 100, "seconds": 1.0, "steps_per_second": 1e6, "law": "printed"},
             {"section": "numpy", "impl": "numpy-loop", "controller": "anfc", "dtype": "float64", "batch": 1,
              "steps": 200, "seconds": 1.0, "steps_per_second": 4e3}]  # no law field: an older NumPy record
    s = summarise([rec("float64", "default", 4e6), rec("float64", "printed", 6e6), rec("float32", "default", 8e6),
                   rec("float32", "printed", 9e6)] + numpy)
    t = s["targets"]
    same = t["over_numpy_vectorised_B4096_f64_same_work"]
    assert (same["value"], same["law"], same["hit"]) == (6.0, "printed", True)
    assert t["over_numpy_loop_B4096_f64_same_work"]["value"] == pytest.approx(1500.0)
    full = t["default_law_over_numpy_vectorised_B4096_f64"]
    assert (full["value"], full["target"], full["hit"]) == (4.0, None, None)
    assert "over_numpy_vectorised_B4096_f64" not in t
    assert t["anfc_f32_B4096_steps_per_second"]["value"] == 8e6
    assert {(q["law"], q["same_work"]) for q in s["ratios_jax_over_numpy"] if q["dtype"] == "float64"} == \
        {("default", False), ("printed", True)}
    # records written before the law field: JAX ones ran the default law (no same-work target)
    old = summarise([{k: v for k, v in rec("float64", "default", 4e6).items() if k != "law"}] + numpy)["targets"]
    assert "over_numpy_vectorised_B4096_f64_same_work" not in old and "default_law_over_numpy_vectorised_B4096_f64" in old


def test_sine_batch_equals_the_per_run_references():
    """The benchmark workload built with array operations is the per-run constructor's, stacked."""
    from common import sine_batch
    from anfc_jax.sim import references
    rng = np.random.default_rng(0)
    amps, periods = rng.uniform(5.0, 9.0, 37), rng.uniform(3.0, 6.0, 37)
    a = references.stack([references.sine(float(x), float(P), ramp=1.0) for x, P in zip(amps, periods)])
    b = sine_batch(37, 1.0)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_scale_worker_on_cpu_sweeps_to_its_cap(subprocess_env):
    cfg = {"dtype": "float32", "steps": 50, "log2_min": 4, "log2_max_gpu": 20, "log2_max_cpu": 5,
           "point_budget_s": 60.0, "total_budget_s": 120.0, "mem_fraction": 0.5}
    recs = _worker("scale", "float32", cfg, subprocess_env)
    assert [r["batch"] for r in recs] == [16, 32]
    for r in recs:
        assert (r["platform"], r["dtype"], r["steps"]) == ("cpu", "float32", 50)
        assert "capped at 2^5" in r["cap"] and "stopped" not in r
        assert r["steps_per_second"] == pytest.approx(r["batch"] * 50 / r["seconds"], rel=1e-12)


@pytest.mark.slow
def test_scale_worker_stops_on_its_budgets(subprocess_env):
    base = {"dtype": "float32", "steps": 50, "log2_min": 4, "log2_max_gpu": 20, "log2_max_cpu": 6,
            "point_budget_s": 60.0, "total_budget_s": 120.0, "mem_fraction": 0.5}
    [mem] = _worker("scale", "float32", dict(base, mem_fraction=1e-12), subprocess_env)
    assert mem["steps_per_second"] is None and "XLA buffers" in mem["stopped"] and mem["batch"] == 16
    [slow] = _worker("scale", "float32", dict(base, point_budget_s=1e-3), subprocess_env)  # loading alone exceeds it
    assert slow["batch"] == 16 and slow["steps_per_second"] > 0 and "> point budget" in slow["stopped"]


@pytest.mark.slow
def test_device_gpu_without_a_gpu_exits_2_and_writes_nothing(tmp_path):
    import jax

    if any(d.platform == "gpu" for d in jax.devices()):  # the test process sees the host's devices too
        pytest.skip("this host has a GPU")
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, RUN, "--device", "gpu", "--only", "scale", "--out", str(out)],
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and not out.exists()
    assert len(r.stderr.strip().splitlines()) == 1 and "--device gpu: JAX sees no GPU" in r.stderr
