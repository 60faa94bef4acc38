"""References from files (issue 16): reference = { kind = "file", path = ... } in [run]."""
import numpy as np
import pytest

from anfc_jax import cli
from anfc_jax.config import presets, run
from anfc_jax.ident import data
from anfc_jax.sim import ref_table, references
from anfc_jax.sim.rollout import rollout

A, P = 5.0, 3.0
CMP_H, CMP_SEED = 0.5, 5  # the compares' horizon (s) and seed: tests/test_compare.py's H and --seed


def _sine_cols(T=3.0, h=1e-3, derivative=True):
    t = np.arange(int(round(T / h)) + 1) * h
    cols = {"t": t, "x_d": A * np.sin(2 * np.pi * t / P)}
    if derivative:
        cols["xd_dot"] = A * 2 * np.pi / P * np.cos(2 * np.pi * t / P)
        cols["xd_ddot"] = -A * (2 * np.pi / P) ** 2 * np.sin(2 * np.pi * t / P)
    return cols


def test_table_interpolates_between_and_on_the_grid():
    """Cubic Hermite: exact on the grid, O(step⁴) between (a 10 ms table read at 1 ms)."""
    tr = ref_table.from_columns(_sine_cols(h=1e-2), "x")
    tq = np.linspace(0.0, 3.0, 3001)
    x, v = (np.asarray(a) for a in references.value_and_derivative(tr, tq))
    w = 2 * np.pi / P
    assert np.max(np.abs(x - A * np.sin(w * tq))) < 2e-7  # Hermite bound A·w⁴·dt⁴/384 = 2.5e-9; linear: 2.7e-4
    assert np.max(np.abs(v - A * w * np.cos(w * tq))) < 2e-5
    x0, _ = references.value_and_derivative(tr, 3.5)  # after the end: held
    assert float(x0) == pytest.approx(A * np.sin(w * 3.0), abs=1e-12)


def test_spline_derivative_when_the_file_has_none():
    tr = ref_table.from_columns(_sine_cols(derivative=False), "x")
    w = 2 * np.pi / P
    t = tr.t0 + tr.dt * np.arange(len(tr.x))
    err = np.abs(tr.xdot - A * w * np.cos(w * t))
    assert np.max(err[100:-100]) < 1e-4 and np.max(err) < 5e-4  # ends: 8e-5 here; 2.9e-3 without the cubic extension


def test_second_derivative_and_a_missing_scipy(monkeypatch):
    """order=2 gives ẍ_d (the exact feed-forward of the default law reads it) from the Hermite
    cubic; without scipy, a file that needs the spline is refused with what to do."""
    tr = ref_table.from_columns(_sine_cols(h=1e-2), "x")
    tq = np.linspace(0.5, 2.5, 2001)
    w = 2 * np.pi / P
    x, v, a = (np.asarray(q) for q in references.split_value_and_derivative(references.split(tr), tq, order=2))
    x1, v1 = (np.asarray(q) for q in references.value_and_derivative(tr, tq))
    assert np.array_equal(x, x1) and np.array_equal(v, v1)
    assert np.max(np.abs(a + A * w * w * np.sin(w * tq))) < 2e-2 * A * w * w  # piecewise linear ẍ: O(dt²·w⁴)
    import sys
    monkeypatch.setitem(sys.modules, "scipy", None)
    with pytest.raises(ValueError, match="run.reference.path: a reference file without an xd_dot column.*pip install scipy"):
        ref_table.from_columns(_sine_cols(derivative=False), "run.reference.path")
    assert ref_table.from_columns(_sine_cols(), "x").dt == pytest.approx(1e-3)  # with xd_dot on a grid: no scipy


@pytest.mark.parametrize("mutate, message", [
    (lambda c: c.pop("x_d"), "column 'x_d' is missing"),
    (lambda c: c["t"].__setitem__(10, c["t"][9]), "column 't' row 11: t = "),
    (lambda c: c["x_d"].__setitem__(20, np.nan), "column 'x_d' row 21: nan is not a finite number"),
])
def test_bad_reference_file_names_column_and_row(mutate, message):
    cols = _sine_cols()
    mutate(cols)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        ref_table.from_columns(cols, "run.reference.path 'x.csv'")


