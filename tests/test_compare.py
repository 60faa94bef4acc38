"""anfc compare: plant draws, statistics, a small end-to-end run, bad input."""
import json
import os

import numpy as np
import pytest

from anfc_jax.cli import batch as batch_cli
from anfc_jax.config import presets
from anfc_jax.experiments import batch, compare, families, plant_draws
from anfc_jax.sim.params import PlantParams
from anfc_jax.sim.rollout import rollout


# ----------------------------------------------------------------------------- plant draws

def test_perturbed_draws_stay_in_range_and_keep_backlash_shape():
    base = PlantParams()
    plants, kinds = plant_draws.generate(range(40), ("perturbed",), base, 20.0, seed=4, horizon=10.0)
    assert set(kinds) == {"perturbed"}
    for name in plant_draws.PERTURBED_FIELDS:
        ratio = np.array([getattr(p, name) for p in plants]) / getattr(base, name)
        assert np.all((ratio >= 0.8) & (ratio <= 1.2)), name
        assert ratio.std() > 0.05, name  # really drawn, not constant
    ra = np.array([p.r * p.alpha for p in plants])
    np.testing.assert_allclose(ra, base.r * base.alpha, rtol=1e-12)
    np.testing.assert_allclose([p.Fs_l / p.Fc_l for p in plants], base.Fs_l / base.Fc_l, rtol=1e-12)
    again, _ = plant_draws.generate([5, 6], ("perturbed",), base, 20.0, seed=4, horizon=10.0)
    assert again[0] == plants[5] and again[1] == plants[6]


def test_kinds_cross_families_and_other_kinds():
    kinds = plant_draws.PLANT_KINDS
    fam = [families.family_of(i, families.FAMILIES) for i in range(20)]
    plants, names = plant_draws.generate(range(20), kinds, PlantParams(), 10.0, seed=0, horizon=10.0,
                                         n_families=len(families.FAMILIES))
    assert len(set(zip(fam, names))) == 20  # every (family, kind) pair exactly once
    for p, k in zip(plants, names):
        if k == "nominal":
            assert p == PlantParams()
        elif k == "deadzone":
            assert p.deadzone == 1.0 and p.alpha == PlantParams().alpha
        elif k == "disturbance":
            assert 1.0 <= abs(p.dl_step) <= 5.0 and 3.0 <= p.dl_t_step <= 7.0


@pytest.mark.parametrize("pct", [-1.0, 100.0, float("nan")])
def test_bad_variation(pct):
    with pytest.raises(ValueError, match="plant-variation"):
        plant_draws.check_variation(pct)


# ----------------------------------------------------------------------------- statistics

def test_summarize_numbers():
    rows = []
    for j, (e, viol, div, u, tv) in enumerate([(0.01, 0, 0, 5.0, 1.0), (0.02, 1, 0, 7.0, 2.0),
                                               (0.04, 0, 0, 9.0, 3.0), (0.9, 1, 1, 30.0, 6.0)]):
        rows.append({"controller": "pid", "case": j, "max_abs_e1": e, "violated": viol, "diverged": div,
                     "rms_e1": e / 2, "peak_abs_u": u, "tv_u": tv, "family": "sine" if j < 2 else "p2p"})
    s = compare.summarize(rows, ("anfc", "pid"))
    assert list(s) == ["pid"]
    p = s["pid"]
    assert p["violation_rate"] == 0.5 and p["diverged"] == 1
    assert p["max_abs_e1_p50"] == pytest.approx(0.03)
    assert p["max_abs_e1_p95"] == pytest.approx(0.04 + 0.85 * (0.9 - 0.04))
    assert p["max_abs_e1_max"] == 0.9 and p["peak_abs_u_max"] == 30.0
    assert p["rms_e1_mean"] == pytest.approx(np.mean([0.005, 0.01, 0.02, 0.45]))
    assert p["tv_u_mean"] == 3.0
    assert compare.breakdown(rows, ("pid",), "family") == {"pid": {"p2p": 0.5, "sine": 0.5}}
    assert compare.worst_cases(rows, "pid", 2) == [3, 2]


# ----------------------------------------------------------------------------- end to end

N, H = 10, 0.5


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("cmp") / "out")
    rc = batch_cli.main(["compare", "--n", str(N), "--horizon", str(H), "--chunk", "4", "--seed", "5",
                         "--worst", "1", "--no-progress", "--out", out])
    assert rc == 0
    return out


