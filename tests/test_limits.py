"""At the limits (issue 19): the C³ ramp-in, the exact reference feed-forward, the adaptation gate and the
braking curve of the DSC laws (docs/derivation.md §4d–4f), and the torque-demand axis of ``anfc compare``."""
import dataclasses
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.sim import references
from anfc_jax.sim.rollout import narrow, rollout


@pytest.fixture(scope="module")
def default():
    return presets.get("default")


def _with(p, **kw):
    """``p`` with the same DSC-table values in ANFC and ANC (brake, brake_gate, adapt_leak are funnel fields,
    written in [anfc] only: ANC takes adapt_leak from there; brake and brake_gate act on the funnel law only)."""
    anc = {k: v for k, v in kw.items() if k not in ("brake", "brake_gate", "adapt_leak", "brake_ahead")}
    return p.replace(anfc=dataclasses.replace(p.anfc, **kw), anc=dataclasses.replace(p.anc, **anc))


def _printed(p):
    """The DSC laws as before issue 19: feed-forward through the CTDs, no gate, no braking curve."""
    return _with(p, ref_ff="ctd", adapt_gate=0.0, brake=0.0, inner_floor=0.0, brake_ahead=0.0)


# ------------------------------------------------------------------------------- the C³ ramp-in

def test_ramp_is_the_7th_order_smoothstep_and_its_derivatives_are_exact():
    T = 0.8
    mix = references.make_ref([2.0, 0.5], [3.0, 0.7], [0.3, 1.0], chirp=(0.4, 0.1, 1.0, 5.0),
                              moves=[(0.2, 1.5, 1.0), (1.0, 0.4, -0.5)], offset=0.1, ramp=T)
    f = lambda s: references.value(mix, s)  # noqa: E731
    d1 = lambda s: jax.jvp(f, (s,), (jnp.ones_like(s),))[1]  # noqa: E731
    d2 = lambda s: jax.jvp(d1, (s,), (jnp.ones_like(s),))[1]  # noqa: E731
    for t in (0.0, 0.13, 0.4, 0.79, 0.8, 0.95, 1.3, 4.0):
        x, v, a = (float(y) for y in references.value_and_derivatives(mix, jnp.array(t)))
        assert v == pytest.approx(float(d1(jnp.array(t))), rel=1e-12, abs=1e-12)
        assert a == pytest.approx(float(d2(jnp.array(t))), rel=1e-11, abs=1e-11)
        # the first two values do not depend on the order asked
        x1, v1 = references.value_and_derivative(mix, jnp.array(t))
        assert (float(x1), float(v1)) == (x, v)
    # the blend itself, against numpy's polynomial of 35s⁴ − 84s⁵ + 70s⁶ − 20s⁷ (a constant "sine" of
    # amplitude 1: x_d = w(t)·sin(π/2))
    poly = np.polynomial.Polynomial([0, 0, 0, 0, 35, -84, 70, -20])
    one = references.make_ref([1.0], [1e9], [np.pi / 2], ramp=T)
    for t in (0.1, 0.37, 0.6):
        x, v, a = (float(y) for y in references.value_and_derivatives(one, jnp.array(t)))
        s = t / T
        assert x == pytest.approx(poly(s), rel=1e-12)
        assert v == pytest.approx(poly.deriv()(s) / T, rel=1e-9)
        assert a == pytest.approx(poly.deriv(2)(s) / T ** 2, rel=1e-9)
    # C³: the first three derivatives of the blend vanish at both ends, so ẍ_d has no jump at T_r
    for k in (1, 2, 3):
        assert poly.deriv(k)(0.0) == 0.0 and abs(poly.deriv(k)(1.0)) < 1e-9
    jump = [float(references.value_and_derivatives(mix, jnp.array(T + d))[2]) for d in (-1e-7, 1e-7)]
    assert abs(jump[1] - jump[0]) < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["anfc", "anc", "pid"])
@pytest.mark.parametrize("case", ["case1", "case2"])
def test_no_torque_spike_where_the_ramp_ends(default, controller, case):
    """The cosine blend's ẍ_d jumped at T_r and every controller kicked the torque there (7–10 N·m in one
    sample on case 1); with the C³ blend the largest one-sample |Δu| near T_r is no larger than elsewhere.
    4 s: case 1 peaks at T_r = 1 s, where the friction reverses with the speed; it does so again at 3 s."""
    cfg = default.sim.replace(horizon=4.0)
    ref = references.paper_case(case, default.ramp)
    r = rollout(controller, default.params(controller), default.plant, ref, default.spec, cfg)
    t, u = np.asarray(r.record.t), np.asarray(r.record.u)
    du = np.abs(np.diff(u))
    tt = t[1:]
    near = np.abs(tt - default.ramp) <= 0.02
    assert np.max(du[near]) <= np.max(du[~near])


# ------------------------------------------------------------------------------- exact feed-forward

