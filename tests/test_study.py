"""``anfc study``: paired statistics on synthetic data, budget accounting, and one quick study
end to end (shape of study.json, numbers recomputed from runs.csv, resume after interruption)."""
from __future__ import annotations

import importlib
import json
import math
import os
import shutil

import jax
import numpy as np
import pytest

from anfc_jax.sim import controllers
from tuning import paired, study as study_mod, study_budget, study_cli

anfc_main = importlib.import_module("anfc_jax.cli.main")  # the module (the package exports main())

# ------------------------------------------------------------------------------ paired statistics


def test_ci_covers_known_difference_and_excludes_zero():
    rng = np.random.default_rng(1)
    b = rng.normal(0.0, 1.0, 400)
    a = b + 0.3 + rng.normal(0.0, 0.5, 400)  # true paired difference 0.3, sd 0.5
    mean, (lo, hi) = paired.bootstrap_mean_ci(a - b)
    assert lo < 0.3 < hi
    assert lo > 0.0
    # the interval's width matches the normal-theory 2·1.96·s/√n of the paired differences
    d = a - b
    se = np.std(d, ddof=1) / np.sqrt(d.size)
    assert (hi - lo) == pytest.approx(2 * 1.96 * se, rel=0.15)
    assert mean == pytest.approx(np.mean(d), abs=1e-15)


def test_ci_contains_zero_without_difference():
    rng = np.random.default_rng(2)
    b = rng.normal(0.0, 1.0, 300)
    a = b + rng.normal(0.0, 0.5, 300)
    _, (lo, hi) = paired.bootstrap_mean_ci(a - b)
    assert lo < 0.0 < hi


def test_bootstrap_coverage_close_to_95_percent():
    """Over 400 synthetic data sets the 95 % interval covers the true mean ≈ 95 % of the time
    (a 90 % or a 99 % interval lands outside [0.92, 0.975]; the percentile bootstrap
    under-covers slightly at n = 200)."""
    hits = 0
    for s in range(400):
        d = np.random.default_rng(100 + s).normal(0.3, 1.0, 200)
        _, (lo, hi) = paired.bootstrap_mean_ci(d, n_boot=1000, seed=s)
        hits += lo <= 0.3 <= hi
    assert 0.92 <= hits / 400 <= 0.975


def test_constant_shift_win_rate_one_and_ties_half():
    b = np.linspace(1.0, 2.0, 50)
    r = paired.paired(b - 0.1, b, np.zeros(50), np.zeros(50), True)
    assert r["win_rate"] == 1.0
    assert r["mean"] == pytest.approx(-0.1)
    assert r["ci95"][0] == pytest.approx(-0.1) and r["ci95"][1] == pytest.approx(-0.1)
    assert paired.win_rate(b, b) == 0.5
    assert paired.win_rate(b + 0.1, b) == 0.0


def test_diverged_cases_excluded_from_mean_and_lost_in_win_rate():
    a = np.array([1.0, 2.0, 0.0, 5.0])
    b = np.array([2.0, 1.0, 3.0, 4.0])
    da = np.array([False, False, True, False])  # a diverged on case 2 (its 0.0 must not count)
    db = np.array([False, False, False, True])  # b diverged on case 3
    r = paired.paired(a, b, da, db, exclude_diverged=True)
    assert r["mean"] == pytest.approx(0.0)  # ((1 − 2) + (2 − 1)) / 2, cases 2 and 3 left out
    # case 0: a wins; case 1: b wins; case 2: a diverged → loss; case 3: b diverged → win
    assert r["win_rate"] == pytest.approx((1 + 0 + 0 + 1) / 4)
    kept = paired.paired(a, b, da, db, exclude_diverged=False)  # violation share: every case enters
    assert kept["mean"] == pytest.approx(np.mean(a - b))
    assert paired.win_rate([1.0], [2.0], [True], [True]) == 0.5
    assert paired.n_used(da, db, True) == 2 and paired.n_used(da, db, False) == 4