def test_file_shorter_than_the_horizon_exits_2(tmp_path, capsys):
    f = tmp_path / "x_d.csv"
    f.write_text(data.csv_text(_sine_cols(T=1.0)))
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'[run]\ncontroller = "anfc"\nreference = {{ kind = "file", path = "{f}" }}\n')
    out = tmp_path / "out"
    assert cli.main(["simulate", "--config", str(cfg), "--horizon", "3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "the reference file ends at t = 1 s, before the horizon" in err and not out.exists()


@pytest.mark.slow
def test_file_reference_reproduces_the_analytic_sine_run(tmp_path):
    """The raw sine as a file (with its derivatives: the same run to rounding; without: the smoothing
    spline's ẋ_d: within 1e-3 rad at the start, where its end effect acts, and 1e-6 after 2 s).

    Run with the printed law's continuous switches (CTD feed-forward, no adaptation gate, no
    braking curve): the default law's gate and recovery switch turn rounding-level differences
    of x_d into 1e-6 rad (measured 7.9e-7 with exact ẍ_d from the file), which would hide the
    interpolation error this test measures; ẍ_d itself is checked in
    test_second_derivative_and_a_missing_scipy."""
    p = presets.get("default")
    p = p.replace(sim=p.sim.replace(horizon=3.0))
    law = p.params("anfc")._replace(ff=0.0, adapt_gate=0.0, brake=0.0, inner_floor=0.0, brake_ahead=0.0)
    ana = rollout("anfc", law, p.plant, references.sine(A, P, ramp=0.0), p.spec, p.sim)
    xa = np.asarray(ana.record.x)
    for derivative, tol_all, tol_late in ((True, 1e-6, 1e-7), (False, 1e-3, 1e-6)):  # measured 1.3e-8; 1.1e-4, 2.7e-8
        f = tmp_path / f"x_d_{derivative}.csv"
        f.write_text(data.csv_text(_sine_cols(derivative=derivative), fmt="%.17g"))
        spec = run.parse_run({"reference": {"kind": "file", "path": str(f)}})
        res = rollout("anfc", law, p.plant, spec.ref(p.ramp), p.spec, p.sim)
        d = np.max(np.abs(np.asarray(res.record.x) - xa), axis=1)
        assert np.max(d) < tol_all and np.max(d[2000:]) < tol_late, (derivative, np.max(d), np.max(d[2000:]))
        assert float(res.metrics["max_abs_e1_after"]) == pytest.approx(float(ana.metrics["max_abs_e1_after"]),
                                                                        rel=1e-4)


# ------------------------------------------------------------- anfc compare / anfc-tune --reference-file

def _family_sine_file(path, T, h, seed=0):
    """Case 0 of the sine family (default preset's limits and ramp-in) as a file on a grid of step h, with
    its exact derivatives; returns the reference."""
    import jax

    from anfc_jax.experiments import families

    pre = presets.get("default")
    refs, _ = families.generate([0], ("sine",), seed, T, pre.ramp, families.limits_of(pre))
    one = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], refs)
    t = np.arange(int(round(T / h)) + 1) * h
    x, v, a = (np.asarray(q) for q in references.value_and_derivatives(one, t))
    path.write_text(data.csv_text({"t": t, "x_d": x, "xd_dot": v, "xd_ddot": a}, fmt="%.17g"))
    return one


def _rest_cols(T=3.0, h=1e-2, A0=0.1):
    """x_d = A0·(1 − cos ωt): starts at rest inside every funnel of the default preset."""
    t = np.arange(int(round(T / h)) + 1) * h
    w = 2 * np.pi / P
    return {"t": t, "x_d": A0 * (1 - np.cos(w * t)), "xd_dot": A0 * w * np.sin(w * t),
            "xd_ddot": A0 * w * w * np.cos(w * t)}


