"""The grad_tuning benchmark worker: the anfc-tune loss forward and value_and_grad on a tiny job
(T = 50 samples, B = 2), its records, and the summary targets and table built from them.

The worker runs the PID job here (the ANFC gradient alone takes 10-15 s to compile on the
2-core machine); the ANFC job the benchmark times is checked to be the CLI's without compiling."""
import json
import os
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import report  # noqa: E402
import workers  # noqa: E402
import workers_tuning  # noqa: E402



def _records(capsys, cfg):
    workers.WORKERS["grad_tuning"](cfg, "float64")
    out = capsys.readouterr().out
    return [json.loads(line[7:]) for line in out.splitlines() if line.startswith("RECORD ")]


@pytest.mark.slow
def test_worker_times_the_tuning_loss_and_emits_both_records(capsys):
    recs = _records(capsys, {"T": 50, "batch": 2, "repeats": 1, "controller": "pid"})
    assert [r["kind"] for r in recs] == ["forward", "value_and_grad"]
    fw, vg = recs
    for r in recs:
        assert (r["section"], r["impl"], r["controller"], r["dtype"], r["batch"], r["steps"]) == \
            ("grad_tuning", "jax", "pid", "float64", 2, 50)
        assert r["seconds"] > 0 and r["compile_seconds"] > 0 and np.isfinite(r["loss"]) and r["grad_finite"]
        assert r["steps_per_second"] == pytest.approx(2 * 50 / r["seconds"])
        assert r["cli_defaults"] and r["segment"] == 0 and not r["truncate"]  # anfc-tune's defaults
        assert r["params"] == ["kp", "ki", "kd"]  # space.DEFAULT_PARAMS["pid"]
        assert r["memory_xla_grad"]["total_bytes"] > r["memory_xla_forward"]["total_bytes"] > 0
    assert vg["grad_over_forward"] == pytest.approx(vg["seconds"] / fw["seconds"])
    # the loss of the timed programs is the objective anfc-tune evaluates for this job
    s, obj, u, cases = workers_tuning.build(50, 2, "float64", controller="pid")
    assert fw["loss"] == vg["loss_from_grad"] == pytest.approx(float(obj.value(u, cases)[0]), rel=1e-13)
    assert obj.static.cfg.n_steps == 50 and not obj.static.cfg.record
    assert vg["grad_norm"] > 0  # the gradient itself: test_tuning_objective (central differences)
    # one forward and one backward loop, the step's transcendentals (plant friction, reference sines) in both
    assert len(vg["hlo_loop_ops_grad"]) == 2 and vg["hlo_loop_ops_forward"][0]["transcendental"] >= 8

    summary = report.summarise(recs)
    t = summary["targets"]
    assert t["grad_over_forward"]["value"] == vg["grad_over_forward"] and t["grad_over_forward"]["steps"] == 50
    assert t["grad_peak_memory_bytes"]["value"] == vg["rss_peak_bytes"]
    assert t["compile_seconds_tuning_grad"]["value"] == vg["compile_seconds"]
    assert t["compile_seconds_tuning_grad"]["forward_compile_seconds"] == fw["compile_seconds"]
    assert "grad_over_forward_rollout" not in t  # no rollout grad records here
    env = {"jax": "x", "jaxlib": "x", "platform": "cpu", "device": "cpu", "device_count": 1, "cpu_count": 2,
           "cpu_model": "x", "xla_flags": "", "loadavg": [0.0]}
    lines = report.table(env, recs, summary).splitlines()
    row = [line for line in lines if line.startswith("| 50 | 2 | float64 | 0 |")]
    assert len(row) == 1 and f"{vg['grad_over_forward']:.2f}" in row[0]


@pytest.mark.slow
def test_objective_of_the_benchmark_is_the_cli_job():
    """build() makes the ANFC Objective anfc-tune makes: default parameter space, segment and
    truncate, the same static program, batch and start point. T = 50 samples, the worker test's
    (its cases' programs); the validation set of build() (1 case over T), which the training
    objective does not depend on: the CLI's default, 64 cases over the preset's 20 s, compiled and
    ran a reference program of its own."""
    from tuning import config
    from tuning.engine import Engine
    s, obj, u, cases = workers_tuning.build(50, 3, "float64")
    c = config.TuneConfig(preset="default", controller="anfc", horizon=0.05, batch=3, init="start", val_n=1,
                          val_horizon=0.05)
    s2 = config.validate(c)
    eng = Engine(s2.preset, s2.settings, log=lambda *_: None, progress=False)
    (name, params, gf), = eng.candidates()
    obj2 = eng.objective(params, gf, validation=False)
    assert name == "preset" and obj.static == obj2.static and obj.static.segment == 0 and not obj.static.truncate
    assert s.space.names == s2.space.names and len(s.space.names) == 4 + 16 + 3  # k, lam, phiinf2..4
    np.testing.assert_array_equal(np.asarray(u), s2.space.encode(params))
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(cases), leaves(eng.train_batch(0))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
