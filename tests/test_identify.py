"""anfc excite / anfc identify (issue 16): recovery, the loss gradient, identifiability flags, bad data."""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax import cli
from anfc_jax.config import presets
from anfc_jax.config.spec import SensorSpec
from anfc_jax.ident import data, excite, fit, model, record

REALISTIC = SensorSpec(encoder_counts_load=64000, encoder_counts_motor=64000, noise_load=2e-5, noise_motor=2e-5,
                       speed="observer", observer_bw=320.0, delay=1, seed=11)


def _servo(name="light"):
    return presets.get(name).replace(sensor=REALISTIC)


def _guess(truth, seed=0, spread=0.5):
    """The truth's [model] and fitted [plant] fields each off by a seeded factor in e^±spread."""
    return model.perturbed(truth, seed, spread)


def _recording(truth, guess, duration, seed=0):
    ex = excite.design(guess, duration=duration, seed=seed)
    rec, info = record.simulate(truth, ex.u)
    return rec, info


SHORT = 3.0  # s: the record of the fits below


def _short_segment():
    """s: the segment of the recovery fit (auto_segment of its guess, 38 samples), which the α fits
    use too: fits of one record length, segment length and plant structure run one compiled
    residual program and one state-JVP program (the plant is a traced argument of both)."""
    return fit.auto_segment(_guess(_servo("light")).model, _servo("light").sim.h)


@pytest.fixture(scope="module")
def short_recording():
    """light, realistic sensor with seeded noise, 3 s designed from a guess off by up to 1.6×:
    (truth, guess, recording)."""
    truth = _servo("light")
    guess = _guess(truth)
    rec, _ = _recording(truth, guess, SHORT)
    return truth, guess, rec


@pytest.mark.slow
def test_recovery_on_a_short_recording(short_recording):
    """light, realistic sensor with seeded noise, 3 s designed from a guess off by up to 1.6×."""
    truth, guess, rec = short_recording
    res, pb = fit.run(guess, rec, fit.FitOptions(progress=False))
    v, p = res.values, truth.plant
    rel = lambda a, b: abs(a / b - 1)
    for n in ("J_m", "J_l", "k", "Fc_m", "Fc_l"):
        assert rel(v[n], getattr(p, n)) < 0.05, (n, v[n], getattr(p, n))
    assert rel(v["b_m"] + v["b_l"], p.b_m + p.b_l) < 0.05
    assert rel(v["alpha"], p.alpha) < 0.2 or "alpha" in res.flags
    # the fit beats its start by far, and predicts the held-out part as well as the true model (≤ 2×)
    start = {n: getattr(guess.model, n) if n in model.MODEL_FIELDS else getattr(guess.plant, n) for n in res.names}
    assert max(rel(start[n], getattr(p, n)) for n in ("J_m", "k")) > 0.2
    true_ho = fit.heldout(fit.Eval(pb, plant=p))["fitted_states"]
    for c in ("theta_l", "theta_m"):
        assert res.channels["heldout"]["fitted_states"][c]["rms"] <= 2 * true_ho[c]["rms"]
    # identified.toml: [model] takes the fit, its backlash too where the model has one (derivation §4g)
    from anfc_jax.ident import report
    ip = report.identified_preset(guess, res, "test")
    assert ip.model.J_m == v["J_m"] and ip.model.k == v["k"] and ip.plant.alpha == v["alpha"]
    assert guess.model.alpha == 0.0 and ip.model.alpha == 0.0  # off in the guess: stays off
    on = report.identified_preset(guess.replace(model=guess.model._replace(alpha=float(guess.plant.alpha))), res, "t")
    assert (on.model.alpha, on.model.r) == (on.plant.alpha, on.plant.r) == (ip.plant.alpha, ip.plant.r)


