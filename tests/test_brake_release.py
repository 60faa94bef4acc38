"""The braking curve's hand-over toward a resting reference (docs/derivation.md §4f, "The hand-over").

With ``brake_ahead`` on, where the curve sets v1 and the reference is at rest brake_ahead s ahead, the
widening β1 carried to the next sample is the least that holds e1, |e1|/(1 − ε) − F1 (no memory of the
excursion), so that the curve hands back to the *nominal* funnel law at (1 − ε)·F1 and v1 does not step
there. Everywhere else β1 is the widen-and-relax value max(β1·e^(−h/τ), |e1|/(1 − ε) − F1, 0).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest


def _setup(default):
    from anfc_jax.sim.controllers import Measurement
    from anfc_jax.sim.controllers.dsc import ANFC, DSCState

    P = default.params("anfc")
    cfg = default.sim
    assert cfg.brake and cfg.brake_ahead and float(P.brake_ahead) > 0  # on in `default`
    t, u_max = 5.0, 30.0
    n = P.esn.W_unit.shape[0]

    @jax.jit
    def step(params, x1, beta1, acc_now, ahead):
        """(new β1, v1) of one ANFC step on a reference at x_d = 0, ẋ_d = 0, ẍ_d = acc_now, the load at x1
        and at rest, the CTDs at 0 (so e2 = x2 − α1 = −v1)."""
        meas = Measurement(jnp.asarray(t), jnp.stack([x1, 0.0, x1, 0.0]), jnp.asarray(0.0), jnp.asarray(0.0),
                           jnp.asarray(u_max), jnp.asarray(acc_now), ahead)
        beta = jnp.zeros(4).at[0].set(beta1)
        s = DSCState(jnp.zeros((4, 2)), jnp.zeros(n), jnp.zeros((2, n)), beta, jnp.zeros(4))
        new, _, info = ANFC.step(params, s, meas, cfg)
        return new.beta[0], -info.e[1]

    eps = float(P.rec_eps)
    decay = float(P.phi0[0]) * np.exp(-float(P.a[0]) * t)
    F1 = float(P.phiinf[0]) + decay
    relax = np.exp(-cfg.h / float(P.rec_tau))
    return P, step, eps, F1, relax


def test_the_curve_toward_a_resting_reference_does_not_hold_the_funnel_wide(default):
    P, step, eps, F1, relax = _setup(default)
    rest, moving = (jnp.asarray(0.0), jnp.asarray(0.0)), (jnp.asarray(0.0), jnp.asarray(100.0))
    beta_wide = 2.0  # an earlier excursion's widening, far wider than the present error needs
    for sign in (1.0, -1.0):
        e1 = sign * 0.5  # beyond (1 − ε)·F1: the curve (rest budget, a > 0) sets v1
        least = abs(e1) / (1.0 - eps) - F1
        assert 0.0 < least < beta_wide * relax
        b, v1 = step(P, e1, beta_wide, 0.0, rest)
        assert float(v1) * sign < 0 and abs(float(v1)) > (1.0 - eps) * float(P.k[0])  # the curve acts
        assert float(b) == pytest.approx(least, rel=1e-12)  # released: the least β1 that holds e1
        # the reference still moves ahead (and decelerates hard now: budget 0, curve off): widen-and-relax
        b, _ = step(P, e1, beta_wide, 100.0, moving)
        assert float(b) == pytest.approx(beta_wide * relax, rel=1e-12)
        # resting now but moving ahead: the curve acts on the present budget, β1 is not released
        b, v1 = step(P, e1, beta_wide, 0.0, moving)
        assert abs(float(v1)) > (1.0 - eps) * float(P.k[0])
        assert float(b) == pytest.approx(beta_wide * relax, rel=1e-12)
        # brake_ahead = 0: no release either
        b, _ = step(P._replace(brake_ahead=0.0), e1, beta_wide, 0.0, rest)
        assert float(b) == pytest.approx(beta_wide * relax, rel=1e-12)
        # inside (1 − ε)·F1 the curve never acts: β1 relaxes as before
        b, _ = step(P, sign * 0.5 * (1.0 - eps) * F1, beta_wide, 0.0, rest)
        assert float(b) == pytest.approx(beta_wide * relax, rel=1e-12)


def test_the_hand_over_to_the_funnel_law_has_no_step_in_v1(default):
    """Just beyond (1 − ε)·F1 the curve's linear part gives v1 ≈ c1·|e1|; one sample later, just inside,
    the funnel law at the released β1 gives nearly the same v1, where at the carried wide β1 it gives a
    fraction of it (the step in α1 that kicked e2 toward F2's edge under the realistic sensor)."""
    P, step, eps, F1, relax = _setup(default)
    rest = (jnp.asarray(0.0), jnp.asarray(0.0))
    edge = (1.0 - eps) * F1
    e_out, e_in = 1.02 * edge, 0.98 * edge
    b_out, v_out = step(P, e_out, 0.5, 0.0, rest)  # the curve acts, β1 is released
    assert float(b_out) == pytest.approx(max(e_out / (1.0 - eps) - F1, 0.0), abs=1e-15)
    _, v_in = step(P, e_in, b_out, 0.0, rest)  # next sample, inside: the funnel law at the released β1
    _, v_in_wide = step(P, e_in, 0.5 * relax, 0.0, rest)  # the same without the release
    assert abs(float(v_in) / float(v_out) - 1.0) < 0.1
    assert abs(float(v_in_wide)) < 0.4 * abs(float(v_out))