def test_pairs_follow_the_registry():
    assert [f"{a}-{b}" for a, b in paired.pairs(controllers.names())] == ["anfc-anc", "anfc-pid", "anc-pid"]


# ------------------------------------------------------------------------------ budget accounting


def test_plan_rollouts_by_hand():
    b = study_budget.Budget("rollouts", 10_000)
    p = study_budget.plan(b, batch=20, popsize=16, ratio=4.5, cost={}, spent={"start_and_global": 40.0},
                          val_cost=100.0, val_every=10)
    # (10000 − 40)/2 = 4980 per half. Adam: n·90 + ⌈n/10⌉·100 <= 4980 -> n = 49 (4410 + 500);
    # CMA-ES: g·320 + ⌈g/10⌉·2·100 <= 4980 -> g = 14 (4480 + 400)
    assert p["adam_steps"] == 49 and p["cmaes_generations"] == 14
    assert study_budget.adam_rollouts(49, 20, 4.5) == pytest.approx(4410.0)
    assert study_budget.cmaes_rollouts(14, 16, 20) == 4480
    with pytest.raises(ValueError, match="too small"):
        study_budget.plan(study_budget.Budget("rollouts", 300), 20, 16, 4.5, {}, {"start_and_global": 40.0},
                          100.0, 10)


def test_plan_seconds_uses_measured_times():
    cost = {"t_grad_s": 0.4, "t_pop_s": 1.5, "t_value_s": 0.2}
    p = study_budget.plan(study_budget.Budget("seconds", 100.0), 20, 16, 4.0, cost, {"seconds": 2.0},
                          val_cost=10.0, val_every=10)
    # a validation of 10 rollouts costs 10·0.2/20 = 0.1 s; 49 s per half: Adam n·0.4 + ⌈n/10⌉·0.1,
    # CMA-ES g·1.5 + ⌈g/10⌉·0.2
    assert p["adam_steps"] == 119 and p["cmaes_generations"] == 32  # 47.6 + 1.2 and 48 + 0.8 s
    assert p["validation_cost"] == pytest.approx(0.1)


def _fake_clock(monkeypatch, *modules):
    """A clock that moves only when a test advances it, as ``time`` of ``modules``."""
    clock = {"t": 0.0}

    class FakeTime:
        @staticmethod
        def perf_counter():
            return clock["t"]

    for m in modules:
        monkeypatch.setattr(m, "time", FakeTime)
    return clock


def test_measure_ratio_with_a_fake_clock(monkeypatch):
    """ρ = t(value_and_grad)/t(value) from the timed calls (a fake clock: forward 0.01 s, grad 0.045 s)."""
    import jax.numpy as jnp

    clock = _fake_clock(monkeypatch, study_budget)

    class Obj:
        def value(self, u, cases):
            clock["t"] += 0.01
            return jnp.sum(u), {}

        def value_and_grad(self, u, cases):
            clock["t"] += 0.045
            return (jnp.sum(u), {}), u

        def population_value(self, U, cases):
            clock["t"] += 0.01 * U.shape[0]
            return jnp.sum(U, axis=1)

    m = study_budget.measure(Obj(), np.ones(3), None, popsize=4, repeats=3)
    assert m["ratio"] == pytest.approx(4.5)
    assert m["t_pop_s"] == pytest.approx(0.04)


# ------------------------------------------------------------------------------ one quick study

# two chunks of 20: each holds one block of every (family, plant kind) pair, so both chunks have
# one static structure and share one compiled held-out program per controller (24 cases in
# chunks of 8 had three structures, three programs per controller). Two controllers, ANFC and PID
# (--controllers): every stage runs per controller the same way, and ANC's tuning programs (its
# gradient takes ~25 s to compile) would add a third of the study's time and nothing it checks
N, CHUNK = 40, 20
CTLS = ("anfc", "pid")