@pytest.mark.slow
def test_exact_feedforward_equals_ctd_bitwise_with_a_constant_reference(default):
    """ẋ_d = ẍ_d = 0: the first CTD stays at (x_d, 0) and the feedback part v1 is all the second CTD
    sees in either mode, so every recorded number is the same (the plant starts off the reference)."""
    cfg = default.sim.replace(horizon=1.0)
    ref = references.make_ref(offset=0.04, ramp=0.0)
    x0 = jnp.array([0.0, 0.0, 0.01, 0.0])
    for ctl in ("anfc", "anc"):
        runs = [rollout(ctl, _with(default, ref_ff=ff).params(ctl), default.plant, ref, default.spec, cfg, x0=x0)
                for ff in ("ctd", "exact")]
        assert narrow(cfg, default.plant, ref, _with(default, ref_ff="exact").params(ctl)).ref_ff == "exact"
        assert float(runs[0].metrics["max_abs_e1"]) > 0.01  # the loop really moved
        for a, b in zip(jax.tree_util.tree_leaves(runs[0].record), jax.tree_util.tree_leaves(runs[1].record)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_exact_feedforward_tracks_better_and_the_traced_form_is_the_same_law(default):
    """On 0.1 rad at 4 Hz (feasible) the exact derivatives beat the first CTD's lagging estimate; with ff
    traced (both terms compiled, blended by ff ∈ {0, 1}) the loop is the static one to rounding."""
    cfg = default.sim.replace(horizon=2.0, transient=1.5, record=False)
    ref = references.sine(0.1, 0.25, ramp=1.0)
    # one jitted function for both modes (ff traced: one program, traced once)
    traced_run = jax.jit(lambda qq: rollout("anfc", qq, default.plant, ref, default.spec, cfg, jit=False).metrics)
    out = {}
    for ff in ("ctd", "exact"):
        q = _with(default, ref_ff=ff).params("anfc")
        static = rollout("anfc", q, default.plant, ref, default.spec, cfg).metrics
        traced = traced_run(q)
        assert float(traced["max_abs_e1_after"]) == pytest.approx(float(static["max_abs_e1_after"]), rel=1e-9)
        out[ff] = float(static["max_abs_e1_after"])
    assert out["exact"] < 0.6 * out["ctd"]


# ------------------------------------------------------------------------------- bounded and recovering

def _p2p(dx, dur):
    return references.point_to_point([(1.0, dur, dx), (3.0, dur, -dx)])


@pytest.mark.slow
def test_adaptation_gate_keeps_the_realistic_p2p_burst_bounded():
    """`realistic`, ±3 rad in 0.25 s (≈ 2× u_max), the CTD feed-forward: the speed surface leaves F2 early
    and, at the recovery's cap, the barrier drive ξ(1+|z|)z is ~1000× its small-signal value, so Ŵ1 winds
    up until the loop blows up (no |e1| rule here: only state bounds and non-finite values); adapting only
    inside (1 − ε)·F_i keeps it bounded and the error back inside F1 after the bursts."""
    p = presets.get("realistic")
    cfg = p.sim.replace(horizon=6.0, div_error=np.inf)
    ref = _p2p(3.0, 0.25)
    base = _with(p, ref_ff="ctd", brake=0.0)
    runs = {g: rollout("anfc", _with(base, adapt_gate=g).params("anfc"), p.plant, ref, p.spec, cfg,
                       sensor=p.sensor_params()) for g in (0.0, 1.0)}
    assert bool(runs[0.0].diverged)
    r = runs[1.0]
    assert not bool(r.diverged)
    assert float(np.max(np.asarray(r.record.wnorm)[:, 0])) < 500.0
    t, viol = np.asarray(r.record.t), np.asarray(r.record.viol[:, 0])
    assert np.max(t[viol]) < 4.5  # back inside F1 within 1.25 s of the second burst's end (3.25 s)


@pytest.mark.slow
def test_infeasible_p2p_that_diverged_before_stays_bounded():
    """The issue's case under the default divergence rule (|e1| ≥ 1 rad included): `realistic`, ±2 rad in
    0.25 s (1.5× u_max): the printed law diverges; the `realistic` preset's law stays within 1 rad."""
    p = presets.get("realistic")
    cfg = p.sim.replace(horizon=5.0)
    ref = _p2p(2.0, 0.25)
    before = rollout("anfc", _printed(p).params("anfc"), p.plant, ref, p.spec, cfg, sensor=p.sensor_params())
    now = rollout("anfc", p.params("anfc"), p.plant, ref, p.spec, cfg, sensor=p.sensor_params())
    assert bool(before.diverged)
    assert not bool(now.diverged) and float(now.metrics["max_abs_e1"]) < 1.0


@pytest.mark.slow
def test_braking_curve_shortens_the_recovery_after_a_burst(default):
    """±6 rad in 0.35 s (≈ 2.7× u_max) leaves the load rad behind; the funnel law then closes the gap at
    most at (1 − ε)(k1 − Ḟ1) ≈ 1.5 rad/s, the braking curve at the speed the torque limit can brake."""
    cfg = default.sim.replace(horizon=6.0, div_error=np.inf, demand=True)
    ref = _p2p(6.0, 0.35)
    t = {}
    for brake in (0.0, default.anfc.brake):
        r = rollout("anfc", _with(default, brake=brake).params("anfc"), default.plant, ref, default.spec, cfg)
        assert not bool(r.diverged)
        t[brake] = float(r.metrics["t_reenter_f1"])
    assert t[default.anfc.brake] < 1.0 < t[0.0]


@pytest.mark.slow
def test_brake_gate_and_leak_keep_the_load_on_a_realistic_oscillating_reference():
    """The realistic-sensor tail of `anfc compare --demand 1.5` (derivation §4f): case 120 of the families
    (a 13.9 rad sine at 0.33 Hz, nominal plant, 1.5× u_max). Without the two switches, at t ≈ 14.6 s the
    speed surface passes ≈ 0.93·F2 while the braking curve acts, the barrier drive kicks Ŵ1ᵀΦ to ≈ −375 rad/s²
    in ten samples, more than the bounded v2 (≤ (1 − ε)·k2 = 54 rad/s² in `realistic`) can oppose, and the
    load runs 66 rad ahead with the gate shut; with them it stays within ≈ 1.9 rad (ANC 1.81, PID 1.73).
    The inner floor (on in `default` since issue 19's later pass) also keeps it alone (measured 1.80 rad without
    the two switches), so the ablation switches all three off."""
    p = presets.get("realistic")
    cfg = p.sim.replace(horizon=16.0, div_error=np.inf, record=False)
    ref = references.make_ref([13.919271256261013], [1.0 / 0.333428958057318], [1.838440903588519], ramp=1.0)
    e1 = {}
    for on in (0.0, 1.0):
        law = dataclasses.replace(p.anfc, brake_gate=on, adapt_leak=on, inner_floor=on)
        r = rollout("anfc", p.replace(anfc=law).params("anfc"), p.plant, ref, p.spec, cfg, sensor=p.sensor_params())
        assert not bool(r.diverged)
        e1[on] = float(r.metrics["max_abs_e1"])
    # on in `default`, so in `realistic`
    assert p.anfc.brake_gate == 1.0 and p.anfc.adapt_leak == 1.0 and p.anfc.inner_floor == 1.0
    assert e1[0.0] > 20.0 and e1[1.0] < 2.5


def test_adapt_leak_acts_in_anc_where_its_gate_closes(default):
    """One ANC step by hand (derivation §4f): ANC takes ANFC's ``adapt_leak`` and ``rec_tau`` (funnel fields),
    so where its own §4d gate g_j closes, Ŵ_j ← (leak-free update)·(1 − (h/τ)·(1 − g_j)). The state puts
    ē2 = e2 − χ2 at 0.95·F2 (Ŵ1's gate half closed, g = 0.5) or at 1.5·F2 (closed, g = 0) and leaves ē4 well
    inside F4 (Ŵ2's gate open): Ŵ1 is the leak-free update times the hand-computed factor, Ŵ2 exactly the
    leak-free update, and with adapt_leak = 0 both are the leak-free update."""
    from anfc_jax.sim.controllers import Measurement
    from anfc_jax.sim.controllers.dsc import ANC, DSCState

    P = default.params("anc")
    cfg = default.sim
    h, tau, eps = cfg.h, float(P.rec_tau), float(P.rec_eps)
    F2, F4 = float(P.phiinf[1]), float(P.phiinf[3])
    assert float(P.adapt_leak) == 1.0 and float(P.adapt_gate) == 1.0 and float(P.phi0[1]) == 0.0  # F2 = φ∞2 always
    rng = np.random.default_rng(19)
    n = P.esn.W_unit.shape[0]
    X = jnp.asarray(rng.uniform(-0.5, 0.5, n))
    W = jnp.asarray(rng.normal(size=(2, n)))
    # at rest on a resting reference: e1 = 0, α1 = v1 = 0, so e2 = x2 = 0 and ē2 = −χ2
    meas = Measurement(jnp.asarray(5.0), jnp.zeros(4), jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(30.0),
                       jnp.asarray(0.0))

    @jax.jit
    def step(leak, ebar2):
        s = DSCState(jnp.zeros((4, 2)), X, W, jnp.zeros(4), jnp.stack([0.0, -ebar2, 0.0, 0.0]))
        new, _, info = ANC.step(P._replace(adapt_leak=leak), s, meas, cfg)
        return new.W, info.e

    for share, g in ((0.95, 0.5), (1.5, 0.0)):
        ebar2 = share * F2
        assert g == pytest.approx(min(max((F2 - ebar2) / (eps * F2), 0.0), 1.0), abs=1e-12)
        W0, e = (np.asarray(a) for a in step(0.0, ebar2))
        W1, e_leak = (np.asarray(a) for a in step(1.0, ebar2))
        np.testing.assert_array_equal(e, e_leak)
        assert abs(e[1]) == 0.0 and abs(e[3]) < 0.5 * (1.0 - eps) * F4  # ē4 = e4: Ŵ2's gate open
        # the leak-free update of σ-modification with the gated drives ē2·g and ē4
        Wn, Phi = np.asarray(W), np.asarray(X)
        free = np.stack([Wn[0] + h * P.gamma[0] * (ebar2 * g * Phi - P.sigma[0] * Wn[0]),
                         Wn[1] + h * P.gamma[1] * (e[3] * Phi - P.sigma[1] * Wn[1])])
        np.testing.assert_allclose(W0, free, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(W1[0], W0[0] * (1.0 - (h / tau) * (1.0 - g)), rtol=1e-12, atol=0.0)
        assert np.max(np.abs(W1[0] / W0[0] - 1.0)) > 1e-3  # the leak is visible (2.5e-3 / 5e-3)
        np.testing.assert_array_equal(W1[1], W0[1])  # open gate: a factor of exactly 1.0



def test_inner_floor_is_the_linear_law_beyond_the_inner_funnels(default):
    """One ANFC step by hand (derivation §4f, ``inner_floor``): at rest on a resting reference with the load
    speed x2 beyond F2, e1 = 0 and α1 = 0, so e2 = x2 and, with Ŵ = 0 and the CTDs at 0, α2 = x1 + (J_l/k)·v2 +
    (b_l/k)·x2 gives v2 from e3 = x3 − α2. Off: the widened funnel law, −(1 − ε)·k2·sign(e2) (|z2| = (1 − ε)/ε).
    On: the linear law at the nominal gain, −(k2/F2)·e2 (derived form, constant F2). Inside (1 − ε)·F2 the
    switch changes no bit."""
    from anfc_jax.sim.controllers import Measurement
    from anfc_jax.sim.controllers.dsc import ANFC, DSCState

    P = default.params("anfc")
    cfg = default.sim
    assert cfg.gain_form == "derived" and float(P.phi0[1]) == 0.0 and float(P.inner_floor) == 1.0  # on in `default`
    eps, k2, F2 = float(P.rec_eps), float(P.k[1]), float(P.phiinf[1])
    m = P.model
    n = P.esn.W_unit.shape[0]

    @jax.jit
    def step(on, x2):
        meas = Measurement(jnp.asarray(5.0), jnp.stack([0.0, x2, 0.0, 0.0]), jnp.asarray(0.0), jnp.asarray(0.0),
                           jnp.asarray(30.0), jnp.asarray(0.0))
        s = DSCState(jnp.zeros((4, 2)), jnp.zeros(n), jnp.zeros((2, n)), jnp.zeros(4), jnp.zeros(4))
        new, u, info = ANFC.step(P._replace(inner_floor=on), s, meas, cfg)
        return new, u, info.e

    def v2(x2, on):
        e = np.asarray(step(on, x2)[2])
        assert e[0] == 0.0 and e[1] == pytest.approx(x2, abs=1e-15)
        return (-e[2] - (float(m.b_l) / float(m.k)) * x2) * float(m.k) / float(m.J_l)

    for sign in (1.0, -1.0):
        x2 = sign * 3.0 * F2
        assert v2(x2, 0.0) == pytest.approx(-(1.0 - eps) * k2 * sign, rel=1e-9)
        assert v2(x2, 1.0) == pytest.approx(-(k2 / F2) * x2, rel=1e-9)  # 3/(1 − ε) = 3.3× stronger
    inside = 0.5 * F2
    off, on = step(0.0, inside), step(1.0, inside)
    for a, b in zip(jax.tree_util.tree_leaves(off), jax.tree_util.tree_leaves(on)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # rollout() compiles the floor's terms only where some concrete params.inner_floor is not 0
    from anfc_jax.sim import references
    from anfc_jax.sim.rollout import narrow

    ref = references.paper_case("case1", default.ramp)
    assert narrow(cfg, default.plant, ref, P).inner_floor
    assert not narrow(cfg, default.plant, ref, P._replace(inner_floor=0.0)).inner_floor
    assert not narrow(cfg, default.plant, ref, default.params("pid")).inner_floor
    assert narrow(cfg, default.plant, ref).inner_floor  # params unknown (traced): kept


def test_braking_curve_is_linear_below_its_knee():
    """One ANFC step by hand (derivation §4f): the braking curve is a proximate time-optimal law,
    V = c1·|e1| below the knee a/c1² and √(2a|e1| − (a/c1)²) beyond it, used beyond (1 − ε)·F1 where it
    exceeds the funnel law. With `realistic`'s gains the knee (0.031 rad at rest) lies beyond (1 − ε)·F1
    (0.025 rad), so between the two the curve is the linear law; before, V was 0 there and the widened funnel
    law, −(1 − ε)(k1 − Ḟ1)·sign(e1), set v1 (what brake = 0 gives). On a resting reference with x2 = 0, the
    CTDs at 0 and Ŵ = 0, e2 = x2 − α1 = −v1 in every feed-forward mode."""
    from anfc_jax.sim.controllers import Measurement
    from anfc_jax.sim.controllers.dsc import ANFC, DSCState

    p = presets.get("realistic")
    P = p.params("anfc")
    cfg = p.sim
    assert cfg.gain_form == "derived"
    t, u_max = 5.0, 30.0
    m = P.model
    eps, k1, brake = float(P.rec_eps), float(P.k[0]), float(P.brake)
    decay = float(P.phi0[0]) * np.exp(-float(P.a[0]) * t)
    F1, F1dot = float(P.phiinf[0]) + decay, -float(P.a[0]) * decay
    c = (k1 - F1dot) / F1
    a = brake * u_max / (float(m.J_m) + float(m.J_l))
    knee = a / c ** 2
    assert (1.0 - eps) * F1 < 0.9 * knee  # the linear part of the curve is reachable beyond (1 − ε)·F1
    n = P.esn.W_unit.shape[0]

    @functools.partial(jax.jit, static_argnums=2)
    def v1(params, x1, brake_on=True):
        meas = Measurement(jnp.asarray(t), jnp.stack([x1, 0.0, x1, 0.0]), jnp.asarray(0.0), jnp.asarray(0.0),
                           jnp.asarray(u_max), jnp.asarray(0.0))
        s = DSCState(jnp.zeros((4, 2)), jnp.zeros(n), jnp.zeros((2, n)), jnp.zeros(4), jnp.zeros(4))
        e = ANFC.step(params, s, meas, cfg if brake_on else cfg.replace(brake=False))[2].e
        return e[0], -e[1]

    for sign in (1.0, -1.0):
        e1 = sign * 0.5 * ((1.0 - eps) * F1 + knee)  # between the funnel's edge and the knee
        got_e1, got = (float(x) for x in v1(P, e1))
        assert got_e1 == e1
        assert got == pytest.approx(-c * e1, rel=1e-9)
        funnel_law = float(v1(P._replace(brake=0.0), e1)[1])
        assert funnel_law == pytest.approx(-sign * (1.0 - eps) * (k1 - F1dot), rel=1e-9)
        # the static switch off (rollout.narrow where every brake is 0) gives the same: no curve, and no inner
        # floor on surface 1 either (inner_floor is on in `realistic`; it is for surfaces 2-4)
        assert float(v1(P._replace(brake=0.0), e1, False)[1]) == funnel_law
        assert abs(got) > 1.05 * abs(funnel_law)  # the old law (V = 0 below the knee) is measurably weaker
        e1 = sign * 3.0 * knee  # beyond the knee: the square-root branch
        assert float(v1(P, e1)[1]) == pytest.approx(-sign * np.sqrt(2.0 * a * abs(e1) - (a / c) ** 2), rel=1e-9)


def test_brake_ahead_takes_the_rest_budget_where_the_reference_comes_to_rest(default):
    """One ANFC step by hand (derivation §4f, ``brake_ahead``): 0.5 rad behind a reference that still
    decelerates at ẍ_d = 100 rad/s² (rigid-body load 21 N·m > brake·u_max = 15 N·m), the present budget is
    0, so V = 0 and the widened funnel law sets v1. Where the reference is at rest brake_ahead s ahead (the
    Measurement's ``ahead`` = (ẋ_d, ẍ_d) there = (0, 0)), the budget is the rest budget a = brake·u_max/J and
    v1 = −sign(e1)·√(2a|e1| − (a/c1)²); where it is not (ẍ_d = 100 ahead too), or with brake_ahead = 0, the
    funnel law again. On a resting reference with x2 = 0 and the CTDs at 0, e2 = x2 − α1 = −v1."""
    from anfc_jax.sim.controllers import Measurement
    from anfc_jax.sim.controllers.dsc import ANFC, DSCState

    P = default.params("anfc")
    cfg = default.sim
    assert cfg.gain_form == "derived" and cfg.brake_ahead and float(P.brake_ahead) == 0.15  # on in `default`
    t, u_max, acc = 5.0, 30.0, 100.0
    m = P.model
    J = float(m.J_m) + float(m.J_l)
    assert J * acc > float(P.brake) * u_max  # the present budget is 0
    eps, k1 = float(P.rec_eps), float(P.k[0])
    decay = float(P.phi0[0]) * np.exp(-float(P.a[0]) * t)
    F1, F1dot = float(P.phiinf[0]) + decay, -float(P.a[0]) * decay
    c = (k1 - F1dot) / F1
    a = float(P.brake) * u_max / J
    n = P.esn.W_unit.shape[0]

    @jax.jit
    def v1(params, x1, ahead):
        meas = Measurement(jnp.asarray(t), jnp.stack([x1, 0.0, x1, 0.0]), jnp.asarray(0.0), jnp.asarray(0.0),
                           jnp.asarray(u_max), jnp.asarray(acc), ahead)
        s = DSCState(jnp.zeros((4, 2)), jnp.zeros(n), jnp.zeros((2, n)), jnp.zeros(4), jnp.zeros(4))
        return -ANFC.step(params, s, meas, cfg)[2].e[1]

    rest, moving = (jnp.asarray(0.0), jnp.asarray(0.0)), (jnp.asarray(0.0), jnp.asarray(acc))
    for sign in (1.0, -1.0):
        e1 = sign * 0.5
        funnel_law = -sign * (1.0 - eps) * (k1 - F1dot)
        assert float(v1(P, e1, rest)) == pytest.approx(-sign * np.sqrt(2.0 * a * 0.5 - (a / c) ** 2), rel=1e-9)
        assert float(v1(P, e1, moving)) == pytest.approx(funnel_law, rel=1e-9)
        assert float(v1(P._replace(brake_ahead=0.0), e1, rest)) == pytest.approx(funnel_law, rel=1e-9)
    # rollout() evaluates the reference ahead only where some concrete params.brake_ahead is not 0
    ref = references.paper_case("case1", default.ramp)
    assert narrow(cfg, default.plant, ref, P).brake_ahead
    assert not narrow(cfg, default.plant, ref, P._replace(brake_ahead=0.0)).brake_ahead
    assert not narrow(cfg, default.plant, ref, default.params("pid")).brake_ahead
    assert narrow(cfg, default.plant, ref).brake_ahead  # params unknown (traced): kept


SWITCHED = ("aw", "adapt_gate", "brake")  # the static switches added after inner_floor and brake_ahead


@pytest.mark.parametrize("name", SWITCHED)
def test_narrow_leaves_a_switch_out_where_its_param_is_zero(default, name):
    """rollout() compiles the saturation compensation (aw), the adaptation gate (adapt_gate) and the braking
    curve (brake) only where some concrete param of that name is not 0; PID has none; traced params keep
    them; the tuner's ``switches`` (its preset's values of both DSC tables) decide where params are traced."""
    from anfc_jax.sim import controllers
    cfg, ref = default.sim, references.paper_case("case1", default.ramp)
    for controller in ("anfc", "anc"):
        P = default.params(controller)
        assert float(getattr(P, name)) > 0  # on in `default`
        assert getattr(narrow(cfg, default.plant, ref, P), name)
        assert not getattr(narrow(cfg, default.plant, ref, P._replace(**{name: 0.0})), name)
        batch = jax.tree_util.tree_map(lambda *a: np.stack(a), P, P._replace(**{name: 0.0}))
        assert getattr(narrow(cfg, default.plant, ref, batch), name)  # 0 in one run only: kept
    assert not getattr(narrow(cfg, default.plant, ref, default.params("pid")), name)
    assert getattr(narrow(cfg, default.plant, ref), name)  # params unknown (traced): kept
    sw = controllers.dsc_switches(default)
    assert getattr(narrow(cfg, default.plant, ref, switches=sw), name)
    assert not getattr(narrow(cfg, default.plant, ref, switches={**sw, name: (0.0, 0.0)}), name)
    assert getattr(narrow(cfg, default.plant, ref, switches={**sw, name: (0.0, 1.0)}), name)  # ANC's on: kept
    if name == "brake":  # the reference preview serves the braking curve only: it goes with it
        assert not narrow(cfg, default.plant, ref, default.params("anfc")._replace(brake=0.0)).brake_ahead


@pytest.mark.parametrize("controller", ["anfc", "anc"])
def test_switches_left_out_give_the_bits_of_the_switches_at_zero(default, controller):
    """The printed law (aw, adapt_gate, brake, inner_floor, brake_ahead and ff at 0) on paper case 1 over 1 s,
    compiled with the static switches narrowed off (rollout's program) and with the saturation compensation,
    the gate and the braking curve compiled in at their params' 0: every output leaf bitwise equal."""
    from anfc_jax.sim.rollout import make_rollout
    P = default.params(controller)._replace(aw=0.0, adapt_gate=0.0, brake=0.0, inner_floor=0.0, brake_ahead=0.0,
                                            ff=0.0)
    ref = references.paper_case("case1", default.ramp)
    off = narrow(default.sim.replace(horizon=1.0), default.plant, ref, P)
    assert not (off.aw or off.adapt_gate or off.brake or off.inner_floor or off.brake_ahead)
    on = off.replace(aw=True, adapt_gate=True, brake=controller == "anfc")  # ANC: no braking curve either way
    x0 = jnp.zeros(4)
    a, b = (make_rollout(controller, c)(P, default.plant, ref, default.spec, x0) for c in (off, on))
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for (path, u), v in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v), err_msg=jax.tree_util.keystr(path))


def test_switches_left_out_in_the_paper_preset_agree_to_rounding():
    """The `paper` preset (gain_form "paper", every switch at 0) on paper case 2 over 2 s: with the saturation
    compensation compiled in at aw = 0, XLA:CPU contracts the second funnel transform (on ē = e − 0) differently
    from the first, an ulp now and then that the loop carries (2.3e-13 relative in e over 20 s, measured); the
    gate and the braking curve are bitwise. So: every leaf within 1e-12 of its largest element."""
    from anfc_jax.sim.rollout import make_rollout
    pre = presets.get("paper")
    ref, x0 = references.paper_case("case2", pre.ramp), jnp.zeros(4)
    P = pre.params("anfc")
    off = narrow(pre.sim.replace(horizon=2.0), pre.plant, ref, P)
    assert not (off.aw or off.adapt_gate or off.brake or off.inner_floor or off.brake_ahead)
    a, b = (make_rollout("anfc", c)(P, pre.plant, ref, pre.spec, x0)
            for c in (off, off.replace(aw=True, adapt_gate=True, brake=True)))
    for (path, u), v in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b)):
        u, v = np.asarray(u, float), np.asarray(v, float)
        np.testing.assert_allclose(u, v, rtol=0, atol=1e-12 * max(float(np.max(np.abs(u), initial=0.0)), 1e-300),
                                   err_msg=jax.tree_util.keystr(path))


