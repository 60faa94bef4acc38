"""anfc sweep: TOML parsing, points, applying a point, an end-to-end grid with a heat map."""
import json
import os

import numpy as np
import pytest

from anfc_jax.cli import batch as batch_cli
from anfc_jax.config import presets
from anfc_jax.experiments import batch, families, sweep
from anfc_jax.sim.rollout import rollout


def _sw(params, **top):
    return sweep.from_dict({"params": params, **top})


def test_grid_points_product_order_and_log_range():
    sw = _sw({"plant.alpha": [0.01, 0.02], "anfc.k[0]": {"min": 1.0, "max": 100.0, "num": 3, "scale": "log"}})
    pts = sweep.points(sw)
    np.testing.assert_allclose(pts, [[0.01, 1], [0.01, 10], [0.01, 100], [0.02, 1], [0.02, 10], [0.02, 100]])


def test_random_points_deterministic_and_in_range():
    sw = _sw({"pid.kp": {"min": 10.0, "max": 1000.0, "scale": "log"}, "plant.deadzone": [0.0, 1.0]},
             mode="random", samples=200, seed=3)
    a, b = sweep.points(sw), sweep.points(sw)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (200, 2)
    assert np.all((a[:, 0] >= 10) & (a[:, 0] <= 1000)) and set(a[:, 1]) == {0.0, 1.0}
    # log-uniform: about half the points below the geometric mean 100
    assert 0.38 < np.mean(a[:, 0] < 100.0) < 0.62
    c = sweep.points(_sw({"pid.kp": {"min": 10.0, "max": 1000.0, "scale": "log"}, "plant.deadzone": [0.0, 1.0]},
                         mode="random", samples=200, seed=4))
    assert not np.array_equal(a, c)


def test_apply_reaches_the_right_presets():
    base = {c: presets.load("default") for c in ("anfc", "anc", "pid")}
    d = presets.load("default")
    sw = _sw({"anfc.k[0]": [7.0], "plant.alpha": [0.02], "pid.kp": [50.0], "anc.lam[1][2]": [99.0],
              "esn.rho": [0.5]})
    out = sweep.apply(base, sw, [7.0, 0.02, 50.0, 99.0, 0.5])
    assert out["anfc"].anfc.k == (7.0,) + d.anfc.k[1:]
    assert out["anc"].anfc.k == d.anfc.k and out["pid"].anfc.k == d.anfc.k
    for c in out:
        assert out[c].plant.alpha == 0.02
        assert out[c].plant.r == pytest.approx(d.plant.r * d.plant.alpha / 0.02)  # shape kept, r <= 2/alpha
    assert out["pid"].pid.kp == 50.0 and out["anfc"].pid.kp == d.pid.kp
    assert out["anc"].anc.lam[1][2] == 99.0 and out["anc"].anc.lam[1][1] == d.anc.lam[1][1]
    assert out["anc"].anc.lam[0][2] == d.anc.lam[0][2]
    assert out["anfc"].esn.rho == 0.5 and out["pid"].esn.rho == d.esn.rho
    zero = sweep.apply(base, _sw({"plant.alpha": [0.0]}), [0.0])  # no gap: r is left alone, no division by 0
    assert zero["anc"].plant.alpha == 0.0 and zero["anc"].plant.r == d.plant.r
    whole = sweep.apply(base, _sw({"anfc.phiinf": [0.05]}), [0.05])
    assert whole["anfc"].anfc.phiinf == (0.05,) * 4


def test_apply_equals_the_preset_toml_path():
    """Applying a point by replace gives the preset that the TOML path (presets.from_dict) builds."""
    d = presets.load("default")
    base = {c: d for c in ("anfc", "anc", "pid")}
    sw = _sw({"anfc.lam[2]": [50.0], "plant.alpha": [0.02], "model.J_l": [0.3], "esn.input_scale[1]": [0.2]})
    out = sweep.apply(base, sw, [50.0, 0.02, 0.3, 0.2])
    lam = [list(r) for r in d.anfc.lam]
    lam[2] = [50.0] * 4
    scale = list(d.esn.input_scale)
    scale[1] = 0.2
    want = presets.from_dict({"anfc": {"lam": lam}, "plant": {"alpha": 0.02, "r": d.plant.r * d.plant.alpha / 0.02},
                              "model": {"J_l": 0.3}, "esn": {"input_scale": scale}}, base=d)
    assert out["anfc"] == want
    assert out["pid"] == d.replace(plant=want.plant)  # PID sees only the truth plant


