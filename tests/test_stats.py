"""Run metrics of failed runs (null, never 0), the shared summary statistics, the effort
figures and the feasibility column, each against a calculation made here."""
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.experiments import feasibility, plant_draws, stats, storage
from anfc_jax.sim import metrics, references
from anfc_jax.sim.params import PlantParams
from anfc_jax.sim.rollout import rollout

AFTER = ("max_abs_e1_after", "rms_e1_after", "iae_e1_after")


@pytest.fixture(scope="module")
def paper_diverged():
    """The paper preset taken literally on paper case 1 (3 s): ANFC diverges within 0.2 s,
    long before its 2 s transient."""
    p = presets.load("paper")
    cfg = p.sim.replace(horizon=3.0)  # as test_core's paper run: one compiled program for both
    m = rollout("anfc", p.params("anfc"), p.plant, references.paper_case("case1", p.ramp), p.spec, cfg).metrics
    return p, {k: np.asarray(v) for k, v in m.items()}


def test_after_transient_statistics_of_an_early_divergence_are_null(paper_diverged, tmp_path):
    p, m = paper_diverged
    assert bool(m["diverged"]) and float(m["t_diverged"]) < p.sim.transient
    for k in AFTER:
        assert np.isnan(m[k]), k
    for k in ("max_abs_e1", "rms_e1", "peak_abs_u", "rms_du"):  # these have live samples behind them
        assert np.isfinite(m[k]) and m[k] > 0, k
    js = json.loads(json.dumps(metrics.to_python(m)))
    assert all(js[k] is None for k in AFTER) and js["max_abs_e1"] == pytest.approx(float(m["max_abs_e1"]))
    batched = {k: v[None] for k, v in m.items()}
    rows = [{"controller": "anfc", "case": 0, **r} for r in storage.metric_rows(batched, 0.028)]
    path = str(tmp_path / "runs.csv")
    with open(path, "w") as fh:
        fh.write(storage.rows_to_csv(rows, ("controller", "case", *storage.METRIC_COLUMNS)))
    header, line = open(path).read().splitlines()
    cells = dict(zip(header.split(","), line.split(",")))
    assert cells["max_abs_e1_after"] == "" and cells["rms_e1_after"] == "" and cells["diverged"] == "1"
    back = storage.read_csv(path)[0]
    assert back["max_abs_e1_after"] is None and back["rms_e1_after"] is None
    assert back["max_abs_e1"] == float(m["max_abs_e1"])  # exact round trip of a defined cell


def test_a_run_with_no_live_sample_has_no_statistics():
    a = metrics.acc_init(jnp.float64)
    for k in range(5):
        a = metrics.acc_update(a, k * 1e-3, jnp.array(True), jnp.array([0.5, 0, 0, 0.]), jnp.ones(4, bool), jnp.ones(4),
                               jnp.array(3.0), jnp.array(True), 1e-3, u_max=30.0)
    m = metrics.acc_finish(a, jnp.array(True))
    for k in ("max_abs_e1", "rms_e1", "iae_e1", "peak_abs_u", "rms_du", "saturated_share", *AFTER):
        assert np.isnan(m[k]), k
    assert float(m["violation_fraction"]) == 1.0 and float(m["tv_u"]) == 0.0


def test_rms_du_and_saturated_share_against_the_trajectory(loop_cfg):
    """rms_du from the rollout and the saturated share of acc_update, against the recorded u."""
    p = presets.load("default")
    cfg = loop_cfg
    ref = references.paper_case("case1", 0.0)  # raw sine from rest: the torque limit is hit
    res = rollout("anfc", p.params("anfc"), p.plant, ref, p.spec, cfg)
    u = np.asarray(res.record.u)
    assert not bool(res.diverged)
    assert float(res.metrics["rms_du"]) == pytest.approx(math.sqrt(np.mean(np.diff(u) ** 2)), rel=1e-12)
    sat = np.abs(u) >= p.plant.u_max
    assert 0 < sat.sum() < len(u)
    a = metrics.acc_init(jnp.float64)
    e = np.asarray(res.record.e)
    update = jax.jit(metrics.acc_update)
    for k in range(len(u)):
        a = update(a, k * cfg.h, k * cfg.h >= cfg.transient, e[k], np.zeros(4, bool), np.zeros(4), u[k], False, cfg.h,
                   u_max=p.plant.u_max)
    assert float(metrics.acc_finish(a, jnp.array(False))["saturated_share"]) == pytest.approx(sat.mean(), rel=1e-12)


def _row(ctl, e, after, vf, div, **kw):
    base = dict(rms_e1=e / 2, peak_abs_u=10 * e, tv_u=100 * e, rms_du=e / 10, saturated_share=0.0)
    base.update(kw)
    return {"controller": ctl, "max_abs_e1": e, "max_abs_e1_after": after, "violation_fraction": vf,
            "diverged": div, **base}