def _argv(out, *extra):
    return ["study", "--quick", "--n", str(N), "--out", str(out), "--chunk", str(CHUNK), "--no-progress",
            "--controllers", ",".join(CTLS), *extra]


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "a"
    assert anfc_main.main(_argv(out)) == 0
    with open(out / "study.json") as fh:
        return out, json.load(fh)


@pytest.mark.slow
def test_study_json_has_exactly_the_interface_shape(quick):
    """The interface scripts rely on, and what it points to: every tuned preset loads, keeps the
    base's F1 (the specification) and says how it was tuned."""
    from anfc_jax.config import presets

    out, doc = quick
    base = presets.load("default")
    assert set(doc) == {"controllers", "paired"}
    assert tuple(doc["controllers"]) == CTLS
    for ctl, d in doc["controllers"].items():
        assert set(d) == {"tuned_preset", "budget_used", "heldout"}
        assert set(d["heldout"]) == {"violation_rate_runs", "violation_share_samples", "max_abs_e1_p50",
                                     "max_abs_e1_p95", "rms_e1_mean", "tv_u_mean", "diverged"}
        tp = presets.load(str(out / d["tuned_preset"]))
        assert [float(getattr(tp.spec, f)[0]) for f in ("phi0", "phiinf", "a")] == \
            [float(getattr(base.spec, f)[0]) for f in ("phi0", "phiinf", "a")]
        assert f"({ctl}, start " in tp.description and "budget 400 rollouts" in tp.description
    assert set(doc["paired"]) == {"anfc-pid"}
    for metrics in doc["paired"].values():
        assert set(metrics) == {"max_abs_e1", "rms_e1", "violation_share", "tv_u"}
        for s in metrics.values():
            assert set(s) == {"mean", "ci95", "win_rate"} and len(s["ci95"]) == 2
    for f in ("summary.md", "pareto.png", "cdf_max_e1.png"):
        assert os.path.getsize(out / f) > 0


def _rows(out):
    from anfc_jax.experiments import batch

    return batch.read_csv(os.path.join(out, "heldout", "runs.csv"))


@pytest.mark.slow
def test_heldout_and_paired_numbers_from_runs_csv(quick):
    out, doc = quick
    rows = _rows(out)
    col = {c: {k: np.array([float(r[k]) for r in sorted((r for r in rows if r["controller"] == c),
                                                           key=lambda r: r["case"])])
               for k in ("rms_e1", "max_abs_e1", "tv_u", "violation_fraction", "diverged")}
           for c in CTLS}
    for c, h in ((c, d["heldout"]) for c, d in doc["controllers"].items()):
        live = col[c]["diverged"] == 0
        assert h["diverged"] == int(np.sum(~live))
        assert h["rms_e1_mean"] == pytest.approx(np.mean(col[c]["rms_e1"][live]))
        assert h["max_abs_e1_p95"] == pytest.approx(np.percentile(col[c]["max_abs_e1"][live], 95))
        assert h["violation_share_samples"] == pytest.approx(np.mean(col[c]["violation_fraction"]))
    a, b = col["anfc"], col["pid"]
    da, db = a["diverged"] > 0, b["diverged"] > 0
    keep = ~da & ~db
    s = doc["paired"]["anfc-pid"]["rms_e1"]
    d = a["rms_e1"][keep] - b["rms_e1"][keep]
    assert s["mean"] == pytest.approx(np.mean(d))
    # the documented interval: 2000 seeded resamples of the cases, percentiles 2.5 / 97.5 of their means
    rng = np.random.default_rng(paired.SEED)
    means = np.concatenate([d[rng.integers(0, d.size, size=(min(paired.BLOCK, 2000 - i), d.size))].mean(axis=1)
                            for i in range(0, 2000, paired.BLOCK)])
    np.testing.assert_allclose(s["ci95"], np.percentile(means, [2.5, 97.5]), rtol=1e-12)
    # win rate over every case: a diverged side loses, two diverged sides tie
    wins = np.where(a["rms_e1"] < b["rms_e1"], 1.0, np.where(a["rms_e1"] > b["rms_e1"], 0.0, 0.5))
    wins = np.where(da & ~db, 0.0, np.where(db & ~da, 1.0, np.where(da & db, 0.5, wins)))
    assert s["win_rate"] == pytest.approx(np.mean(wins))


