"""Cases that scale with the servo (reference limits, load steps) and the built-in servos."""
import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.experiments import families, plant_draws
from anfc_jax.sim import references
from anfc_jax.sim.params import ModelParams, PlantParams

SERVOS = ("light", "heavy", "soft")
PAPER_SERVO = ("default", "paper", "realistic")  # the paper's plant and model
H = 10.0
# what PAPER_LIMITS ask of the paper servo's rigid body, as shares of its 30 N·m: (J·a_max, b·v_max)/u_max
J0, B0, U0 = 0.01 + 0.2, 0.8 + 0.2, 30.0
SHARES = (J0 * 30.0 / U0, B0 * 12.0 / U0)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def _rigid(model):
    return float(model.J_m + model.J_l), float(model.b_m + model.b_l)


# ------------------------------------------------------------------------------ reference limits

def test_the_paper_servo_keeps_its_limits_and_cases_bitwise():
    assert families.PAPER_LIMITS == (12.0, 30.0) == (families.V_MAX, families.A_MAX)
    for name in PAPER_SERVO:
        lim = families.limits_of(presets.get(name))
        assert lim == families.PAPER_LIMITS and type(lim) is families.Limits, name  # exact floats
    assert families.servo_limits(ModelParams(), 30.0) == (12.0, 30.0)
    a, fa = families.generate(range(10), families.FAMILIES, seed=3, horizon=H, ramp=1.0)
    b, fb = families.generate(range(10), families.FAMILIES, seed=3, horizon=H, ramp=1.0,
                              limits=families.limits_of(presets.get("default")))
    assert fa == fb and _leaves_equal(a, b)


@pytest.mark.parametrize("name", SERVOS)
def test_servo_limits_ask_the_paper_servos_share_of_the_torque_limit(name):
    p = presets.get(name)
    lim = families.limits_of(p)
    J, b = _rigid(p.model)
    assert J * lim.a_max / p.plant.u_max == pytest.approx(SHARES[0], rel=1e-12)
    assert b * lim.v_max / p.plant.u_max == pytest.approx(SHARES[1], rel=1e-12)
    assert lim != families.PAPER_LIMITS


def test_no_damping_means_no_speed_limit():
    lim = families.servo_limits(ModelParams(b_m=0.0, b_l=0.0), 30.0)
    assert lim.v_max == math.inf and lim.a_max == 30.0
    refs, _ = families.generate(range(5), families.FAMILIES, seed=1, horizon=H, ramp=1.0, limits=lim)
    raw, _ = families.generate(range(5), families.FAMILIES, seed=1, horizon=H, ramp=1.0,
                               limits=families.Limits(math.inf, 1e300))
    a = families.peaks(refs, H)[1]
    scaled = np.any(np.asarray(refs.amp) != np.asarray(raw.amp), axis=1) | \
        np.any(np.asarray(refs.move_dx) != np.asarray(raw.move_dx), axis=1) | \
        (np.asarray(refs.chirp_amp) != np.asarray(raw.chirp_amp))
    assert scaled.sum() >= 3 and np.all(np.isclose(a[scaled], 30.0, rtol=1e-3))  # acceleration alone binds
    with pytest.raises(ValueError, match="u_max"):
        families.servo_limits(ModelParams(), 0.0)
    with pytest.raises(ValueError, match="limits"):
        families.generate(range(2), seed=0, horizon=H, limits=families.Limits(12.0, math.inf))


def _peak_demand(refs, model, horizon):
    """max_t (J·|ẍ_d| + b·|ẋ_d|) of each reference on the rigid body of ``model`` (N·m)."""
    J, b = _rigid(model)
    ts = jnp.linspace(0.0, horizon, int(np.ceil(horizon / families.GRID_DT)) + 1)

    def demand(ref):
        d1 = lambda t: jax.jvp(lambda tt: references.value(ref, tt), (t,), (jnp.ones_like(t),))[1]  # noqa: E731
        d2 = lambda t: jax.jvp(d1, (t,), (jnp.ones_like(t),))[1]  # noqa: E731
        return jnp.max(J * jnp.abs(jax.vmap(d2)(ts)) + b * jnp.abs(jax.vmap(d1)(ts)))

    return np.asarray(jax.jit(jax.vmap(demand))(refs))


@pytest.mark.parametrize("name", SERVOS)
def test_servo_references_ask_at_most_the_paper_servos_share_of_u_max(name):
    """Every reference of every family stays within J·a_max + b·v_max = 0.61·u_max of the servo's
    model, and each one that was scaled sits on the servo's own speed or acceleration limit."""
    p = presets.get(name)
    lim = families.limits_of(p)
    refs, _ = families.generate(range(20), families.FAMILIES, seed=5, horizon=H, ramp=1.0, limits=lim)
    share = _peak_demand(refs, p.model, H) / p.plant.u_max
    assert np.all(share <= sum(SHARES) * (1 + 1e-6)), share.max()
    v, a = families.peaks(refs, H)
    raw, _ = families.generate(range(20), families.FAMILIES, seed=5, horizon=H, ramp=1.0,
                               limits=families.Limits(math.inf, 1e300))
    scaled = np.any(np.asarray(refs.amp) != np.asarray(raw.amp), axis=1) | \
        np.any(np.asarray(refs.move_dx) != np.asarray(raw.move_dx), axis=1) | \
        (np.asarray(refs.chirp_amp) != np.asarray(raw.chirp_amp))
    assert scaled.sum() >= 5
    on_limit = np.isclose(v, lim.v_max, rtol=1e-3) | np.isclose(a, lim.a_max, rtol=1e-3)
    assert np.all(on_limit[scaled]), (v[scaled], a[scaled], lim)


