"""anfc compare: plant draws, statistics, a small end-to-end run, bad input."""
import json
import os

import numpy as np
import pytest

from anfc_jax.cli import batch as batch_cli
from anfc_jax.config import presets
from anfc_jax.experiments import batch, compare, families, plant_draws, stats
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

def test_breakdown_and_worst_cases():
    rows = []
    for j, (e, vf, div) in enumerate([(0.01, 0.0, 0), (0.02, 0.1, 0), (0.04, 0.0, 0), (None, 0.9, 1)]):
        rows.append({"controller": "pid", "case": j, "max_abs_e1": e, "violation_fraction": vf, "diverged": div,
                     "violated": int(vf > 0 or div), "family": "sine" if j < 2 else "p2p"})
    assert stats.violation_rate_by(rows, ("pid",), "family") == {"pid": {"p2p": 0.5, "sine": 0.5}}
    assert compare.worst_cases(rows, "pid", 2) == [3, 2]  # diverged first (its max|e1| undefined), then max|e1|


# ----------------------------------------------------------------------------- end to end

# N = 10 cases in 2 chunks of 5: each chunk holds every family (one static structure, so one
# compiled program per controller for both chunks)
N, H, CHUNK = 10, 0.5, 5


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("cmp") / "out")
    rc = batch_cli.main(["compare", "--n", str(N), "--horizon", str(H), "--chunk", str(CHUNK), "--seed", "5",
                         "--worst", "1", "--no-progress", "--out", out])
    assert rc == 0
    return out


def _hand_summary(rs):
    """compare's summary of one controller's rows, computed here from the definitions."""
    live = [r for r in rs if r["diverged"] == 0]
    col = lambda k: np.array([r[k] for r in live], float)
    return {
        "violation_rate_runs": np.mean([r["violation_fraction"] > 0 or r["diverged"] == 1 for r in rs]),
        "violation_share_samples": np.mean([r["violation_fraction"] for r in rs]),
        "max_abs_e1_p50": np.percentile(col("max_abs_e1"), 50),
        "max_abs_e1_p95": np.percentile(col("max_abs_e1"), 95),
        "max_abs_e1_max": col("max_abs_e1").max(),
        "max_abs_e1_after_p95": np.percentile(col("max_abs_e1_after"), 95),
        "rms_e1_mean": col("rms_e1").mean(), "peak_abs_u_max": col("peak_abs_u").max(),
        "tv_u_mean": col("tv_u").mean(), "rms_du_mean": col("rms_du").mean(),
        "diverged": sum(r["diverged"] for r in rs),
    }


@pytest.mark.slow
def test_compare_writes_table_rows_and_figures(small_run):
    out = small_run
    rows = batch.read_csv(os.path.join(out, "runs.csv"))
    assert len(rows) == 3 * N
    assert [(r["controller"], r["case"]) for r in rows] == [(c, i) for c in ("anfc", "anc", "pid") for i in range(N)]
    assert {r["family"] for r in rows} == set(families.FAMILIES)
    with open(os.path.join(out, "summary.json")) as fh:
        summary = json.load(fh)
    assert list(summary) == ["anfc", "anc", "pid"]
    for ctl, s in summary.items():
        assert list(s) == list(stats.SUMMARY_KEYS)
        hand = _hand_summary([r for r in rows if r["controller"] == ctl])
        for k, v in hand.items():
            assert s[k] == pytest.approx(float(v), rel=1e-12, abs=0), (ctl, k)
    phiinf1 = presets.load("default").spec.phiinf[0]
    for r in rows:
        assert r["violated"] == int(r["violation_fraction"] > 0 or r["diverged"] == 1)
        assert r["max_abs_e1_over_phiinf1"] == pytest.approx(r["max_abs_e1"] / phiinf1, rel=1e-12)
        assert r["u_req_over_umax"] == pytest.approx(r["u_req"] / 30.0, rel=1e-12)
    per_case = {}
    for r in rows:  # a property of (reference, plant), the same for every controller
        per_case.setdefault(r["case"], set()).add(r["u_req"])
    assert all(len(v) == 1 for v in per_case.values())
    md = open(os.path.join(out, "summary.md")).read()
    assert "| ANFC |" in md and "violation rate (runs)" in md and "bandlimited" in md and "u_req/u_max" in md
    with open(os.path.join(out, "summary.csv")) as fh:
        assert fh.readline().strip() == "controller," + ",".join(stats.SUMMARY_KEYS)
    import matplotlib.image as mpimg
    for fig in ("cdf_max_e1.png", "violation_rate.png", "worst_trajectories.png"):
        img = mpimg.imread(os.path.join(out, fig))
        assert img.shape[0] > 200 and img.shape[1] > 300, fig
        assert np.ptp(img[..., :3]) > 0.5, fig  # something drawn, not a blank canvas


