"""References from files (issue 16): reference = { kind = "file", path = ... } in [run]."""
import numpy as np
import pytest

from anfc_jax import cli
from anfc_jax.config import presets, run
from anfc_jax.ident import data
from anfc_jax.sim import ref_table, references
from anfc_jax.sim.rollout import rollout

A, P = 5.0, 3.0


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
    law = p.params("anfc")._replace(ff=0.0, adapt_gate=0.0, brake=0.0)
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