def test_model_backlash_is_inverted_in_alpha2_and_cancelled_in_u(default):
    """One ANFC step by hand (derivation §4g, [model] alpha and r): at rest on a resting reference (e1 = e2 = 0,
    α1 = v2 = 0) with the CTDs at 0, α2 = x1 + g(y) where y = −(J_l/k)·Ŵ1ᵀΦ is the linear design's twist, so
    Ŵ1ᵀΦ sets y. Far from the gap (|y| = 0.05 rad ≫ α) the law's twist α2 − x1 transmits y through the model's
    f(Δ) = Δ − α·tanh(rΔ/2) (f(α2 − x1) = y to 1e-5; without the terms f(y) = y − 0.98·α, 20 % off), and odd
    in y. With x3 ≠ 0 and Ŵ = 0 the torque differs from the linear law's by k·(f(x3 − x1) − (x3 − x1)) exactly."""
    from anfc_jax.sim.controllers import Measurement
    from anfc_jax.sim.controllers.dsc import ANFC, DSCState

    assert default.model.alpha == 0.0  # off in every built-in preset (an opt-in switch)
    P = default.params("anfc")
    cfg = default.sim
    m = P.model._replace(alpha=float(default.plant.alpha), r=float(default.plant.r))  # the plant's own
    alpha, r, k = float(m.alpha), float(m.r), float(m.k)
    assert alpha == 0.01 and r == 200.0
    n = P.esn.W_unit.shape[0]
    X = jnp.full((n,), 0.5)
    f = lambda d: d - alpha * np.tanh(0.5 * r * d)  # noqa: E731  the plant's eq. (2), written again

    @jax.jit
    def step(a, x3, q):  # q = −Ŵ1ᵀΦ
        W = jnp.stack([-q * X / jnp.sum(X * X), jnp.zeros(n)])
        meas = Measurement(jnp.asarray(5.0), jnp.stack([0.0, 0.0, x3, 0.0]), jnp.asarray(0.0), jnp.asarray(0.0),
                           jnp.asarray(30.0), jnp.asarray(0.0))
        s = DSCState(jnp.zeros((4, 2)), X, W, jnp.zeros(4), jnp.zeros(4))
        _, u, info = ANFC.step(P._replace(model=m._replace(alpha=a)), s, meas, cfg)
        return u, info.e

    for y in (0.05, -0.05):
        q = y * k / float(m.J_l)
        a2 = -float(step(alpha, 0.0, q)[1][2])  # e3 = x3 − α2 with x3 = 0
        assert f(a2) == pytest.approx(y, rel=1e-5)
        assert -float(step(alpha, 0.0, -q)[1][2]) == pytest.approx(-a2, rel=1e-12)
        lin = -float(step(0.0, 0.0, q)[1][2])
        assert lin == pytest.approx(y, rel=1e-12) and abs(f(lin) - y) > 0.15 * abs(y)
    x3 = 0.004  # inside the gap: the model's shaft transmits f(0.004) = 0.00021 rad of the 0.004
    du = float(step(alpha, x3, 0.0)[0]) - float(step(0.0, x3, 0.0)[0])
    assert du == pytest.approx(k * (f(x3) - x3), rel=1e-9)
    # rollout() compiles the terms only where some concrete model alpha is not 0 (`paper`: the print)
    ref = references.paper_case("case1", default.ramp)
    assert narrow(cfg, default.plant, ref, P._replace(model=m)).model_backlash
    assert not narrow(cfg, default.plant, ref, P).model_backlash