def test_cdf_figure_draws_the_rows(tmp_path):
    """One curve per (panel, controller) with the sorted ratios; undefined runs keep it below 1."""
    from anfc_jax.experiments import figures
    rows = [{"controller": c, "case": j, "max_abs_e1": v, "max_abs_e1_after": a, "diverged": d, "violated": d}
            for c, vals in (("anfc", [(0.03, 0.01, 0), (0.01, 0.02, 0)]), ("pid", [(0.2, None, 1), (0.1, 0.05, 0)]))
            for j, (v, a, d) in enumerate(vals)]
    curves = figures.cdf_figure(rows, ("anfc", "pid"), 0.01, 0.1, str(tmp_path / "c.png"), transient=1.0)
    got = {(k, c): (list(x), list(y)) for k, c, x, y in curves}
    assert set(got) == {(k, c) for k in ("max_abs_e1", "max_abs_e1_after") for c in ("anfc", "pid")}
    assert got[("max_abs_e1", "anfc")][0] == pytest.approx([1.0, 3.0])
    assert got[("max_abs_e1_after", "pid")] == (pytest.approx([5.0]), pytest.approx([0.5]))


@pytest.mark.slow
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
        # the plant's numbers as arrays (as compare passes them): the nominal draw holds Python floats, the
        # perturbed one NumPy scalars, which jax would trace as different (weak/strong) types and compile twice
        plant = type(plants[0])(*[np.asarray(x, float) for x in plants[0]])
        for ctl in ("anfc", "pid"):
            m = rollout(ctl, p.params(ctl), plant, ref, p.spec, cfg).metrics
            row = rows[(ctl, case)]
            for k in ("max_abs_e1", "rms_e1", "peak_abs_u", "tv_u", "rms_du"):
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
    (["--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["--ramp", "-0.5"], "--ramp must be >= 0 (0 = raw references), got -0.5"),
    (["--chunk", "0"], "--chunk must be an integer > 0, got 0"),
    (["--families", "sine,square"], "unknown reference family 'square'"),
    (["--plants", "nominal,wobbly"], "unknown plant draw 'wobbly'"),
    (["--preset-anc", "/nonexistent/tuned.toml"], "cannot read preset file"),
    (["--plant-variation", "150"], "--plant-variation must be"),
])
def test_bad_options_exit_2_and_write_nothing(tmp_path, capsys, extra, needle):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier result")
    rc = batch_cli.main(["compare", "--n", str(N), "--horizon", str(H), "--no-progress", "--out", str(out), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and needle in err[0] and err[0].startswith("anfc: error:"), err
    assert sorted(os.listdir(out)) == ["keep.txt"]


@pytest.mark.slow
@pytest.mark.parametrize("extra, needle", [
    (["--seed", "6"], "different configuration"),  # resume with another configuration
    (["--chunk", "3"], "--chunk 3 differs"),
    (["--families", "sine,square"], "unknown reference family 'square'"),  # checked before the stored run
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


@pytest.mark.slow
def test_fresh_run_refuses_existing_results(small_run, capsys):
    before = _snapshot(small_run)
    rc = batch_cli.main(["compare", "--n", str(N), "--horizon", str(H), "--seed", "5", "--out", small_run])
    assert rc == 2 and "already holds results" in capsys.readouterr().err
    assert _snapshot(small_run) == before


@pytest.mark.slow
def test_resume_of_finished_run_recomputes_nothing(small_run, capsys):
    before = open(os.path.join(small_run, "runs.csv")).read()
    rc = batch_cli.main(["compare", "--n", str(N), "--horizon", str(H), "--seed", "5", "--worst", "1",
                         "--no-progress", "--no-figures", "--out", small_run, "--resume"])
    assert rc == 0
    assert f"{-(-N // CHUNK)} of {-(-N // CHUNK)} chunks already done" in capsys.readouterr().err
    assert open(os.path.join(small_run, "runs.csv")).read() == before


@pytest.mark.slow
def test_real_anfc_cli_and_cases_independent_of_n(small_run, tmp_path, capsys):
    """`anfc compare` through the main CLI; a case's row does not depend on N. N = 4 in one chunk of 4:
    shards of the width of small_run's (8) and, with the chirp case 3 in it, the same static structure, so
    small_run's compiled programs (that the narrowed structure gives the same bits is
    test_core's test_plant_structure_drops_only_zero_terms_bitwise)."""
    from anfc_jax import cli

    out = str(tmp_path / "n4")
    rc = cli.main(["compare", "--n", "4", "--horizon", str(H), "--chunk", "4", "--seed", "5", "--no-figures",
                   "--no-progress", "--out", out])
    assert rc == 0
    small = batch.read_csv(os.path.join(out, "runs.csv"))
    big = {(r["controller"], r["case"]): r for r in batch.read_csv(os.path.join(small_run, "runs.csv"))}
    assert len(small) == 3 * 4
    for r in small:
        assert r == big[(r["controller"], r["case"])]
    capsys.readouterr()
    assert cli.main(["compare", "--n", "-4", "--out", str(tmp_path / "bad")]) == 2
    assert "--n must be an integer > 0" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "bad")