@pytest.fixture(scope="module")
def gradient_point(short_recording):
    """The problem of the recovery fit on its held-out segments (its setup and segment shapes: the
    residual and state-JVP programs are the fit's, the 15 held-out segments running padded to the
    63 training segments; speeds through the speed estimator included; the reverse-mode program is
    of the 15 segments, that of the 63 compiles about twice as long), a point a few % off the truth
    (g) with seeded state corrections D, and the reverse-mode gradient of the fit loss there (one compiled reverse-mode
    program for both gradient tests)."""
    truth, guess, rec = short_recording
    pb = fit.prepare(guess, rec, fit.FitOptions(progress=False))
    seg, space = pb.test, pb.setup.space
    assert pb.setup.speed_cfg is not None and seg.V is not None  # the speed residuals are in the loss
    rng = np.random.default_rng(3)
    g_true = np.append(space.theta_of([getattr(truth.plant, n) for n in space.names]), 0.0)
    g = jnp.asarray(g_true + rng.normal(0, 0.05, space.n + 1))  # parameters a few % off the truth
    D = jnp.asarray(rng.normal(0, 0.5, (seg.U.shape[0], 4)))
    loss = lambda g, D: model.loss(pb.setup, g, D, seg, pb.sc, pb.sp)
    v, (gg, gD) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(g, D)
    return pb, seg, g, D, v, gg, gD


@pytest.mark.slow  # compiling the reverse-mode gradient of the scanned RK4 alone takes 12-30 s here
def test_loss_gradient_matches_finite_differences(gradient_point):
    pb, seg, g, D, v, gg, gD = gradient_point
    ev = fit.Eval(pb)

    def f(g, D):  # the fit loss, mean Huber of the normalised residuals, from the fit's residual program
        ev.g = g
        return jnp.mean(model.huber(ev.res(D, seg)))

    np.testing.assert_allclose(float(f(g, D)), float(v), rtol=1e-12)  # f is the loss that was differentiated
    assert float(jnp.linalg.norm(gg)) > 0
    eps = 1e-6
    for i in range(g.shape[0]):
        e = jnp.zeros_like(g).at[i].set(eps)
        fd = (f(g + e, D) - f(g - e, D)) / (2 * eps)
        assert abs(float(gg[i]) - float(fd)) <= 1e-5 * max(abs(float(fd)), 1e-3 * float(jnp.max(jnp.abs(gg)))), i
    for s, j in ((0, 0), (1, 1), (2, 2), (3, 3), (0, 3)):
        e = jnp.zeros_like(D).at[s, j].set(eps)
        fd = (f(g, D + e) - f(g, D - e)) / (2 * eps)
        assert abs(float(gD[s, j]) - float(fd)) <= 1e-5 * max(abs(float(fd)), 1e-3 * float(jnp.max(jnp.abs(gD)))), (s, j)


@pytest.mark.slow
def test_gauss_newton_gradient_is_the_loss_gradient(gradient_point):
    """JᵀWr of the block normal equations (finite-difference columns in g, JVP columns in D) equals
    the reverse-mode gradient of Σ Huber: the LM polish and the standard errors rest on it."""
    from anfc_jax.ident import gn

    pb, seg, g, D, _, gg, gD = gradient_point
    ne = gn.normal_equations(pb.setup, g, D, seg, pb.sc, pb.sp)
    # Σ Huber = N · (the fit loss, mean Huber over the N residuals): its gradient is N times the loss's
    N = int(ne.n_res)
    assert N == seg.Y.size * 2  # angles and speeds of every sample of every segment
    gg, gD = N * gg, N * gD
    np.testing.assert_allclose(np.asarray(ne.bg), np.asarray(gg), rtol=1e-4, atol=1e-6 * float(jnp.max(jnp.abs(gg))))
    np.testing.assert_allclose(np.asarray(ne.bd), np.asarray(gD), rtol=1e-6, atol=1e-9 * float(jnp.max(jnp.abs(gD))))


