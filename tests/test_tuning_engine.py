"""The tuning engine: constraints and the selection order, the validation gate (the returned point
is the best *validated* one, never worse than the start), the global stage when the start
diverges. Tiny jobs (the study's --quick job: 0.5 s, 4 cases) sharing one compiled objective."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from anfc_jax.config import presets
from tuning import config, problem, select, space, study as study_mod
from tuning.engine import Engine

# the study's --quick tuning job (tuning.study.QUICK, ANFC's study space), test_tuning_cli's job:
# its training, validation and CMA-ES programs are compiled by test_tuning_objective.py,
# test_tuning_cli.py and test_study.py on the same xdist worker (tests/conftest.py SAME_WORKER)
Q = study_mod.QUICK
B = Q["train_batch"]  # 4
SMALL = dict(preset="default", controller="anfc", params=space.DEFAULT_PARAMS["anfc"], horizon=Q["train_horizon"],
             batch=B, val_n=Q["val_n"], val_horizon=Q["val_horizon"], init="start", val_every=2, patience=0,
             popsize=Q["popsize"])
PAPER_K = (2.0, 4.0, 8.0, 3.0)  # the paper's printed gains: they diverge (SPEC.md)


def _engine(run_preset=None, **kw):
    """(setup, engine) of SMALL with ``kw``; ``run_preset``: a Preset the engine runs instead of the named one."""
    s = config.validate(config.TuneConfig(**{**SMALL, **kw}))
    return s, Engine(s.preset if run_preset is None else run_preset, s.settings, log=lambda *_: None, progress=False)


def _summary(**kw):
    base = {"loss": 1.0, "n_runs": 50, "diverged": 0, "f1_runs": 0.0, "inner_runs": 0.0, "saturated_share_mean": 0.0,
            "tv_u_mean": 100.0, "tv_ref_mean": 80.0}
    return {**base, **kw}


# ------------------------------------------------------------------ constraints and order

def test_constraints_and_the_selection_order():
    c = select.Constraints()
    ok = select.assess(_summary(), c, 150.0)
    assert ok["feasible"] and ok["violated"] == []
    div = select.assess(_summary(diverged=1, loss=0.01), c, 150.0)
    f1 = select.assess(_summary(f1_runs=0.05, loss=0.01), c, 150.0)
    eff = select.assess(_summary(tv_u_mean=300.0, loss=0.01), c, 150.0)
    sat = select.assess(_summary(saturated_share_mean=0.01, loss=0.01), c, 150.0)
    assert div["violated"] == ["diverged"] and f1["violated"] == ["f1"] and eff["violated"] == ["effort"]
    assert sat["violated"] == ["saturation"]
    assert f1["excess"]["f1"] == pytest.approx(1.5) and eff["excess"]["effort"] == pytest.approx(1.0)
    keys = {n: select.key(_summary(loss=0.01), v) for n, v in (("div", div), ("f1", f1), ("eff", eff))}
    keys["ok"] = select.key(_summary(loss=10.0), ok)  # a feasible point with a high loss ...
    assert keys["ok"] < keys["f1"] < keys["div"]  # ... beats every infeasible one; divergence is worst
    assert keys["eff"] < keys["f1"]  # a smaller total excess wins among infeasible points
    active = select.assess(_summary(tv_u_mean=140.0), c, 150.0)
    assert active["feasible"] and active["active"] == ["effort"]  # within 10 % of its limit


def test_effort_budget_from_the_preset_or_the_reference():
    c = select.Constraints()
    assert select.effort_budget(_summary(), c)[0] == pytest.approx(140.0)  # 1.4 × the preset's TV(u)
    b, basis = select.effort_budget(_summary(diverged=2), c)  # an unusable preset: 3 × the reference's
    assert b == pytest.approx(240.0) and "reference" in basis
    assert select.effort_budget(_summary(saturated_share_mean=0.5), c)[0] == pytest.approx(240.0)


def test_summary_counts_diverged_runs_as_outside_f1():
    runs = {"loss": np.array([0.1, 150.0, 0.2]), "diverged": np.array([0.0, 1.0, 0.0]),
            "viol": np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0.1, 0, 0.2, 0]]),
            "saturated_share": np.array([0.0, 0.9, 0.01]), "tv_u": np.array([10.0, 1e4, 20.0]),
            "tv_ref": np.array([5.0, 5.0, 5.0]), "max_abs_e1_after": np.array([0.01, np.nan, 0.03])}
    s = select.summarize(0.5, runs, own_funnel=True)
    assert (s["diverged"], s["f1_runs"], s["inner_runs"]) == (1, pytest.approx(2 / 3), pytest.approx(2 / 3))
    assert s["tv_u_mean"] == pytest.approx(15.0) and s["saturated_share_mean"] == pytest.approx(0.005)  # bounded runs


# ------------------------------------------------------------------ the validation gate

@pytest.mark.slow
def test_the_returned_point_is_the_best_validated_one(monkeypatch):
    """Validation that punishes every move away from the start: Adam lowers its training loss,
    but the start must come back (a tuner that returns its last or its best-trained iterate fails)."""
    s, eng = _engine(steps=6, lr=0.05, data="fixed")  # one minibatch: training losses comparable
    start = eng.prepare()
    u0 = np.asarray(start.u0)
    real = problem.Objective.evaluate

    def penalised(self, u, cases):
        loss, runs = real(self, u, cases)
        d = 100.0 * float(np.sum((np.asarray(u) - u0) ** 2))
        return loss + d, {**runs, "loss": runs["loss"] + d}

    monkeypatch.setattr(problem.Objective, "evaluate", penalised)
    st = eng.adam(start, None)
    train = [h["loss"] for h in st["history"]]
    assert train[-1] < train[0]  # training improved ...
    assert [v["where"] for v in eng.state["validations"]] == ["start:preset", "adam:2", "adam:4", "adam:6"]
    res = eng.result()
    assert res["where"] == "start:preset" and np.array_equal(res["u"], u0)  # ... validation kept the start
    assert "returned unchanged" in res["line"]
    assert all(v["summary"]["loss"] > eng.state["validations"][0]["summary"]["loss"]
               for v in eng.state["validations"][1:])


@pytest.mark.slow
def test_never_worse_than_a_start_that_is_already_the_optimum():
    """Steps far too long (lr = 3 log-units): every iterate validates worse; the start comes back."""
    s, eng = _engine(steps=4, lr=3.0)
    start = eng.prepare()
    eng.adam(start, None)
    res = eng.result()
    first = eng.state["validations"][0]
    assert res["summary"]["loss"] <= first["summary"]["loss"]
    assert res["where"] == "start:preset" and res["is_given"] and not res["beats_given"]
    assert len(eng.state["validations"]) == 3


@pytest.mark.slow
def test_the_selection_takes_a_better_validated_iterate():
    """A real job that improves, on the file's one job shape (the programs the other tests
    compiled): adam:4 validates best (measured on the study's --quick job: 0.269 at the start,
    2.4e5 at adam:2, which overshoots, 0.136, 0.145; at lr 0.2-0.25 the last iterate is the
    best), so the returned point is the best validated iterate, neither the start nor the last."""
    s, eng = _engine(steps=6, lr=0.5)
    start = eng.prepare()
    eng.adam(start, None)
    res = eng.result()
    vals = eng.state["validations"]
    best = min(vals, key=lambda v: tuple(v["key"]))
    assert res["where"] == best["where"] != "start:preset"  # this job does improve on validation
    assert best["where"] != vals[-1]["where"]  # and its best is not its last iterate
    assert res["summary"]["loss"] < vals[0]["summary"]["loss"]
    assert eng.state["rollouts"]["adam"] == 6 * B  # one minibatch of B cases per step
    val = SMALL["val_n"] * SMALL["val_horizon"] / SMALL["horizon"]  # one validation in training rollouts
    assert eng.state["rollouts"]["validation"] == pytest.approx((2 + 3) * val)  # given ×2 (the start reuses it), 3 Adam


# ------------------------------------------------------------------ a diverging start

@pytest.mark.slow
def test_a_diverging_start_runs_the_global_stage():
    """The default preset with the paper's printed gains k (which diverge): the job's programs
    (the paper preset itself, with its own gain form and feed-forward, compiles programs of its own)."""
    d = presets.get("default")
    s, eng = _engine(run_preset=d.replace(anfc=dataclasses.replace(d.anfc, k=PAPER_K)), global_generations=2)
    start = eng.prepare()
    np.testing.assert_array_equal(np.asarray(start.base.k), PAPER_K)
    assert "diverged" in eng.state["best"]["verdict"]["violated"] and eng.needs_global()
    start = eng.global_stage(start)
    g = [v["where"] for v in eng.state["validations"] if v["where"].startswith("global")]
    assert g == ["global:2:mean", "global:2:best"]
    assert eng.state["rollouts"]["global"] == 2 * SMALL["popsize"] * B
    assert eng.state["start"]["global"]["generations"] == 2
    best = eng.state["best"]
    assert eng.state["start"]["global"]["improved"] == best["where"].startswith("global")
    np.testing.assert_allclose(start.u0, best["u"], rtol=1e-12)  # the local stage starts at the best validated
    # a start that does not diverge or saturate skips it
    s2, eng2 = _engine(global_generations=2)
    eng2.prepare()
    assert not eng2.needs_global()
    assert math.isfinite(eng2.state["start"]["effort_budget"])


@pytest.mark.slow
def test_a_servo_unlike_the_paper_starts_from_its_model():
    """On the light servo the default preset's PID (tuned for the paper's servo, 30 N·m) saturates
    or diverges; the model-based starts compete on validation and one of them is the start."""
    s, eng = _engine(preset="light", controller="pid", params="kp,ki,kd", init="auto", val_horizon=2.0)
    start = eng.prepare()
    cands = eng.state["start"]["candidates"]
    assert set(cands) == {"preset", "model@1", "model@0.7", "model@0.5", "model@0.35", "model@0.25"}
    given = eng.state["start"]["given"]
    assert set(given["verdict"]["violated"]) & {"diverged", "saturation"}  # the paper's PID on a 4 N·m servo
    assert start.name.startswith("model@") and cands[start.name]["verdict"]["feasible"]
    assert tuple(cands[start.name]["key"]) == min(tuple(c["key"]) for c in cands.values())
    assert "3 x the rigid-body reference" in eng.state["start"]["effort_basis"]  # the preset is not usable