def test_compare_cases_run_the_file(tmp_path):
    """With a reference file, case i is (the file, plant draw i of one "family"): the table stacked per
    case and cut to the horizon, family 'file', the plant kinds cycling with i; the fingerprint holds
    the table's digest."""
    from anfc_jax.experiments import compare

    f = tmp_path / "x_d.csv"
    cols = _rest_cols()
    f.write_text(data.csv_text(cols))
    r = compare.resolve(compare.CompareConfig(n=4, horizon=1.0, reference_file=str(f)))
    refs, plants, meta = compare.case_inputs(r, np.arange(4))
    assert isinstance(refs, ref_table.TableRef) and refs.x.shape == (4, 103)  # 1 s of a 10 ms grid + 3 points
    np.testing.assert_array_equal(refs.x[3], r.table.x[:103])
    assert [m["family"] for m in meta] == ["file"] * 4
    assert [m["plant_kind"] for m in meta] == list(compare.plant_draws.PLANT_KINDS[:4])
    d = compare.config_dict(r)
    assert d["reference_file"] == {"path": str(f), "sha256": ref_table.digest(r.table)}
    f.write_text(data.csv_text({**cols, "x_d": 1.01 * cols["x_d"]}))
    r2 = compare.resolve(compare.CompareConfig(n=4, horizon=1.0, reference_file=str(f)))
    assert compare.config_dict(r2)["reference_file"]["sha256"] != d["reference_file"]["sha256"]