# ------------------------------------------------------------------------------ plant draws

SEED = 11


def test_the_paper_servos_load_steps_and_perturbations_are_todays_draws_bitwise():
    """For u_max = 30 N·m the load step is today's ±U(1, 5) N·m, and a perturbed plant's factors are
    today's eight draws; c_s's factor is the ninth (c_s = 0 stays 0)."""
    base = PlantParams()
    plants, _ = plant_draws.generate(range(12), ("disturbance",), base, 20.0, SEED, H)
    for i, pl in enumerate(plants):
        rng = np.random.default_rng([SEED, 1, i])
        amp = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 5.0)
        assert (pl.dl_step, pl.dl_t_step) == (float(amp), float(rng.uniform(0.3, 0.7) * H))
    for b in (base, base._replace(c_s=0.2)):
        plants, _ = plant_draws.generate(range(12), ("perturbed",), b, 20.0, SEED, H)
        for i, pl in enumerate(plants):
            rng = np.random.default_rng([SEED, 1, i])
            f = dict(zip(plant_draws.PERTURBED_FIELDS, rng.uniform(0.8, 1.2, len(plant_draws.PERTURBED_FIELDS))))
            for name in plant_draws.PERTURBED_FIELDS:
                assert getattr(pl, name) == getattr(b, name) * f[name], name
            assert (pl.Fs_m, pl.Fs_l, pl.r) == (b.Fs_m * f["Fc_m"], b.Fs_l * f["Fc_l"], b.r / f["alpha"])
            assert pl.c_s == b.c_s * rng.uniform(0.8, 1.2)


@pytest.mark.parametrize("name", SERVOS)
def test_load_steps_and_damping_scale_with_the_servo(name):
    p = presets.get(name)
    plants, _ = plant_draws.generate(range(40), ("disturbance",), p.plant, 20.0, SEED, H)
    share = np.abs([pl.dl_step for pl in plants]) / p.plant.u_max
    assert np.all((share >= 1 / 30) & (share <= 5 / 30)) and np.ptp(share) > 0.05
    today, _ = plant_draws.generate(range(40), ("disturbance",), PlantParams(), 20.0, SEED, H)
    np.testing.assert_allclose([pl.dl_step / p.plant.u_max for pl in plants],
                               [pl.dl_step / 30.0 for pl in today], rtol=1e-12)
    plants, _ = plant_draws.generate(range(40), ("perturbed",), p.plant, 20.0, SEED, H)
    ratio = np.array([pl.c_s for pl in plants]) / p.plant.c_s
    assert np.all((ratio >= 0.8) & (ratio <= 1.2)) and ratio.std() > 0.05


# ------------------------------------------------------------------------------ the built-in servos

@pytest.mark.parametrize("name", SERVOS)
def test_servo_presets_have_a_lightly_damped_shaft_in_plant_and_model(name):
    p = presets.get(name)
    for m in (p.plant, p.model):
        zeta = m.c_s / (2.0 * math.sqrt(m.k * m.J_m * m.J_l / (m.J_m + m.J_l)))
        assert 0.018 <= zeta <= 0.022, zeta
    # model = plant, but for the model's backlash (an opt-in switch, off: alpha = 0; its shape r the plant's)
    assert all(getattr(p.model, f) == getattr(p.plant, f) for f in ModelParams._fields if f != "alpha")
    assert p.model.alpha == 0.0 and p.plant.alpha > 0


def test_paper_presets_have_no_shaft_damping():
    for name in PAPER_SERVO:
        p = presets.get(name)
        assert p.plant.c_s == 0.0 and p.model.c_s == 0.0, name


@pytest.mark.parametrize("name", SERVOS)
def test_servo_plants_are_integrated_accurately_at_their_substeps(name):
    """RK4 at the preset's substeps against DOP853 over 1 s, driven at the resonance and the
    anti-resonance (friction off: its switching limits every preset alike, docs/servos.md): every
    state within 1e-3 of its peak (heavy or light at 2 substeps miss by 10×)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
    import servo_accuracy as sa

    p = presets.get(name)
    plant = p.plant._replace(Fc_m=0.0, Fc_l=0.0, Fs_m=0.0, Fs_l=0.0)
    u = sa.torque(plant, p.sim.h, 1000)
    e = sa.errors(sa.rk4(plant, u, p.sim.h, p.sim.substeps), sa.reference(plant, u, p.sim.h))
    assert e["angle_rel"] <= 1e-3 and e["speed_rel"] <= 1e-3, e