def test_summary_excludes_diverged_runs_from_percentiles():
    good = [(0.01, 0.005, 0.0), (0.02, 0.01, 0.1), (0.04, 0.03, 0.0), (0.05, None, 0.0)]
    rows = [_row("pid", e, a, vf, 0) for e, a, vf in good]
    rows += [_row("pid", 0.9, None, 0.8, 1), _row("pid", 0.95, 0.9, 0.3, 1)]
    s = stats.summarize_rows(rows, ("anfc", "pid"))
    assert list(s) == ["pid"] and list(s["pid"]) == list(stats.SUMMARY_KEYS)
    p = s["pid"]
    me = [0.01, 0.02, 0.04, 0.05]
    assert p["diverged"] == 2
    assert p["violation_rate_runs"] == pytest.approx(3 / 6)  # one violating live run + two diverged
    assert p["violation_share_samples"] == pytest.approx((0.1 + 0.8 + 0.3) / 6)
    assert p["max_abs_e1_p50"] == pytest.approx(0.03) and p["max_abs_e1_max"] == 0.05
    assert p["max_abs_e1_p95"] == pytest.approx(0.04 + 0.85 * 0.01)
    assert p["max_abs_e1_after_p95"] == pytest.approx(np.percentile([0.005, 0.01, 0.03], 95))
    assert p["rms_e1_mean"] == pytest.approx(np.mean(me) / 2) and p["peak_abs_u_max"] == pytest.approx(0.5)
    assert p["tv_u_mean"] == pytest.approx(100 * np.mean(me)) and p["rms_du_mean"] == pytest.approx(np.mean(me) / 10)
    gone = stats.summarize_rows([_row("anc", 0.9, None, 0.7, 1)], ("anc",))["anc"]
    assert gone["diverged"] == 1 and gone["violation_rate_runs"] == 1.0
    assert all(gone[k] is None for k in ("max_abs_e1_p50", "max_abs_e1_p95", "rms_e1_mean", "tv_u_mean"))


def test_metrics_and_rows_entry_points_agree(paper_diverged, tmp_path, loop_cfg):
    """summarize_metrics on a real batch (one diverged run, two good ones) equals summarize_rows on
    the CSV of the same runs, and its percentiles are those of the good runs only."""
    _, bad = paper_diverged
    p = presets.load("default")
    cfg = loop_cfg
    good = [rollout("anfc", p.params("anfc"), p.plant, references.paper_case(c, p.ramp), p.spec, cfg).metrics
            for c in references.PAPER_CASES]
    batch = {k: np.stack([np.asarray(g[k]) for g in good] + [bad[k]]) for k in bad}
    s = stats.summarize_metrics(batch)
    me = batch["max_abs_e1"][:2]
    assert s["diverged"] == 1 and s["max_abs_e1_max"] == pytest.approx(me.max(), rel=1e-15)
    assert s["max_abs_e1_p95"] == pytest.approx(np.percentile(me, 95), rel=1e-15)
    assert s["max_abs_e1_after_p95"] == pytest.approx(np.percentile(batch["max_abs_e1_after"][:2], 95), rel=1e-15)
    assert me.max() < 0.05 < bad["max_abs_e1"]  # including the diverged run would change every figure
    rows = [{"controller": "anfc", "case": j, **r} for j, r in enumerate(storage.metric_rows(batch, 0.028))]
    path = os.path.join(tmp_path, "r.csv")
    with open(path, "w") as fh:
        fh.write(storage.rows_to_csv(rows, ("controller", "case", *storage.METRIC_COLUMNS)))
    assert stats.summarize_rows(storage.read_csv(path), ("anfc",))["anfc"] == s


def test_retired_metric_name_is_refused_with_the_new_names():
    with pytest.raises(ValueError, match="violation_rate_runs.*violation_share_samples"):
        stats.check_key("violation_rate", "metric")
    with pytest.raises(ValueError, match="must be one of"):
        stats.check_key("max_e1", "metric")


def test_feasibility_of_a_sine_by_hand():
    """u_req = A·ω·sqrt((J·ω)² + b²) + F_c,m + F_c,l for x_d = A·sin(ωt) on a rigid body."""
    A, P = 7.0, 4.0
    w = 2 * np.pi / P
    plants = [PlantParams(), PlantParams()._replace(J_l=0.5, b_m=2.0, Fc_l=1.0)]
    refs = references.stack([references.sine(A, P, 0.3, ramp=0.0)] * 2)
    u = feasibility.required_torque(refs, plant_draws.stack(plants), horizon=P)
    for got, pl in zip(u, plants):
        J, b = pl.J_m + pl.J_l, pl.b_m + pl.b_l
        want = A * w * math.hypot(J * w, b) + pl.Fc_m + pl.Fc_l
        assert got == pytest.approx(want, rel=1e-5)
    assert u[1] > u[0] + 5  # the second plant's own inertia and damping were used


def test_records_with_retired_names_are_read_under_the_one_name():
    msgs = []
    old = {"anfc": {"p95_max_abs_e1_after": 0.01, "n_diverged": 2, "rms_e1_mean": 0.1},
           "history": [{"violation_rate_per_surface": [0.0, 0.1, 0.0, 0.0]}]}
    new = stats.upgrade_names(old, "history.json", log=msgs.append)
    assert new == {"anfc": {"max_abs_e1_after_p95": 0.01, "diverged": 2, "rms_e1_mean": 0.1},
                   "history": [{"violation_fraction_per_surface": [0.0, 0.1, 0.0, 0.0]}]}
    assert msgs == ["history.json: read retired names 'n_diverged' as 'diverged', 'p95_max_abs_e1_after' as "
                    "'max_abs_e1_after_p95', 'violation_rate_per_surface' as 'violation_fraction_per_surface'"]
    assert stats.upgrade_names(new, "x", log=msgs.append) == new and len(msgs) == 1  # nothing retired: silent
    assert all(v in stats.SUMMARY_KEYS or v == "violation_fraction_per_surface" for v in stats.RENAMED.values())
    with pytest.raises(ValueError, match=r"^ck: holds both 'n_diverged' and 'diverged'"):
        stats.upgrade_names({"n_diverged": 1, "diverged": 1}, "ck")