@pytest.mark.slow
def test_model_backlash_brings_the_4hz_sine_within_2x_the_feedforward_pid(default):
    """Issue 19's target 2 on the feasible 0.1 rad 4 Hz sine (`benchmarks/limits.py`, exact sensors): with the
    model's backlash ([model] alpha, r = the plant's) ANFC's max|e1| after 2 s is within 2× the feed-forward
    PID's (measured 0.000573 against 0.000743 rad, over LOOP_HORIZON = 3 s as over 10 s); without it (model
    alpha = 0, the law before §4g) 6.2× (0.00459). The closed-loop tests' SimConfig: the runs without the
    switch share their programs."""
    # conftest's loop_cfg (LOOP_HORIZON), which this module's module-scoped `default` cannot request
    cfg = default.sim.replace(horizon=3.0)
    ref = references.sine(0.1, 0.25, ramp=1.0)
    e = {}
    bl = default.replace(model=default.model._replace(alpha=default.plant.alpha, r=default.plant.r))
    for name, ctl, pre in (("bl", "anfc", bl), ("lin", "anfc", default), ("pid", "pid", default)):
        r = rollout(ctl, pre.params(ctl), pre.plant, ref, pre.spec, cfg)
        assert not bool(r.diverged)
        e[name] = float(r.metrics["max_abs_e1_after"])
    assert e["bl"] <= 2.0 * e["pid"] and e["lin"] > 4.0 * e["pid"], e