def _small_twist(truth, duration, share=0.01):
    """A torque so small that the twist stays within ±α/4: the shaft never reaches either contact
    side of the gap. With the smooth dead zone (r = 2/α) f(Δ) = Δ − α·tanh(Δ/α) ≈ Δ³/(3α²) there, so
    such a record determines k/α² but neither k nor α."""
    h = truth.sim.h
    t = np.arange(int(round(duration / h))) * h
    w = np.minimum(t / 0.2, 1.0)
    w = w * w * (3 - 2 * w)
    s = share * truth.plant.u_max
    return w * s * (np.sin(2 * np.pi * 1.0 * t) + 0.5 * np.sin(2 * np.pi * 20 * t) + 0.5 * np.sin(2 * np.pi * 55 * t + 1)
                    + 0.5 * np.sin(2 * np.pi * 130 * t + 2))


@pytest.mark.slow
def test_alpha_is_flagged_when_the_gap_is_never_crossed():
    truth = _servo("light")
    p = truth.plant
    names = ("J_m", "J_l", "k", "alpha", "b_m", "b_l")
    opt = fit.FitOptions(fit=names, progress=False, lm_iters=15, segment=_short_segment())
    rec, info = record.simulate(truth, _small_twist(truth, SHORT))
    tw = info["x"][:, 2] - info["x"][:, 0]
    assert np.max(np.abs(tw)) < 0.3 * p.alpha  # never near a contact side
    res, _ = fit.run(truth, rec, opt)
    v = res.values
    for n in ("alpha", "k"):
        assert n in res.flags and "do not determine" in res.flags[n], (n, res.flags)
    i, j = names.index("k"), names.index("alpha")
    assert res.corr[i, j] > 0.99  # only k/α² is determined ...
    assert abs((v["k"] / v["alpha"] ** 2) / (p.k / p.alpha ** 2) - 1) < 0.02  # ... and it is
    for n in ("J_m", "J_l"):
        assert n not in res.flags and abs(v[n] / getattr(p, n) - 1) < 0.05, (n, v[n], res.flags)
    # the same servo with a record that crosses the gap determines α
    rec2, info2 = _recording(truth, truth, SHORT)
    tw = info2["x"][:, 2] - info2["x"][:, 0]
    assert tw.min() < -p.alpha and tw.max() > p.alpha
    res2, _ = fit.run(truth, rec2, opt)
    assert "alpha" not in res2.flags and abs(res2.values["alpha"] / p.alpha - 1) < 0.05


def test_excitation_within_limits_and_band_crosses_the_gap():
    truth = _servo("soft")
    ex = excite.design(truth, duration=15.0)
    b = ex.band
    assert np.max(np.abs(ex.u)) <= 0.9 * truth.plant.u_max + 1e-12
    assert b.f_lo < b.f_a < b.f_r < b.f_hi <= 0.4 / truth.sim.h
    assert ex.u[0] == 0.0 and abs(ex.u[-1]) < 1e-3 * truth.plant.u_max  # from rest, back to rest
    U = np.abs(np.fft.rfft(ex.u))
    f = np.fft.rfftfreq(len(ex.u), truth.sim.h)
    inband = (f >= b.f_lo) & (f <= b.f_hi)
    assert U[inband].sum() > 0.5 * U[f > b.f_s * 1.5].sum()
    _, info = record.simulate(truth, ex.u)
    x = info["x"]
    tw = x[:, 2] - x[:, 0]
    a = truth.plant.alpha
    assert tw.min() < -a and tw.max() > a  # both contact sides: the gap is crossed
    assert x[:, 1].min() < -0.1 and x[:, 1].max() > 0.1 and x[:, 3].min() < -0.1 and x[:, 3].max() > 0.1
    with pytest.raises(ValueError, match="--duration must be >= "):
        excite.design(truth, duration=2.0)


def _write_csv(path, cols):
    path.write_text(data.csv_text(cols))


def _good_cols(n=4000, h=1e-3):
    t = np.arange(n) * h
    return {"t": t, "u": 0.5 * np.sin(20 * t), "theta_m": 0.1 * np.sin(3 * t), "theta_l": 0.1 * np.sin(3 * t)}