@pytest.mark.parametrize("d, needle", [
    ({"params": {"plant.foo": [1.0]}}, "unknown parameter name 'plant.foo'"),
    ({"params": {"ctrl.k": [1.0]}}, "unknown parameter name 'ctrl.k'"),
    ({"params": {"anc.phiinf": [1.0]}}, "unknown parameter name 'anc.phiinf'"),
    ({"params": {"anfc.k[4]": [1.0]}}, "index 4 out of range for anfc.k of shape (4,)"),
    ({"params": {"plant.alpha[0]": [1.0]}}, "scalar and takes no index"),
    ({"params": {"plant.alpha": {"min": 0.05, "max": 0.01, "num": 3}}}, "min must be < max"),
    ({"params": {"plant.alpha": {"min": 0.01, "max": 0.05}}}, "needs num"),
    ({"params": {"plant.alpha": {"min": 0.01, "max": 0.05, "num": 1}}}, "num must be an integer >= 2"),
    ({"params": {"plant.alpha": {"min": 0.01, "max": 0.05, "num": 3, "scale": "exp"}}}, "scale must be"),
    ({"params": {"plant.alpha": {"min": 0.0, "max": 0.05, "num": 3, "scale": "log"}}}, "needs min > 0"),
    ({"params": {"plant.alpha": {"min": 0.01, "max": 0.05, "step": 3}}}, "unknown key 'step'"),
    ({"params": {"plant.alpha": []}}, "list of values is empty"),
    ({"params": {"plant.alpha": ["big"]}}, "params.'plant.alpha'[0] must be a number, got 'big'"),
    ({"params": {"plant.alpha": [float("inf")]}}, "params.'plant.alpha'[0] must be finite, got inf"),
    ({"params": {"esn.n": [4, 8]}}, "unknown parameter name 'esn.n'"),
    ({"params": {"sim.h": [0.001]}}, "unknown parameter name 'sim.h'"),
    ({"params": {"plant.alpha": [0.01]}, "mode": "random"}, "random mode needs samples"),
    ({"params": {"plant.alpha": [0.01]}, "mode": "lattice"}, "mode must be"),
    ({"params": {"plant.alpha": [0.01]}, "n_ref": 3}, "unknown key 'n_ref'"),
    ({"params": {"plant.alpha": [0.01]}, "families": ["sine", "saw"]}, "unknown reference family 'saw'"),
    ({"params": {"plant.alpha": [0.01]}, "n_refs": 0}, "n_refs must be an integer >= 1"),
    ({"params": {}}, "at least one parameter"),
    ({"params": {"plant.alpha": [0.01]}, "metric": "violation_rate"}, "'violation_rate_runs' (share of runs) or"),
    ({"params": {"plant.alpha": [0.01]}, "metric": "max_e1"}, "metric must be one of"),
    ({"params": {"plant.alpha": [0.01]}, "controllers": ["anfc", "lqr"]}, "unknown controller 'lqr'"),
])
def test_bad_sweep_configs(d, needle):
    with pytest.raises(ValueError, match="sweep config") as exc:
        sweep.from_dict(d)
    assert needle in str(exc.value)


@pytest.mark.parametrize("params, needle", [
    ({"plant.alpha": [-0.01]}, "plant.alpha must be >= 0"),
    ({"plant.r": [300.0]}, "plant.r must be <= 2/alpha"),
])
def test_invalid_points_are_reported(params, needle):
    with pytest.raises(ValueError, match="sweep point") as exc:
        sweep.resolve(_sw(params))
    assert needle in str(exc.value)


# horizon, families and shard width (chunk 3 -> shards of 8) of tests/test_multiprocess.py's compare
# (--horizon 0.2, --families sine,p2p, --chunk 2, nominal and perturbed plants: the same static
# structure as these points' plants): this sweep's ANFC and PID programs are that compare's, which
# its subprocesses have written to the session's compilation cache, loaded here instead of compiled
CONFIG = """
controllers = ["anfc", "pid"]
n_refs = 2
horizon = 0.2
families = ["sine", "p2p"]
seed = 2
[params]
"anfc.k[0]" = [0.8, 3.0]
"plant.alpha" = {min = 0.01, max = 0.02, num = 2}
"""


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    cfg = d / "sweep.toml"
    cfg.write_text(CONFIG)
    out = str(d / "out")
    assert batch_cli.main(["sweep", "--config", str(cfg), "--out", out, "--chunk", "3", "--no-progress"]) == 0
    return str(cfg), out