@pytest.mark.slow
def test_gate_and_braking_leave_a_nominal_run_bitwise_unchanged(default):
    """Inside (1 − ε)·F_i the gate is exactly 1 (so the leak factor too) and the braking curve is not used
    (nor its gate): the paper case runs are the same bits with and without all four. Over the 4 s of
    test_no_torque_spike_where_the_ramp_ends: the same compiled loops (the four are traced values)."""
    cfg = default.sim.replace(horizon=4.0)
    ref = references.paper_case("case1", default.ramp)
    for ctl in ("anfc", "anc"):
        a = rollout(ctl, default.params(ctl), default.plant, ref, default.spec, cfg)
        b = rollout(ctl, _with(default, adapt_gate=0.0, brake=0.0, brake_gate=0.0, adapt_leak=0.0).params(ctl),
                    default.plant, ref, default.spec, cfg)
        for x, y in zip(jax.tree_util.tree_leaves(a.record), jax.tree_util.tree_leaves(b.record)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ------------------------------------------------------------------------------- the torque-demand axis

@jax.jit
def _derivatives_on(r, ts):
    """(ẋ_d, ẍ_d) of one reference at the times ts (one compiled program for every reference of a batch:
    op-by-op, the 30 references of the demand test took 5 s)."""
    _, v, a = jax.vmap(lambda s: references.value_and_derivatives(r, s))(ts)
    return v, a


def _fine_demand(refs, plants, horizon, dt=2.5e-4):
    """u_req/u_max on a fine grid from the hand-written derivatives (not the AD of feasibility.py)."""
    ts = jnp.arange(0.0, horizon + dt / 2, dt)
    out = []
    for j in range(np.shape(refs.offset)[0]):
        r = jax.tree_util.tree_map(lambda a: np.asarray(a)[j], refs)
        pl = jax.tree_util.tree_map(lambda a: np.asarray(a)[j], plants)
        v, a = _derivatives_on(r, ts)
        u = np.max(np.abs((pl.J_m + pl.J_l) * np.asarray(a) + (pl.b_m + pl.b_l) * np.asarray(v))) + pl.Fc_m + pl.Fc_l
        out.append(u / pl.u_max)
    return np.array(out)


@pytest.mark.slow
def test_demand_scaling_reaches_the_asked_demand(default):
    from anfc_jax.experiments import compare

    c = compare.CompareConfig(n=10, demand=(0.5, 1.5, 3.0), horizon=8.0)
    r = compare.resolve(c)
    idx = np.arange(r.n_cases)
    refs, plants, meta = compare.case_inputs(r, idx)
    asked = np.array([m["demand"] for m in meta])
    np.testing.assert_allclose([m["u_req_over_umax"] for m in meta], asked, rtol=1e-6)  # the grid of u_req
    np.testing.assert_allclose(_fine_demand(refs, plants, 8.0), asked, rtol=0.01)  # a 8× finer grid
    # case c is reference c % n at every demand: the same signal, scaled by the ratio of the motion torques
    a, b = (jax.tree_util.tree_map(lambda x: np.asarray(x)[i], refs) for i in (3, 13))
    va, vb = (np.concatenate([np.ravel(r.amp), [r.chirp_amp], np.ravel(r.move_dx)]) for r in (a, b))
    fc = float(plants.Fc_m[3] + plants.Fc_l[3])
    assert np.any(va != 0) and np.all((va != 0) == (vb != 0))
    np.testing.assert_allclose(vb[va != 0] / va[va != 0], (1.5 * 30.0 - fc) / (0.5 * 30.0 - fc), rtol=1e-6)
    assert [m["ref_case"] for m in meta] == list(idx % 10)
    with pytest.raises(ValueError, match="--demand must exceed the friction share"):
        compare.case_inputs(compare.resolve(compare.CompareConfig(n=2, demand=(0.01,), horizon=2.0)), np.arange(2))


def test_demand_counts_the_disturbance_torques(default):
    """A sample needs more than u_max when the reference's rigid-body torque *less the draw's disturbance
    torques* (they add to J·θ̈ in the plant) exceeds it: a slow sine well within the limit, with a load
    step of −(u_max + 5) N·m at 0.1 s, is over the limit from the step on and not before (and, with the
    reference's own demand, never); a draw without disturbances gives the same bits with and without them."""
    from anfc_jax.sim import metrics, plant

    pl = default.plant
    ref = references.sine(0.01, 2.0, ramp=0.0)
    t = jnp.arange(0.0, 0.2, 1e-3)
    _, v, a = jax.vmap(lambda s: references.value_and_derivatives(ref, s))(t)
    own = metrics.demand_of(v, a, pl)
    assert float(jnp.max(own)) < 0.1 * pl.u_max
    np.testing.assert_array_equal(np.asarray(metrics.demand_of(v, a, pl, plant.disturbances_at(t, pl))),
                                  np.asarray(own))
    step = pl._replace(dl_step=-(pl.u_max + 5.0), dl_t_step=0.1)
    with_d = np.asarray(metrics.demand_of(v, a, step, plant.disturbances_at(t, step)))
    np.testing.assert_allclose(with_d[t >= 0.1], np.abs(np.asarray((pl.J_m + pl.J_l) * a + (pl.b_m + pl.b_l) * v)
                                                          + pl.u_max + 5.0)[t >= 0.1] + pl.Fc_m + pl.Fc_l, rtol=1e-12)
    assert np.array_equal(with_d > pl.u_max, np.asarray(t >= 0.1))
    # and the loop's metrics use it: PID over 0.2 s, the over-limit samples are those after the step
    cfg = default.sim.replace(horizon=0.2, demand=True, div_error=np.inf)
    m = rollout("pid", default.params("pid"), step, ref, default.spec, cfg).metrics
    assert float(m["t_over_first"]) == pytest.approx(0.1, abs=1.5e-3) and float(m["t_over_last"]) == pytest.approx(0.199)
    assert float(m["demand_share"]) == pytest.approx(0.5, abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["p2p", "sine"])
def test_demand_metrics_match_the_trajectory(default, which):
    """The over-limit metrics accumulated in the scan equal the same figures taken from the recorded run
    (a p2p burst pair; a sine at ≈ 1.07× u_max, over the limit only near its demand peaks). Over the 6 s
    of test_braking_curve_shortens_the_recovery_after_a_burst: the p2p run is that test's compiled loop."""
    cfg = default.sim.replace(horizon=6.0, demand=True, div_error=np.inf)
    ref = _p2p(4.0, 0.3) if which == "p2p" else references.sine(0.5, 1 / 2.7, ramp=1.0)
    pl = default.plant
    r = rollout("anfc", default.params("anfc"), pl, ref, default.spec, cfg)
    m = {k: float(v) for k, v in r.metrics.items() if np.ndim(v) == 0}
    t = np.asarray(r.record.t)
    e1 = np.abs(np.asarray(r.record.e[:, 0]))
    _, v, a = (np.asarray(x) for x in jax.vmap(lambda s: references.value_and_derivatives(ref, s))(jnp.asarray(t)))
    over = np.abs((pl.J_m + pl.J_l) * a + (pl.b_m + pl.b_l) * v) + pl.Fc_m + pl.Fc_l > pl.u_max
    assert 0 < np.sum(over) < over.size
    first, last = t[over][0], t[over][-1]
    assert m["t_over_first"] == first and m["t_over_last"] == last
    assert m["demand_share"] == pytest.approx(np.mean(over), rel=1e-12)
    assert m["max_abs_e1_over"] == np.max(e1[(t >= first) & (t <= last)])
    if last < t[-1]:
        assert m["max_abs_e1_post"] == np.max(e1[t > last])
    else:
        assert np.isnan(m["max_abs_e1_post"])
    viol = np.asarray(r.record.viol[:, 0])
    back = np.inf if viol[-1] else max(t[viol][-1] + cfg.h - last, 0.0) if viol.any() else 0.0
    assert m["t_reenter_f1"] == pytest.approx(back, abs=1e-12)
    if which == "p2p":
        assert 0.0 < m["t_reenter_f1"] < 2.0 and not over[-1]
    else:  # the peak error lags the demand peaks: it lies between over-limit samples
        k = np.argmax(np.where((t >= first) & (t <= last), e1, -1.0))
        assert not over[k]


def test_compare_demand_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    from anfc_jax.cli.main import main

    for args, what in ((["--demand", "-1"], "--demand must be numbers > 0"),
                       (["--demand", "1.5,x"], "not a number"),
                       (["--demand", "1.5,1.5"], "each demand at most once"),
                       (["--demand", "2", "--div-error", "0"], "--div-error must be a number > 0")):
        out = tmp_path / "c"
        assert main(["compare", "--n", "2", "--horizon", "1", "--out", str(out), *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and what in err[0], err
        assert not out.exists()


@pytest.mark.slow
def test_compare_demand_end_to_end(tmp_path):
    """A small `anfc compare --demand`: rows per demand, demand.json, the table and the figure."""
    from anfc_jax.cli.main import main
    from anfc_jax.experiments import storage

    out = tmp_path / "c"
    assert main(["compare", "--n", "4", "--demand", "1.5,3", "--families", "p2p,sine", "--plants", "nominal",
                 "--horizon", "3", "--out", str(out), "--no-progress", "--worst", "0"]) == 0
    rows = storage.read_csv(str(out / "runs.csv"))
    assert len(rows) == 3 * 4 * 2
    assert {r["demand"] for r in rows} == {1.5, 3.0}
    assert all(r[k] is not None for r in rows for k in ("t_over_last", "max_abs_e1_over"))
    d = json.loads((out / "demand.json").read_text())
    assert set(d) == {"1.5", "3"} and set(d["3"]) == {"anfc", "anc", "pid"}
    assert d["1.5"]["anfc"]["runs"] == 4
    assert "Torque demand" in (out / "summary.md").read_text()
    assert os.path.getsize(out / "demand_e1.png") > 1000
    # --worst 0: the other figures, no worst-run figure (it crashed in plt.subplots(0, k) before)
    assert os.path.getsize(out / "cdf_max_e1.png") > 1000 and not (out / "worst_trajectories.png").exists()
    cfg = json.loads((out / "config.json").read_text())["config"]
    assert cfg["demand"] == [1.5, 3.0] and cfg["sims"]["anfc"]["div_error"] == float("inf")  # the default there