def test_trim_keeps_every_value_up_to_the_horizon():
    tr = ref_table.from_columns(_sine_cols(T=3.0, h=1e-2), "x")
    cut = ref_table.trim(tr, 1.0)
    tq = np.linspace(0.0, 1.01, 1011)
    for a, b in zip(references.value_and_derivatives(tr, tq), references.value_and_derivatives(cut, tq)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _bad_files(tmp_path):
    short = tmp_path / "short.csv"
    short.write_text(data.csv_text(_sine_cols(T=0.5)))
    nan = tmp_path / "nan.csv"
    cols = _sine_cols(T=3.0)
    cols["x_d"][20] = np.nan
    nan.write_text(data.csv_text(cols))
    off = tmp_path / "off.csv"  # starts 1 rad away from the plant at rest: outside ANFC's first funnel
    off.write_text(data.csv_text({**_sine_cols(T=3.0), "x_d": 1.0 + _sine_cols(T=3.0)["x_d"]}))
    return [(short, "the reference file ends at t = 0.5 s, before the horizon"),
            (nan, "column 'x_d' row 21: nan is not a finite number"),
            (off, "x_d(0) = 1 rad with the plant at rest: initial error e1(0)"),
            (tmp_path / "none.csv", "none.csv")]


def test_compare_bad_reference_file_exits_2_writing_nothing(tmp_path, capsys):
    from anfc_jax.cli import batch as batch_cli

    good = tmp_path / "good.csv"
    good.write_text(data.csv_text(_sine_cols(T=3.0)))
    cases = [([str(f)], msg) for f, msg in _bad_files(tmp_path)]
    cases.append(([str(good), "--families", "sine"], "--families does not apply with --reference-file"))
    cases.append(([str(good), "--demand", "1.5"], "--demand does not apply with --reference-file"))
    for extra, msg in cases:
        out = tmp_path / "out"
        argv = ["compare", "--n", "2", "--horizon", "1", "--out", str(out), "--reference-file", *extra]
        assert batch_cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("anfc: error: ") and msg in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


def test_tune_bad_reference_file_exits_2_writing_nothing(tmp_path, capsys):
    from tuning import cli as tune_cli

    good = tmp_path / "good.csv"
    good.write_text(data.csv_text(_sine_cols(T=3.0)))
    base = ["--controller", "anfc", "--horizon", "1", "--val-horizon", "1", "--holdout-horizon", "1"]
    cases = [(base + ["--reference-file", str(f)], msg) for f, msg in _bad_files(tmp_path)]
    cases.append((base[:-1] + ["5", "--reference-file", str(good)],
                  "before the horizon --holdout-horizon (default: the preset's sim.horizon) = 5 s"))
    cases.append((base + ["--reference-file", str(good), "--families", "sine"], "--families does not apply"))
    for argv, msg in cases:
        out = tmp_path / "out"
        assert tune_cli.main(argv + ["--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("anfc-tune: error: ") and msg in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


@pytest.mark.slow
def test_compare_file_reproduces_the_analytic_family_sine(tmp_path):
    """Case 0 of the sine family written on a 5 ms grid (with its derivatives): ``anfc compare
    --reference-file`` gives case 0's metrics of the analytic run (the default families: case 0 is
    the sine) for all three controllers to the Hermite interpolation's accuracy, and case 1 runs
    the file on plant draw 1 (a perturbed plant: the kinds cycle with i, one "family").

    The analytic run is tests/test_compare.py's (horizon 0.5 s, seed 5, one chunk of 4 cases with
    the chirp case 3, shards of 8): the same static structure and programs as its compares, which
    the session's compilation cache holds for whichever of the two files runs second."""
    import csv

    from anfc_jax.cli import batch as batch_cli
    from anfc_jax.experiments import plant_draws

    f = tmp_path / "x_d.csv"
    _family_sine_file(f, T=CMP_H, h=5e-3, seed=CMP_SEED)
    common = ["compare", "--horizon", str(CMP_H), "--seed", str(CMP_SEED), "--no-figures", "--no-progress"]
    assert batch_cli.main(common + ["--n", "4", "--chunk", "4", "--out", str(tmp_path / "a")]) == 0
    assert batch_cli.main(common + ["--n", "2", "--reference-file", str(f), "--out", str(tmp_path / "f")]) == 0
    rows = {d: {(r["controller"], r["case"]): r for r in csv.DictReader(open(tmp_path / d / "runs.csv"))}
            for d in ("a", "f")}
    pre = presets.get("default")
    (draw1,), (kind1,) = plant_draws.generate([1], plant_draws.PLANT_KINDS, pre.plant, 20.0, CMP_SEED, CMP_H)
    for ctl in ("anfc", "anc", "pid"):
        a, b = rows["a"][(ctl, "0")], rows["f"][(ctl, "0")]
        assert (a["family"], b["family"], a["plant_kind"], b["plant_kind"]) == ("sine", "file", "nominal", "nominal")
        # measured: the e1 figures within 5e-7, the torque figures within 7e-5 (ẍ_d, piecewise linear
        # between the 5 ms grid points, drives the feed-forward; on a 1 ms grid all agree to 1e-11)
        for key, rel in (("max_abs_e1", 2e-6), ("rms_e1", 2e-6), ("max_abs_e1_after", 2e-6), ("tv_u", 3e-4),
                         ("rms_du", 3e-4), ("peak_abs_u", 3e-4), ("u_req", 3e-4)):
            assert float(b[key]) == pytest.approx(float(a[key]), rel=rel), (ctl, key)
        assert float(a["max_abs_e1"]) > 1e-3  # a run that tracks something
        b1 = rows["f"][(ctl, "1")]
        assert b1["plant_kind"] == kind1 == "perturbed" and float(b1["J_l"]) == draw1.J_l != pre.plant.J_l


@pytest.mark.slow
def test_tune_runs_a_tiny_job_on_a_file_reference(tmp_path):
    import json

    from tuning import cli as tune_cli

    f = tmp_path / "x_d.csv"
    _family_sine_file(f, T=1.0, h=1e-3)
    out = tmp_path / "out"
    argv = ["--reference-file", str(f), "--controller", "pid", "--steps", "2", "--batch", "2", "--val-n", "2",
            "--val-every", "1", "--horizon", "0.5", "--val-horizon", "1", "--holdout", "2",
            "--holdout-horizon", "1", "--no-figures", "--quiet", "--out", str(out)]
    assert tune_cli.main(argv) == 0
    h = json.loads((out / "history.json").read_text())
    assert h["config"]["reference_file"]["path"] == str(f) and len(h["config"]["reference_file"]["sha256"]) == 64
    assert (out / "tuned.toml").exists() and h["holdout"]
