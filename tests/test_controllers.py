"""Matched baselines, PID feed-forward and the DSC saturation compensation (docs/derivation.md §4b, §4c)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.config.builtins import matched_anc, rigid_feedforward
from anfc_jax.sim import funnel, references
from anfc_jax.sim.controllers import Measurement
from anfc_jax.sim.controllers.pid import PID
from anfc_jax.sim.params import PIDParams, SimConfig
from anfc_jax.sim.rollout import rollout


# ------------------------------------------------------------------ matched baselines

def test_matched_anc_hand_values():
    d = presets.get("default")
    # derived form: k_i/φ∞_i with k = 3·ω·φ∞, ω = (20, 60, 150, 400); Γ_j/φ∞²_(2j), σ_j·φ∞²_(2j), φ∞2 = 2, φ∞4 = 20
    anc = matched_anc(d.anfc, "derived")
    np.testing.assert_allclose(anc.k, (60.0, 180.0, 450.0, 1200.0), rtol=1e-12)
    np.testing.assert_allclose(anc.gamma, (100.0 / 4, 100.0 / 400), rtol=1e-12)
    np.testing.assert_allclose(anc.sigma, (0.01 * 4, 0.01 * 400), rtol=1e-12)
    assert anc.lam == d.anfc.lam and anc.m == d.anfc.m
    assert d.anc == anc  # the default preset's ANC is the matched one
    # paper form: k_i/φ∞_i² with the printed k = (2, 4, 8, 3) and φ∞ = 0.028 everywhere
    p = presets.get("paper")
    anc_p = matched_anc(p.anfc, "paper")
    np.testing.assert_allclose(anc_p.k, np.array([2.0, 4.0, 8.0, 3.0]) / 0.028 ** 2, rtol=1e-12)
    np.testing.assert_allclose(anc_p.gamma, (100.0 / 0.028 ** 2,) * 2, rtol=1e-12)
    assert p.anc.k == (2.0, 4.0, 8.0, 3.0) and p.anc.gamma == (100.0, 100.0)  # paper stays printed
    with pytest.raises(ValueError, match="sim.gain_form"):
        matched_anc(d.anfc, "linear")


def test_derived_surface_law_is_exactly_linear_inside_the_funnel():
    """z/(1 + |z|) = e/F for z = e/(F − |e|): the derived-form v = (Ḟ − k)·e/F, whence k_anc = k/φ∞."""
    rng = np.random.default_rng(0)
    F = rng.uniform(0.01, 20.0, 200)
    e = F * rng.uniform(-0.89, 0.89, 200)
    z, xi = funnel.transform(jnp.asarray(e), jnp.asarray(F), 0.1)
    np.testing.assert_allclose(np.asarray(z / (1 + jnp.abs(z))), e / F, rtol=1e-12, atol=1e-15)
    # the adaptation drive ξ(1+|z|)z is F·e/(F − |e|)³ ≈ e/F² near e = 0
    np.testing.assert_allclose(np.asarray(xi * (1 + jnp.abs(z)) * z), F * e / (F - np.abs(e)) ** 3, rtol=1e-10)


@pytest.fixture(scope="module")
def small_error_runs(loop_cfg):
    """Slow small sine (0.5 rad, 4 s) with constant funnels, so the t → ∞ matching holds at all times."""
    d = presets.get("default")
    anfc = dataclasses.replace(d.anfc, phi0=(0.0,) * 4)
    d = d.replace(anfc=anfc, anc=matched_anc(anfc, "derived"))
    cfg = loop_cfg
    ref = references.sine(0.5, 4.0, ramp=1.0)
    after = slice(int(round(1.0 / cfg.h)), None)

    def e1(controller, params):
        r = rollout(controller, params, d.plant, ref, d.spec, cfg)
        assert not bool(r.diverged)
        return np.asarray(r.record.e)[after, 0]

    base = d.params("anc")
    variants = {
        "matched": base,
        "k = ω (old default)": base._replace(k=np.array([20.0, 60.0, 150.0, 400.0]), gamma=np.full(2, 100.0),
                                              sigma=np.full(2, 0.01)),
        "equal Γ, σ": base._replace(gamma=np.full(2, 100.0), sigma=np.full(2, 0.01)),
        "k · 1.1": base._replace(k=1.1 * base.k),
    }
    return e1("anfc", d.params("anfc")), {n: e1("anc", p) for n, p in variants.items()}


def test_matched_anc_agrees_with_anfc_to_first_order(small_error_runs):
    ea, runs = small_error_runs
    scale = np.max(np.abs(ea))
    assert 5e-4 < scale < 0.1 * 0.028  # a small-error run: |e1| ≤ 10 % of φ∞1
    rel = {n: np.max(np.abs(eb - ea)) / scale for n, eb in runs.items()}
    # first order: the difference is second order in e/F (measured 0.38 %)
    assert rel["matched"] < 0.01, rel
    # the same criterion fails for a wrong matching (measured 447 %, 3.9 %, 14 %)
    for wrong in ("k = ω (old default)", "equal Γ, σ", "k · 1.1"):
        assert rel[wrong] > 0.02, (wrong, rel)


# ------------------------------------------------------------------ PID

def _meas(t, x1, x2, xd, xd_dot, u_max=30.0):
    return Measurement(jnp.asarray(t), jnp.array([x1, x2, 0.0, 0.0]), jnp.asarray(xd), jnp.asarray(xd_dot),
                       jnp.asarray(u_max))


def test_pid_feedforward_and_filter_by_hand():
    cfg = SimConfig()
    h = cfg.h
    p = PIDParams(kp=100.0, ki=2.0, kd=10.0, kv=1.0, ka=0.21, tau_d=0.0)
    s = PID.init(p, _meas(0.0, 0.0, 0.0, 0.0, 0.5), cfg)
    s, u0, _ = PID.step(p, s, _meas(0.0, 0.0, 0.0, 0.0, 0.5), cfg)
    assert float(u0) == pytest.approx(10.0 * 0.5 + 1.0 * 0.5)  # ẍ_d = 0 at the first sample
    s, u1, _ = PID.step(p, s, _meas(h, 0.01, 0.2, 0.02, 0.7), cfg)
    e, edot, integ = 0.02 - 0.01, 0.7 - 0.2, h * 0.0
    want = 100.0 * e + 2.0 * integ + 10.0 * edot + 1.0 * 0.7 + 0.21 * (0.7 - 0.5) / h
    assert float(u1) == pytest.approx(want, rel=1e-12)
    # derivative filter: backward Euler, ė_f = 1 − (τ/(τ + h))^n after n samples of ė = 1 from ė_f = 0
    tau = 5e-3
    pf = PIDParams(kp=0.0, ki=0.0, kd=1.0, tau_d=tau)
    s = PID.init(pf, _meas(0.0, 0.0, 0.0, 0.0, 0.0), cfg)
    for n in range(1, 11):
        s, u, _ = PID.step(pf, s, _meas(n * h, 0.0, -1.0, 0.0, 0.0), cfg)
        assert float(u) == pytest.approx(1.0 - (tau / (tau + h)) ** n, rel=1e-12)


def test_pid_anti_windup_sees_the_feedforward():
    """The feedback part alone (5 N·m) is inside the limit; with feed-forward the total saturates: freeze."""
    cfg = SimConfig()
    p = PIDParams(kp=100.0, ki=2.0, kd=0.0, kv=100.0)
    s = PID.init(p, _meas(0.0, 0.0, 0.0, 0.05, 0.3), cfg)
    s1, u, _ = PID.step(p, s, _meas(0.0, 0.0, 0.0, 0.05, 0.3), cfg)
    assert float(u) > 30.0 and float(s1.integ) == 0.0
    s2, u, _ = PID.step(p._replace(kv=0.0), s, _meas(0.0, 0.0, 0.0, 0.05, 0.3), cfg)
    assert float(u) < 30.0 and float(s2.integ) == pytest.approx(cfg.h * 0.05)


def test_pid_acceleration_estimate_on_paper_case():
    """u = ẍ_d estimate (ka = 1 only) on 7·sin(2πt/4): backward difference within h/2·max|d³x_d/dt³|."""
    cfg = SimConfig()
    p = PIDParams(kp=0.0, ki=0.0, kd=0.0, ka=1.0)
    ref = references.paper_case("case1", 0.0)
    t = jnp.arange(3000) * cfg.h
    xd, xdd = jax.vmap(lambda tt: references.value_and_derivative(ref, tt))(t)
    zero = jnp.zeros(())

    def body(s, k):
        s, u, _ = PID.step(p, s, Measurement(t[k], jnp.zeros(4), xd[k], xdd[k], jnp.inf), cfg)
        return s, u

    s0 = PID.init(p, Measurement(zero, jnp.zeros(4), xd[0], xdd[0], jnp.inf), cfg)
    u = np.asarray(jax.lax.scan(body, s0, jnp.arange(3000))[1])[1:]
    w = 2 * np.pi / 4.0
    exact = -7.0 * w ** 2 * np.sin(w * np.asarray(t)[1:])
    bound = 7.0 * w ** 3 * cfg.h / 2
    err = np.max(np.abs(u - exact))
    assert 0.5 * bound < err <= 1.01 * bound  # the backward difference, not the exact value


def test_default_pid_is_rigid_feedforward_and_paper_pid_printed():
    d, p = presets.get("default"), presets.get("paper")
    m = d.model
    assert (d.pid.kv, d.pid.ka, d.pid.tau_d) == pytest.approx((m.b_m + m.b_l, m.J_m + m.J_l, 0.0))
    assert d.pid == rigid_feedforward(PIDParams(100.0, 2.0, 10.0), m)
    assert p.pid == PIDParams(100.0, 2.0, 10.0, 0.0, 0.0, 0.0)


# ------------------------------------------------------------------ saturation compensation

def test_compensation_is_inactive_while_u_is_not_clipped(loop_cfg):
    d = presets.get("default")
    cfg = loop_cfg
    ref = references.paper_case("case1", d.ramp)
    for c in ("anfc", "anc"):
        on = rollout(c, d.params(c), d.plant, ref, d.spec, cfg)
        off = rollout(c, d.params(c)._replace(aw=0.0), d.plant, ref, d.spec, cfg)
        assert float(on.metrics["peak_abs_u"]) < d.plant.u_max
        np.testing.assert_array_equal(np.asarray(on.record.u_cmd), np.asarray(off.record.u_cmd))


def test_compensation_keeps_weights_bounded_on_an_infeasible_reference(loop_cfg):
    """0.5 rad at 3 Hz needs 1.29·u_max on the rigid body: bounded Ŵ with the compensation, wind-up without."""
    d = presets.get("default")
    m = d.model
    A, w = 0.5, 2 * np.pi * 3.0
    demand = A * w * np.hypot(m.b_m + m.b_l, (m.J_m + m.J_l) * w)
    assert demand > 1.2 * d.plant.u_max
    cfg = loop_cfg
    ref = references.sine(A, 1 / 3.0, ramp=1.0)
    # the law of §4b alone: the CTD feed-forward, no adaptation gate and no braking curve (the gate of §4d
    # also stops this wind-up: tests/test_limits.py)
    P = d.params("anfc")._replace(ff=0.0, adapt_gate=0.0, brake=0.0, inner_floor=0.0, brake_ahead=0.0)
    on = rollout("anfc", P, d.plant, ref, d.spec, cfg)
    off = rollout("anfc", P._replace(aw=0.0), d.plant, ref, d.spec, cfg)
    w_on = np.max(np.asarray(on.record.wnorm), axis=0)
    w_off = np.max(np.asarray(off.record.wnorm), axis=0)
    assert float(np.mean(np.abs(np.asarray(on.record.u_cmd)) > d.plant.u_max)) > 0.3  # mostly clipped
    # with compensation: ‖Ŵ1‖ < 100, ‖Ŵ2‖ < 10 (measured 27 and 0.15 over 10 s) and no divergence
    assert not bool(on.diverged) and w_on[0] < 100.0 and w_on[1] < 10.0, w_on
    assert float(on.metrics["max_abs_e1_after"]) < 0.5
    # without: Ŵ1 winds up past 1000 (measured 1496) and the load is lost
    assert w_off[0] > 1000.0 and bool(off.diverged), (w_off, bool(off.diverged))