@pytest.mark.parametrize("defect, message", [
    ("missing", "column 'theta_l' is missing"),
    ("nan", "column 'theta_m' row 101: nan is not a finite number"),
    ("nonmonotonic", "column 't' row 51: t = "),
    ("nonuniform", "column 't' row 31: step"),
    ("torque", "column 'u' row 201: |u| = 9 N·m is above the preset's torque limit plant.u_max = 4 N·m"),
    ("short", "the record is 1 s long, shorter than the 1.798 s that the band of preset 'light' needs"),
    ("text", "column 'u' row 7: 'abc' is not a number"),
])
def test_bad_data_exits_2_with_nothing_written(tmp_path, capsys, defect, message):
    cols = _good_cols()
    if defect == "missing":
        del cols["theta_l"]
    elif defect == "nan":
        cols["theta_m"][100] = np.nan
    elif defect == "nonmonotonic":
        cols["t"][50] = cols["t"][49]
    elif defect == "nonuniform":
        cols["t"][30:] += 0.0005
    elif defect == "torque":
        cols["u"][200] = -9.0
    elif defect == "short":
        cols = {k: v[:1000] for k, v in cols.items()}
    f = tmp_path / "rec.csv"
    _write_csv(f, cols)
    if defect == "text":
        lines = f.read_text().splitlines()
        cells = lines[7].split(",")
        cells[1] = "abc"
        lines[7] = ",".join(cells)
        f.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert cli.main(["identify", "--data", str(f), "--preset", "light", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("anfc: error: ") and message in err, err
    assert not out.exists()


def test_good_data_reads_back_exactly(tmp_path):
    """The writer and the reader agree (CSV, CSV.gz, NPZ), and a clean recording passes every check."""
    cols = _good_cols()
    rec = data.Recording(cols["t"], cols["u"], cols["theta_m"], cols["theta_l"], source="x")
    for name in ("r.csv", "r.csv.gz", "r.npz"):
        p = str(tmp_path / name)
        data.write(p, rec, fmt="%.17g")
        back = data.load(p, u_max=4.0)
        for c in ("t", "u", "theta_m", "theta_l"):
            np.testing.assert_array_equal(getattr(back, c), getattr(rec, c))
        assert not back.has_speeds


def test_excite_then_simulate_torque_file_writes_a_recording_identify_reads(tmp_path):
    """The first two commands of the workflow: anfc excite's CSV, played by anfc simulate --torque-file,
    is a recording that passes every check, sample for sample the open-loop experiment of record.simulate."""
    ex_dir, rec_dir = tmp_path / "ex", tmp_path / "rec"
    assert cli.main(["excite", "--preset", "light", "--duration", "2", "--out", str(ex_dir)]) == 0
    u = data.read_columns(str(ex_dir / "excitation.csv"))
    p = presets.get("light")
    assert len(u["t"]) == 2000 and 0.7 * p.plant.u_max < np.max(np.abs(u["u"])) <= 0.9 * p.plant.u_max + 1e-9
    assert json.loads((ex_dir / "excitation.json").read_text())["min_record_s"] < 2.0
    assert cli.main(["simulate", "--preset", "light", "--torque-file", str(ex_dir / "excitation.csv"),
                     "--out", str(rec_dir)]) == 0
    rec = data.load(str(rec_dir / "recording.csv"), u_max=p.plant.u_max)
    assert rec.has_speeds and len(rec.t) == 2000
    ref, _ = record.simulate(p, u["u"])
    np.testing.assert_allclose(rec.theta_l, ref.theta_l, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rec.omega_m, ref.omega_m, rtol=1e-9, atol=1e-9)
    assert np.ptp(rec.theta_l) > 0.1  # it moved
    bad = tmp_path / "bad.csv"
    bad.write_text("t,u\n0,0\n0.001,1\n0.003,1\n")
    assert cli.main(["simulate", "--preset", "light", "--torque-file", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert not (tmp_path / "b").exists()
