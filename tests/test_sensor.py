"""Sensor and actuator model: ideal = today's loop bitwise, quantiser bound, delay line, seeded
noise (determinism, vmap), speed estimators against derived error bounds, gradients."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.sim import plant as plant_mod, references, sensor
from anfc_jax.sim.rollout import batch_rollout, rollout
from anfc_jax.sim.sensor import SensorConfig, SensorParams


@pytest.fixture(scope="module")
def default():
    return presets.get("default")


def _spec(**kw):
    d = dict(encoder_counts_load=0, encoder_counts_motor=0, noise_load=0.0, noise_motor=0.0, speed="exact",
             speed_tau=1e-3, observer_bw=500.0, delay=0, seed=0)
    d.update(kw)
    return SimpleNamespace(**d)


def _run(p, c, cfg, sens_cfg=None, sp=None, horizon=0.3, case="case1"):
    cfg = cfg.replace(horizon=horizon, sensor=sens_cfg or SensorConfig())
    return rollout(c, p.params(c), p.plant, references.paper_case(case, p.ramp), p.spec, cfg, sensor=sp)


def _same(a, b, rtol=0.0):
    for la, lb in zip(jax.tree_util.tree_leaves((a.record._replace(x_meas=None), a.metrics)),
                      jax.tree_util.tree_leaves((b.record._replace(x_meas=None), b.metrics))):
        if rtol:
            np.testing.assert_allclose(np.asarray(la, float), np.asarray(lb, float), rtol=rtol, atol=1e-13)
        else:
            np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))


@pytest.mark.parametrize("c", ["anfc", pytest.param("pid", marks=pytest.mark.slow)])
def test_null_sensor_equals_ideal_loop_bitwise(default, c):
    ideal = _run(default, c, default.sim)
    assert ideal.record.x_meas is None and ideal.record.measured is ideal.record.x
    cfg, sp = sensor.from_spec(_spec())
    assert cfg == SensorConfig() and cfg.ideal
    _same(ideal, _run(default, c, default.sim, cfg, sp))
    # the sensor code path itself, switched on with values that make it the identity
    # (0 counts = exact encoder, noise of standard deviation 0): the same numbers, up to the
    # rounding of a differently fused program (XLA regroups the plant's RK4 when its input
    # comes through the sensor; seen: 1 ulp in PID's x4)
    on = SensorConfig(quant_load=True, quant_motor=True, noise=True)
    r = _run(default, c, default.sim, on, sp)
    _same(ideal, r, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(r.record.x_meas), np.asarray(r.record.x))


def test_quantisation_error_is_half_a_count(default):
    counts = 4096  # coarse enough that the grid is visible in a 1 s run
    cfg, sp = sensor.from_spec(_spec(encoder_counts_load=counts, encoder_counts_motor=counts))
    r = _run(default, "anfc", default.sim, cfg, sp, horizon=1.0)
    x, xm = np.asarray(r.record.x), np.asarray(r.record.x_meas)
    step = 2 * np.pi / counts
    for j in (0, 2):
        err = np.abs(xm[:, j] - x[:, j])
        assert err.max() <= np.pi / counts + 1e-12  # float rounding of θ/Δ·Δ: ulps of θ ≤ 10 rad
        assert err.max() >= 0.95 * np.pi / counts, err.max()  # the bound is reached, not trivially met
        n = xm[:, j] / step
        np.testing.assert_allclose(n, np.round(n), atol=1e-6)  # every reading lies on the count grid
    np.testing.assert_array_equal(xm[:, [1, 3]], x[:, [1, 3]])  # "exact" speeds are the true ones
    # metrics are on the true state: e1 is the plant's x1 − x_d, not the measured one
    np.testing.assert_allclose(np.asarray(r.record.e)[:, 0], x[:, 0] - np.asarray(r.record.x_d), atol=1e-15)
    assert float(r.metrics["max_abs_e1"]) == pytest.approx(np.max(np.abs(x[:, 0] - np.asarray(r.record.x_d))),
                                                           rel=1e-12)


@pytest.mark.parametrize("d", [1, 3])
def test_delay_shifts_the_applied_torque_by_d_samples(default, d):
    cfg, sp = sensor.from_spec(_spec(delay=d))
    r = _run(default, "anfc", default.sim, cfg, sp)
    u, u_cmd = np.asarray(r.record.u), np.asarray(r.record.u_cmd)
    umax = default.plant.u_max
    np.testing.assert_array_equal(u[:d], 0.0)
    np.testing.assert_array_equal(u[d:], np.clip(u_cmd[:-d], -umax, umax))
    assert np.max(np.abs(u_cmd)) > 1.0  # the loop really commanded torque
    # what the plant received is the recorded u: re-integrating the plant with it gives x
    x = np.asarray(r.record.x)
    pl = default.plant
    step = jax.jit(lambda xx, uu, t: plant_mod.step(xx, uu, t, default.sim.h, default.sim.substeps, pl))
    for k in (d, d + 50, 200):
        np.testing.assert_allclose(np.asarray(step(jnp.asarray(x[k]), u[k], k * default.sim.h)), x[k + 1],
                                   rtol=1e-12, atol=1e-14)
    # and the delay is felt: the undelayed loop runs differently
    assert np.max(np.abs(np.asarray(_run(default, "anfc", default.sim).record.u) - u)) > 1e-3


@pytest.mark.slow
def test_noise_is_a_seeded_sample_path(default):
    sig = (2e-4, 5e-5)
    mk = lambda seed: sensor.from_spec(_spec(noise_load=sig[0], noise_motor=sig[1], speed="difference", seed=seed))
    cfg, sp1 = mk(1)
    a, b, c = (_run(default, "anfc", default.sim, cfg, sp) for sp in (sp1, mk(1)[1], mk(2)[1]))
    np.testing.assert_array_equal(np.asarray(a.record.x_meas), np.asarray(b.record.x_meas))
    np.testing.assert_array_equal(np.asarray(a.record.u), np.asarray(b.record.u))
    assert np.max(np.abs(np.asarray(a.record.x_meas) - np.asarray(c.record.x_meas))) > 1e-5
    # the noise of sample k is σ·normal(fold_in(PRNGKey(seed), k)), whatever the horizon or batch
    x, xm = np.asarray(a.record.x), np.asarray(a.record.x_meas)
    n = np.stack([np.asarray(jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(1), k), (2,), jnp.float64))
                  for k in range(0, 300, 37)])
    np.testing.assert_allclose(xm[::37][:, [0, 2]] - x[::37][:, [0, 2]], n * np.array(sig), rtol=1e-9, atol=1e-16)
    res = xm[:, [0, 2]] - x[:, [0, 2]]
    np.testing.assert_allclose(res.std(axis=0), sig, rtol=0.2)  # 300 samples: 5 standard errors
    # vmap over two seeds equals the loop
    ref = references.paper_case("case1", default.ramp)
    sps = jax.tree_util.tree_map(lambda *v: np.stack(v), mk(1)[1], mk(2)[1])
    br = batch_rollout("anfc", default.sim.replace(horizon=0.3, sensor=cfg), default.params("anfc"), default.plant,
                       ref, default.spec, axes=(None, None, None, None, 0), sensor=sps)
    for i, one in enumerate((a, c)):
        xb, xo = np.asarray(br.record.x_meas[i]), np.asarray(one.record.x_meas)
        np.testing.assert_allclose(xb[:, [0, 2]], xo[:, [0, 2]], rtol=1e-11, atol=1e-13)
        # speeds are angle differences over h = 1 ms: their rounding noise is 1/h times larger
        np.testing.assert_allclose(xb[:, [1, 3]], xo[:, [1, 3]], rtol=1e-11, atol=1e-13 / default.sim.h)
        # the torque of this noise-driven loop sits at ±u_max on 64-69 % of the samples; between them
        # the batched and the single program's rounding reaches 5e-11 N·m (measured: seed 2, with the
        # issue-19 switches on or off, either XLA emitter), while a seed mix-up moves u by O(1 N·m)
        np.testing.assert_allclose(np.asarray(br.record.u[i]), np.asarray(one.record.u), rtol=1e-10, atol=1e-9)


def test_run_seeds_depend_only_on_seed_and_global_index():
    full = np.asarray(sensor.run_seeds(5, np.arange(8)))
    np.testing.assert_array_equal(np.asarray(sensor.run_seeds(5, np.arange(4, 8))), full[4:])  # a later chunk
    assert len(set(full.tolist())) == 8 and full.dtype == np.uint32
    assert not np.array_equal(np.asarray(sensor.run_seeds(6, np.arange(8))), full)
    # a uint32 seed drives the noise like any other: two runs of a batch get different paths
    cfg = SensorConfig(noise=True)
    x = jnp.zeros(4)
    a, b = (np.asarray(sensor.measure(cfg, SensorParams(noise_load=1.0, seed=s), sensor.init(cfg, SensorParams(), x, 1e-3),
                                      x, 3, 1e-3)[0]) for s in full[:2])
    assert a[0] != b[0] and np.isfinite(a[0]) and abs(a[0]) < 10


def _estimate(kind, h=1e-3, T=4000, A=7.0, w=2 * np.pi / 4, **kw):
    """Speed estimates of θl = A·sin(wt), θm = 2A·sin(wt), driven straight through measure()."""
    t = np.arange(T) * h
    X = np.stack([A * np.sin(w * t), A * w * np.cos(w * t), 2 * A * np.sin(w * t), 2 * A * w * np.cos(w * t)], 1)
    cfg, p = SensorConfig(speed=kind), SensorParams(**kw)
    Xj = jnp.asarray(X)

    def body(s, k):
        xm, s = sensor.measure(cfg, p, s, Xj[k], k, h)
        return s, xm

    xm = np.asarray(jax.lax.scan(body, sensor.init(cfg, p, Xj[0], h), jnp.arange(T))[1])
    skip = 500  # ≥ 10 time constants of every estimator below
    return np.abs(xm[skip:, 1] - X[skip:, 1]).max(), np.abs(xm[skip:, 3] - X[skip:, 3]).max(), A, w, h


def test_speed_estimates_of_a_slow_sine_within_derived_bounds():
    # difference: (θ(t) − θ(t−h))/h = θ' − (h/2)θ'' + (h²/6)θ''' − ... ⇒ |err| ≤ A·w²·h/2 + A·w³·h²/6
    el, em, A, w, h = _estimate("difference")
    bound = A * w ** 2 * h / 2 + A * w ** 3 * h ** 2 / 6
    assert 0.99 * bound <= el <= bound and em == pytest.approx(2 * el, rel=1e-9)
    # filter: a slow sine is delayed by the group delay, h/2 (difference) + h/(e^{h/τ} − 1)
    # (the exact discrete low-pass) = τ + h²/(12τ) + O(h³/τ²); |err| ≤ A·w²·delay to first order in w·delay
    tau = 5e-3
    el, em, A, w, h = _estimate("filter", speed_tau=tau)
    delay = h / 2 + h / np.expm1(h / tau)
    assert delay == pytest.approx(tau + h ** 2 / (12 * tau), rel=1e-4)
    bound = A * w ** 2 * delay
    assert 0.99 * bound <= el <= 1.001 * bound, (el, bound)
    # observer: ω̂/ω = bw²/(s + bw)² for the continuous tracking loop, so the error of a sine is
    # A·w·|1 − bw²/(jw + bw)²| = A·w²·sqrt(w² + 4bw²)/(w² + bw²) ≤ 2·A·w²/bw (a lag of 2/bw)
    bw = 50.0
    el, em, A, w, h = _estimate("observer", observer_bw=bw)
    bound = 2 * A * w ** 2 / bw
    assert 0.95 * bound <= el <= 1.01 * bound, (el, bound)  # discrete (bw·h = 0.05): within 1 %


@pytest.mark.slow
def test_straight_through_quantiser_and_gradient_of_a_quantised_run(default):
    step = 2 * np.pi / 1000
    assert float(jax.grad(sensor.quantize)(0.3, step)) == 1.0
    assert float(jax.grad(sensor.quantize, argnums=1)(0.3, step)) == 0.0
    assert float(sensor.quantize(0.3, step)) == pytest.approx(round(0.3 / step) * step, abs=1e-15)
    ref = references.paper_case("case1", default.ramp)

    def grad_fn(c, cfg, horizon, scale):
        """The jitted gradient of the loss in the gains, a function of (θ, the SensorParams)."""
        sim = default.sim.replace(horizon=horizon, sensor=cfg)
        P = default.params(c)

        def loss(th, sp):
            q = scale(P, jnp.exp(th))
            r = rollout(c, q, default.plant, ref, default.spec, sim, jit=False, sensor=sp)
            return 1e4 * jnp.mean(r.record.e[:, 0] ** 2) + 1e-3 * jnp.mean(r.record.u ** 2)
        grad = jax.jit(jax.grad(loss))
        return lambda sp: np.asarray(grad(jnp.zeros(3 if c == "pid" else 4), sp))

    def grad_of(c, spec, horizon, scale):
        cfg, sp = sensor.from_spec(spec)
        return grad_fn(c, cfg, horizon, scale)(sp)

    enc = dict(encoder_counts_load=64000, encoder_counts_motor=64000)
    g = grad_of("anfc", _spec(**enc, speed="filter", delay=1), 0.15, lambda P, s: P._replace(k=P.k * s))
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 1e-6), g
    # straight-through = the gradient of the loop with exact angles, taken along the quantised
    # path. Where that path stays close to the exact one (PID with observer speeds: no chatter)
    # the two gradients agree closely, but not exactly (the rounding errors are in the path)
    # the printed PID (no feed-forward): its integral term matters within 0.5 s
    pid_gains = lambda P, s: P._replace(kp=P.kp * s[0], ki=P.ki * s[1], kd=P.kd * s[2], kv=0.0, ka=0.0)
    obs = dict(speed="observer", observer_bw=500.0, delay=1)
    # g0, the loop with exact angles: the quantised loop's own program with 0 counts (the encoder then
    # passes θ through, bit for bit, with derivative 1 whatever the straight-through rule), one compilation
    cfg_q, sp_q = sensor.from_spec(_spec(**enc, **obs))
    _, sp_exact = sensor.from_spec(_spec(**obs))
    assert cfg_q.quant_load and cfg_q.quant_motor and float(sp_exact.counts_load) == float(sp_exact.counts_motor) == 0
    pid_grad = grad_fn("pid", cfg_q, 0.5, pid_gains)
    gq, g0 = pid_grad(sp_q), pid_grad(sp_exact)
    assert np.all(np.abs(g0) > 1e-3), g0
    np.testing.assert_allclose(gq, g0, rtol=1e-2)
    assert np.max(np.abs(gq - g0)) > 0


@pytest.mark.parametrize("field,value", [
    ("encoder_counts_load", -1), ("encoder_counts_motor", 1.5), ("noise_load", -1e-3),
    ("noise_motor", float("nan")), ("speed", "kalman"), ("speed_tau", 0.0), ("observer_bw", -5.0),
    ("delay", -1), ("delay", 0.5), ("seed", -3), ("delay", 10001), ("encoder_counts_load", 2 ** 31),
    ("seed", 2 ** 32)])
def test_bad_sensor_spec_names_the_field(field, value):
    """The sensor model and the preset schema refuse the same values with the same message."""
    with pytest.raises(ValueError, match=f"^sensor\\.{field} must be ") as direct:
        sensor.from_spec(_spec(**{field: value}))
    with pytest.raises(ValueError) as via_schema:
        presets.from_dict({"sensor": {field: value}})
    assert str(via_schema.value) == str(direct.value)


def test_non_ideal_config_needs_sensor_params_and_a_valid_structure(default):
    with pytest.raises(ValueError, match="sensor parameters are required"):
        _run(default, "pid", default.sim, SensorConfig(delay=1), None)
    for bad, field in ((SensorConfig(speed="kalman"), "sensor.speed"), (SensorConfig(delay=-2), "sensor.delay")):
        with pytest.raises(ValueError, match=field.replace(".", r"\.")):
            _run(default, "pid", default.sim, bad, SensorParams())