@pytest.mark.slow
def test_sweep_end_to_end(sweep_run):
    cfg, out = sweep_run
    rows = batch.read_csv(os.path.join(out, "runs.csv"))
    assert len(rows) == 2 * 4 * 2  # controllers × points × references
    with open(os.path.join(out, "summary.json")) as fh:
        s = json.load(fh)
    assert s["params"] == ["anfc.k[0]", "plant.alpha"] and len(s["points"]) == 4
    assert [p["values"] for p in s["points"]][1] == {"anfc.k[0]": 0.8, "plant.alpha": 0.02}
    import matplotlib.image as mpimg
    img = mpimg.imread(os.path.join(out, "heatmap.png"))
    assert img.shape[1] > 2 * img.shape[0] > 300  # two heat maps side by side (anfc, pid)
    assert s["metric"] == "violation_rate_runs"
    for e in s["points"]:
        for c in ("anfc", "pid"):
            rs = [r for r in rows if r["point"] == e["point"] and r["controller"] == c]
            assert e[c]["violation_rate_runs"] == np.mean([r["violation_fraction"] > 0 or r["diverged"] for r in rs])
            assert e[c]["max_abs_e1_max"] == max(r["max_abs_e1"] for r in rs)
    by = {(r["controller"], r["point"], r["ref"]): r for r in rows}
    # PID does not see anfc.k[0]: equal rows; ANFC does: different rows
    assert by[("pid", 0, 0)]["max_abs_e1"] == pytest.approx(by[("pid", 2, 0)]["max_abs_e1"], rel=1e-12)
    assert by[("anfc", 0, 0)]["max_abs_e1"] != pytest.approx(by[("anfc", 2, 0)]["max_abs_e1"], rel=1e-3)
    # a row equals a direct rollout with the point's parameters
    p = presets.load("default")
    dsc = p.params("anfc")
    dsc = dsc._replace(k=np.array([3.0, *np.asarray(dsc.k)[1:]]))
    plant = p.plant._replace(alpha=0.02, r=p.plant.r * p.plant.alpha / 0.02)
    refs, _ = families.generate([1], ("sine", "p2p"), 2, 0.2, p.ramp)
    ref = type(refs)(*[np.asarray(x)[0] for x in refs])
    m = rollout("anfc", dsc, plant, ref, p.spec, p.sim.replace(horizon=0.2, transient=0.1, record=False)).metrics
    row = by[("anfc", 3, 1)]
    assert row["plant.alpha"] == 0.02 and row["anfc.k[0]"] == 3.0
    assert row["max_abs_e1"] == pytest.approx(float(m["max_abs_e1"]), rel=1e-9)
    assert row["tv_u"] == pytest.approx(float(m["tv_u"]), rel=1e-9)


@pytest.mark.slow
def test_sweep_bad_input_exit_2(sweep_run, tmp_path, capsys):
    cfg, out = sweep_run
    before = open(os.path.join(out, "runs.csv")).read()
    changed = tmp_path / "changed.toml"
    changed.write_text(CONFIG.replace("[0.8, 3.0]", "[0.8, 4.0]"))
    bad = tmp_path / "bad.toml"
    bad.write_text(CONFIG.replace('"plant.alpha"', '"plant.alfa"'))
    for args, needle in ((["--config", str(changed), "--resume"], "different configuration"),
                         (["--config", str(bad), "--resume"], "unknown parameter name 'plant.alfa'"),
                         (["--config", str(tmp_path / "missing.toml")], "cannot read sweep config"),
                         (["--config", cfg], "already holds results")):
        rc = batch_cli.main(["sweep", *args, "--out", out, "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0], (args, err)
    assert open(os.path.join(out, "runs.csv")).read() == before


def test_heat_map_panels_share_one_colour_scale_valid_for_the_metric(tmp_path):
    """Equal values get equal colours in every controller's panel, and a scale with no spread
    stays within the metric's values (a rate of 0 everywhere: 0 to 1, not -0.1 to 0.1)."""
    from anfc_jax.experiments import figures, stats

    zeros = {c: np.zeros((2, 3)) for c in ("anfc", "anc", "pid")}
    painted = figures.heatmap_figure("a", [1, 2, 3], "b", [1, 2], zeros, "rate", str(tmp_path / "h.png"),
                                     bounds=stats.BOUNDS["violation_rate_runs"])
    for c in ("anc", "pid"):
        np.testing.assert_array_equal(painted[c], painted["anfc"])
    assert figures.color_limits(np.zeros(6), stats.BOUNDS["violation_rate_runs"]) == (0.0, 1.0)
    assert figures.color_limits(np.zeros(4), stats.BOUNDS["diverged"]) == (0.0, 2.0)
    assert figures.color_limits([0.003, 0.003, np.nan], stats.BOUNDS["max_abs_e1_p95"]) == pytest.approx((0.0027, 0.0033))
    assert figures.color_limits([0.2, np.nan, 0.05, 0.1], stats.BOUNDS["violation_rate_runs"]) == (0.05, 0.2)
    spread = {"anfc": np.array([[0.0, 0.5]]), "pid": np.array([[0.5, 1.0]])}
    painted = figures.heatmap_figure("a", [1, 2], "b", [1], spread, "rate", str(tmp_path / "s.png"), bounds=(0, 1))
    np.testing.assert_array_equal(painted["anfc"][0, 1], painted["pid"][0, 0])  # 0.5 in both panels