@pytest.mark.slow
def test_heldout_uses_the_written_tuned_presets(quick):
    """Case 3 of the held-out set, re-run from tuned_<ctl>.toml outside the study in another batch
    (first, then the second chunk's cases without case 23, the one of case 3's (family, plant kind)
    pair: every pair once, so the chunks' static structure and compiled program), gives its row of
    runs.csv, and so does every other case of that batch (each at another place among other
    neighbours): the engine ran what the files say. (A run alone in its batch has a narrower
    structure: that it gives the same bits is tests/test_core.py's
    test_plant_structure_drops_only_zero_terms_bitwise.) PID's case 3 is also checked against a
    plain unbatched ``rollout`` (the tuned ANFC of a quick study may chatter, so its unbatched
    rounding differences grow; PID's do not)."""
    from anfc_jax.config import presets
    from anfc_jax.experiments import batch
    from anfc_jax.sim.rollout import rollout
    from tuning import study_eval

    out, _ = quick
    rows = {(r["controller"], r["case"]): r for r in _rows(out)}
    with open(out / "study_config.json") as fh:
        ho = study_eval.HeldOut(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in json.load(fh)["heldout"].items()})
    base = presets.load("default")
    idx = np.array([3] + [i for i in range(CHUNK, 2 * CHUNK) if i != CHUNK + 3])
    refs, plants, _ = study_eval.cases(base, ho, idx)
    spec = presets.load(str(out / "tuned_anfc.toml")).spec
    for ctl in CTLS:
        tp = presets.load(str(out / f"tuned_{ctl}.toml"))
        cfg = base.sim.replace(horizon=ho.horizon, transient=ho.transient, gain_form=tp.sim.gain_form,
                               recovery=tp.sim.recovery, record=False)
        m = batch.evaluate(ctl, cfg, batch.tile(tp.params(ctl), 1), plants, refs, spec, pad_to=CHUNK)
        for j, case in enumerate(idx):
            for k in ("rms_e1", "max_abs_e1", "tv_u"):
                assert float(m[k][j]) == rows[(ctl, int(case))][k], (ctl, int(case), k)
        if ctl == "pid":
            one = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], (plants, refs))
            r = rollout(ctl, tp.params(ctl), *one, spec, cfg, np.zeros(4)).metrics
            assert float(r["rms_e1"]) == pytest.approx(rows[(ctl, 3)]["rms_e1"], rel=1e-9)


@pytest.mark.slow
def test_budget_accounting_in_the_study(quick):
    """Every controller spent at most the same budget; the parts add up; the steps and generations
    charged are the ones that ran (Adam's history in its checkpoint, CMA-ES's record)."""
    from tuning import checkpoint

    out, doc = quick
    c = study_mod.StudyConfig(quick=True).resolved()
    for ctl, d in doc["controllers"].items():
        b = d["budget_used"]
        B, rho, P = b["batch"], b["grad_cost_ratio"], b["cmaes"]["popsize"]
        assert (B, P) == (c.train_batch, c.popsize)
        # ρ is the measured ratio (one timed call each with --quick: on a loaded machine it has come out
        # at 0.5, so only its sign is asserted; its size is a benchmark's business)
        assert rho == b["grad_cost_ratio_measured"] and rho > 0.0
        parts = b["validation"]["rollouts"] + b["global"]["rollouts"] + b["adam"]["rollouts"] + b["cmaes"]["rollouts"]
        assert b["total_rollouts"] == pytest.approx(parts) and b["total_rollouts"] <= c.budget
        arrays, meta = checkpoint.load(os.path.join(out, "tune", ctl, "checkpoint.npz"))
        assert b["adam"]["steps"] == meta["step"] == len(meta["history"]) >= 1
        assert b["adam"]["rollouts"] == pytest.approx(meta["step"] * B * rho)
        cm = meta["engine"]["cmaes"]
        assert b["cmaes"]["generations"] == cm["generations"] == len(cm["history"]) >= 1
        assert b["validation"]["validations"] == len(meta["engine"]["validations"])
        with open(os.path.join(out, "tune", ctl, "cost.json")) as fh:
            cost = json.load(fh)
        assert cost["spent_before_local"]["start_and_global"] > 0  # the start phase was charged first