def test_compare_writes_table_rows_and_figures(small_run):
    out = small_run
    rows = batch.read_csv(os.path.join(out, "runs.csv"))
    assert len(rows) == 3 * N
    assert [(r["controller"], r["case"]) for r in rows] == [(c, i) for c in ("anfc", "anc", "pid") for i in range(N)]
    assert {r["family"] for r in rows} == set(families.FAMILIES)
    with open(os.path.join(out, "summary.json")) as fh:
        summary = json.load(fh)
    assert list(summary) == ["anfc", "anc", "pid"]
    for s in summary.values():
        assert list(s) == list(compare.SUMMARY_KEYS)
    again = compare.summarize(rows, ("anfc", "anc", "pid"))
    for ctl in summary:
        assert summary[ctl] == pytest.approx(again[ctl], rel=1e-12)
    phiinf1 = presets.load("default").spec.phiinf[0]
    for r in rows:
        assert r["violated"] == int(r["violation_fraction"] > 0 or r["diverged"] == 1)
        assert r["max_abs_e1_over_phiinf1"] == pytest.approx(r["max_abs_e1"] / phiinf1, rel=1e-12)
    md = open(os.path.join(out, "summary.md")).read()
    assert "| ANFC |" in md and "violation rate" in md and "bandlimited" in md
    for fig in ("cdf_max_e1.png", "violation_rate.png", "worst_trajectories.png"):
        assert os.path.getsize(os.path.join(out, fig)) > 10_000
    with open(os.path.join(out, "summary.csv")) as fh:
        assert fh.readline().strip() == "controller," + ",".join(compare.SUMMARY_KEYS)


def test_rows_match_independent_single_runs(small_run):
    """Row (controller, case) equals a plain jitted rollout of that case's reference and plant."""
    rows = {(r["controller"], r["case"]): r for r in batch.read_csv(os.path.join(small_run, "runs.csv"))}
    p = presets.load("default")
    cfg = p.sim.replace(horizon=H, transient=min(p.sim.transient, H / 2), record=False)
    for case in (2, 7):
        refs, _ = families.generate([case], families.FAMILIES, 5, H, p.ramp)
        plants, _ = plant_draws.generate([case], plant_draws.PLANT_KINDS, p.plant, 20.0, 5, H,
                                         n_families=len(families.FAMILIES))
        ref = type(refs)(*[np.asarray(x)[0] for x in refs])
        for ctl in ("anfc", "pid"):
            m = rollout(ctl, p.params(ctl), plants[0], ref, p.spec, cfg).metrics
            row = rows[(ctl, case)]
            for k in ("max_abs_e1", "rms_e1", "peak_abs_u", "tv_u"):
                assert row[k] == pytest.approx(float(m[k]), rel=1e-9, abs=1e-15), (ctl, case, k)


# ----------------------------------------------------------------------------- bad input

def _snapshot(d):
    out = {}
    for root, _, files in os.walk(d):
        for f in files:
            p = os.path.join(root, f)
            out[p] = open(p, "rb").read()
    return out


@pytest.mark.parametrize("extra, needle", [
    (["--n", "0"], "--n must be an integer > 0"),
    (["--families", "sine,square"], "unknown reference family 'square'"),
    (["--plants", "nominal,wobbly"], "unknown plant draw 'wobbly'"),
    (["--preset-anc", "/nonexistent/tuned.toml"], "cannot read preset file"),
    (["--plant-variation", "150"], "--plant-variation must be"),
    (["--seed", "6"], "different configuration"),  # resume with another configuration
    (["--chunk", "3"], "--chunk 3 differs"),
])
def test_bad_input_exit_2_results_untouched(small_run, capsys, extra, needle):
    before = _snapshot(small_run)
    args = ["compare", "--n", str(N), "--horizon", str(H), "--seed", "5", "--no-progress",
            "--out", small_run, "--resume"]
    rc = batch_cli.main(args + extra)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and needle in err[0] and err[0].startswith("anfc: error:")
    assert _snapshot(small_run) == before


def test_fresh_run_refuses_existing_results(small_run, capsys):
    before = _snapshot(small_run)
    rc = batch_cli.main(["compare", "--n", str(N), "--horizon", str(H), "--seed", "5", "--out", small_run])
    assert rc == 2 and "already holds results" in capsys.readouterr().err
    assert _snapshot(small_run) == before


def test_resume_of_finished_run_recomputes_nothing(small_run, capsys):
    before = open(os.path.join(small_run, "runs.csv")).read()
    rc = batch_cli.main(["compare", "--n", str(N), "--horizon", str(H), "--seed", "5", "--worst", "1",
                         "--no-progress", "--no-figures", "--out", small_run, "--resume"])
    assert rc == 0
    assert "3 of 3 chunks already done" in capsys.readouterr().err
    assert open(os.path.join(small_run, "runs.csv")).read() == before


def test_real_anfc_cli_and_cases_independent_of_n(small_run, tmp_path, capsys):
    """`anfc compare` through the main CLI; a case's row does not depend on N."""
    from anfc_jax import cli

    out = str(tmp_path / "n3")
    rc = cli.main(["compare", "--n", "3", "--horizon", str(H), "--chunk", "4", "--seed", "5", "--no-figures",
                   "--no-progress", "--out", out])
    assert rc == 0
    small = batch.read_csv(os.path.join(out, "runs.csv"))
    big = {(r["controller"], r["case"]): r for r in batch.read_csv(os.path.join(small_run, "runs.csv"))}
    assert len(small) == 9
    for r in small:
        assert r == big[(r["controller"], r["case"])]
    capsys.readouterr()
    assert cli.main(["compare", "--n", "-4", "--out", str(tmp_path / "bad")]) == 2
    assert "--n must be an integer > 0" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "bad")