class _Interrupt(Exception):
    pass


def _numbers(doc):
    """study.json without the timing fields (seconds and the freshly measured ratio differ)."""
    d = json.loads(json.dumps(doc))
    for c in d["controllers"].values():
        b = c["budget_used"]
        for k in ("compile_seconds", "grad_cost_ratio_measured"):
            b.pop(k)
        b["adam"].pop("seconds")
    return d


@pytest.mark.slow
def test_resume_after_interruption_gives_the_same_numbers(quick, tmp_path):
    out_a, doc_a = quick
    ratios = ",".join(f"{c}={d['budget_used']['grad_cost_ratio']!r}" for c, d in doc_a["controllers"].items())
    out = tmp_path / "b"
    argv = _argv(out, "--grad-cost-ratio", ratios)
    cfg = study_cli.config_from_args(anfc_main.build_parser().parse_args(argv))

    def hook(stage):
        if stage.startswith("pid:adam:"):  # the first Adam checkpoint of the second controller
            raise _Interrupt(stage)

    with pytest.raises(_Interrupt):
        study_mod.run(cfg, str(out), chunk=CHUNK, progress=False, log=lambda *a: None, hook=hook)
    assert os.path.exists(out / "tune" / "anfc" / "result.json") and not os.path.exists(out / "study.json")
    assert anfc_main.main(argv) == 2  # a fresh run refuses the folder
    assert anfc_main.main(argv + ["--resume"]) == 0
    with open(out / "study.json") as fh:
        doc_b = json.load(fh)
    assert _numbers(doc_b) == _numbers(doc_a)
    # the held-out stage resumes by chunks: drop one chunk and the outputs, continue
    for f in ("study.json", "summary.md", os.path.join("heldout", "runs.csv"),
              os.path.join("heldout", "parts", "chunk_000001.csv")):
        os.remove(out / f)
    assert anfc_main.main(argv + ["--resume"]) == 0
    with open(out / "study.json") as fh:
        assert _numbers(json.load(fh)) == _numbers(doc_a)


@pytest.mark.parametrize("extra, msg", [
    (["--budget-rollouts", "-5"], "--budget-rollouts must be"),
    (["--budget-rollouts", "10"], "too small"),
    (["--budget-seconds", "5", "--budget-rollouts", "50"], "not allowed with"),
    (["--preset", "nope"], "unknown preset"),
    (["--grad-cost-ratio", "foo=2"], "controller must be one of"),
    (["--controllers", "anfc,foo"], "--controllers: unknown controller 'foo'"),
    (["--controllers", "pid"], "--controllers must name at least two"),
    (["--controllers", "pid,pid"], "--controllers: each controller at most once"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, extra, msg):
    out = tmp_path / "bad"
    assert anfc_main.main(["study", "--quick", "--n", "8", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err
    assert not out.exists()


@pytest.mark.slow
def test_resume_refuses_another_configuration(quick, tmp_path, capsys):
    out_a, _ = quick
    out = tmp_path / "copy"
    shutil.copytree(out_a, out)
    assert anfc_main.main(["study", "--quick", "--n", str(N + 1), "--out", str(out), "--resume"]) == 2
    assert "different configuration" in capsys.readouterr().err
