"""The NumPy reference of benchmarks/ agrees with the JAX rollout (an independent check of both)."""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import numpy_ref as nr  # noqa: E402

from anfc_jax.config import presets  # noqa: E402
from anfc_jax.sim import references  # noqa: E402
from anfc_jax.sim.rollout import batch_rollout  # noqa: E402

# every test compiles its own closed loops against a second implementation: the full suite's
pytestmark = pytest.mark.slow


def _printed(params):
    """The DSC law numpy_ref implements: no saturation compensation (derivation §4b), the CTD reference
    feed-forward, no adaptation gate, braking curve or inner floor (§4d–4f; `default` has them since issue 19)."""
    return nr.implemented_law(params)


@pytest.mark.parametrize("controller", ["anfc", "anc"])
def test_numpy_reference_agrees_with_jax(controller):
    p = presets.get("default")
    sim = p.sim.replace(horizon=0.3)
    refs = references.stack([references.paper_case("case1", p.ramp), references.paper_case("case2", p.ramp),
                             references.make_ref([2.0, 1.0], [1.5, 0.7], [0.3, 1.0], chirp=(0.5, 0.2, 2.0, 3.0),
                                                 moves=[(0.05, 0.2, 0.4)], offset=0.1, ramp=0.25)])
    params = _printed(p.params(controller))
    r = batch_rollout(controller, sim, params, p.plant, refs, p.spec, axes=(None, None, 0, None))
    o = nr.simulate(nr.to_numpy(params), nr.to_numpy(p.plant), nr.to_numpy(refs), nr.to_numpy(p.spec), sim.n_steps,
                    h=sim.h, substeps=sim.substeps, funnel_on=controller == "anfc", gain_form=sim.gain_form,
                    transient=sim.transient, record=True)
    xj = np.moveaxis(np.asarray(r.record.x), 1, 0)
    assert np.max(np.abs(xj - o.traj)) <= 1e-9
    assert np.max(np.abs(np.asarray(r.x_final) - o.x)) <= 1e-9
    assert np.max(np.abs(np.moveaxis(np.asarray(r.record.e), 1, 0) - o.e)) <= 1e-9
    for k in ("max_abs_e1", "rms_e1", "peak_abs_u", "violation_fraction_per_surface"):
        np.testing.assert_allclose(np.asarray(r.metrics[k]), o.metrics[k], rtol=1e-9)
    # the paper cases track; the third (offset start, fast chirp) loses the reference at 0.274 s
    np.testing.assert_array_equal(np.asarray(r.diverged), o.metrics["diverged"])
    np.testing.assert_allclose(np.asarray(r.metrics["t_diverged"]), o.metrics["t_diverged"], atol=1e-12)
    assert not np.any(o.metrics["diverged"][:2])


def test_numpy_reference_freezes_a_diverged_run_like_jax():
    """Raw sine from rest with the paper's printed gains (|e1| > 1 rad near 0.35 s): both flag it at the same sample."""
    p = presets.get("paper")
    sim = p.sim.replace(horizon=0.5)
    refs = references.stack([references.paper_case("case1", 0.0)])
    params = p.params("anfc")
    r = batch_rollout("anfc", sim, params, p.plant, refs, p.spec, axes=(None, None, 0, None))
    o = nr.simulate(nr.to_numpy(params), nr.to_numpy(p.plant), nr.to_numpy(refs), nr.to_numpy(p.spec), sim.n_steps,
                    h=sim.h, substeps=sim.substeps, gain_form=sim.gain_form, transient=sim.transient)
    assert bool(np.asarray(r.diverged)[0]) and bool(o.metrics["diverged"][0])
    assert float(np.asarray(r.metrics["t_diverged"])[0]) == pytest.approx(float(o.metrics["t_diverged"][0]), abs=1e-12)
    assert np.all(np.isfinite(o.x))


@pytest.mark.parametrize("plant_change", [{}, {"Fs_m": 0.3, "deadzone": 1.0, "dl_amp": 0.5, "dl_freq": 2.0}])
def test_narrowed_numpy_loop_does_the_jax_loops_work(plant_change):
    """The timed NumPy competitor skips what the narrowed JAX loop skips (no Stribeck hump, one
    backlash kind, no disturbances, no chirp) and still agrees with it to 1e-9; with the terms
    present (second plant) the narrowed structure keeps them."""
    from anfc_jax.sim.rollout import narrow

    p = presets.get("default")
    plant = p.plant._replace(**plant_change)
    sim = p.sim.replace(horizon=0.3)
    refs = references.stack([references.paper_case("case1", p.ramp), references.paper_case("case2", p.ramp)])
    st = narrow(sim, plant, refs)
    assert (st.plant_structure.disturbance, st.chirp) == (bool(plant_change), False)
    st = narrow(st, plant, refs, p.params("anfc"))
    assert st.ctd_m == 0.5
    kw = {"structure": tuple(st.plant_structure), "chirp": st.chirp, "ctd_m": st.ctd_m}
    params = _printed(p.params("anfc"))
    r = batch_rollout("anfc", sim, params, plant, refs, p.spec, axes=(None, None, 0, None))
    o = nr.simulate(nr.to_numpy(params), nr.to_numpy(plant), nr.to_numpy(refs), nr.to_numpy(p.spec), sim.n_steps,
                    h=sim.h, substeps=sim.substeps, gain_form=sim.gain_form, transient=sim.transient, record=True, **kw)
    assert np.max(np.abs(np.moveaxis(np.asarray(r.record.x), 1, 0) - o.traj)) <= 1e-9
    if plant_change:  # the same narrowed NumPy loop without the disturbance is measurably off
        o2 = nr.simulate(nr.to_numpy(params), nr.to_numpy(plant), nr.to_numpy(refs), nr.to_numpy(p.spec),
                         sim.n_steps, h=sim.h, substeps=sim.substeps, gain_form=sim.gain_form,
                         transient=sim.transient, structure=(True, "hard", False))
        assert np.max(np.abs(o2.x - o.x)) > 1e-6


def test_current_step_equals_the_step_before_the_performance_work():
    """benchmarks/equivalence.py: one sample of the current (narrowed) step applied to the carry
    of the original loop (commit before issue 10) gives the original's numbers exactly.
    Whole runs: over this short horizon the jit/no-jit floor is itself ~1e-16, so the runs are
    held to the per-sample bound grown over 30 samples (1e-13); over 2 s the script measures
    them 100× inside the floor (benchmarks/README.md)."""
    import equivalence
    from common import commit_available

    if not commit_available(equivalence.DEFAULT_COMMIT):
        pytest.skip(f"commit {equivalence.DEFAULT_COMMIT} not in the local history (shallow clone)")
    # with the CTD exponent traced as in the original, one sample is the original's bit for bit (the
    # static m = 0.5 of rollout() takes its powers from square roots, a few ulp from the general power:
    # up to 5 ulp of the carry inside the C³ ramp-in, where the CTD values are ~1e-8; the runs below use it)
    res = equivalence.compare(horizon=0.03, controllers=("anfc",), generic_m=True)
    assert set(res["one_sample"]) == {"anfc case1", "anfc case2", "anfc 8 sines"}
    # bit for bit on the paper cases; on the vmapped batch of 8 sines within 4 ulp of each leaf's
    # largest element: with XLA:CPU's older loop emitters (the compile flag of anfc_jax/__init__.py)
    # the two steps, different code for the same arithmetic in one program, are fused differently
    # (measured: 4.7e-16 = 2.1 ulp in one ESN weight at sample 7; bitwise with the MLIR emitters)
    for name, v in res["one_sample"].items():
        bound = 0.0 if name != "anfc 8 sines" else 4 * np.finfo(float).eps
        assert v["carry"] <= bound and v["outputs"] <= bound, (name, v)
    for r in res["runs"]:
        assert r["current_vs_original"] <= 1e-13 and r["metrics"] <= 1e-13, r


def test_numpy_reference_has_the_shaft_damping():
    """numpy_ref mirrors c_s in the plant (T_s + c_s·(x4 − x2)) and in the DSC law, and refuses a
    structure that would leave a non-zero c_s out."""
    p = presets.get("default")
    sim = p.sim.replace(horizon=0.3)
    refs = references.stack([references.paper_case("case1", p.ramp), references.sine(0.5, 0.5, ramp=p.ramp)])
    plant = p.plant._replace(c_s=0.4)
    params = _printed(p.params("anfc"))
    params = params._replace(model=params.model._replace(c_s=0.3))
    r = batch_rollout("anfc", sim, params, plant, refs, p.spec, axes=(None, None, 0, None))
    run = lambda pl, q, **kw: nr.simulate(nr.to_numpy(q), nr.to_numpy(pl), nr.to_numpy(refs),  # noqa: E731
                                          nr.to_numpy(p.spec), sim.n_steps, h=sim.h, substeps=sim.substeps,
                                          gain_form=sim.gain_form, transient=sim.transient, **kw)
    o = run(plant, params)
    assert np.max(np.abs(np.asarray(r.x_final) - o.x)) <= 1e-9
    undamped = run(plant._replace(c_s=0.0), params._replace(model=params.model._replace(c_s=0.0)))
    assert np.max(np.abs(undamped.x - o.x)) > 1e-6  # the damping moved the runs
    with pytest.raises(ValueError, match="c_s"):
        run(plant, params, structure=(True, "blend", True, False))


def test_reentry_bound_is_the_rigid_body_first_entry_of_solve_ivp():
    """benchmarks/reentry_bound.first_entry against an independent integration: J·θ̈ = ±u_max − b·θ̇
    (full torque toward the reference), solve_ivp's event |θ − x_d| = F; a lag of 5 rad from rest, one
    of 5 rad starting 10 rad/s the wrong way (it must first turn round), and the mirror image (same time)."""
    from scipy.integrate import solve_ivp

    import reentry_bound as rb

    J, b, u, F = 0.21, 1.0, 30.0, 0.02
    V, tau = u / b, J / b
    t = np.arange(0.0, 3.0, 1e-4)
    for theta0, v0 in ((-5.0, 0.0), (-5.0, -10.0), (5.0, 10.0)):
        s = np.sign(-theta0)
        ev = lambda _t, y: abs(y[0]) - F
        ev.terminal = True
        sol = solve_ivp(lambda _t, y: [y[1], (s * u - b * y[1]) / J], (0.0, 3.0), [theta0, v0], events=ev,
                        rtol=1e-10, atol=1e-12)
        want = float(sol.t_events[0][0])
        got = rb.first_entry(t, theta0, v0, np.zeros_like(t), np.full_like(t, F), V, tau)
        assert abs(got - want) <= 1e-4, (theta0, v0, got, want)  # the first grid time at or after the event
    # turning round costs time, a start already moving toward the reference saves it
    rest = rb.first_entry(t, -5.0, 0.0, 0 * t, F + 0 * t, V, tau)
    assert rb.first_entry(t, -5.0, -10.0, 0 * t, F + 0 * t, V, tau) > rest > rb.first_entry(t, -5.0, 10.0, 0 * t, F + 0 * t, V, tau)
    # a reference that runs toward the load meets it sooner; one that never comes within reach: inf
    assert rb.first_entry(t, -5.0, 0.0, -3.0 * t, F + 0 * t, V, tau) < rb.first_entry(t, -5.0, 0.0, 0 * t, F + 0 * t, V, tau)
    assert rb.first_entry(t, -5.0, 0.0, 40.0 * t, F + 0 * t, V, tau) == np.inf


def test_reentry_settle_bound_is_the_one_switch_arc_of_solve_ivp():
    """benchmarks/reentry_bound.first_settle against an independent shooting: accelerate at +U_a for s,
    then brake at −U_b until θ̇ = v_f = √(4·a_rel·F) (solve_ivp with events), s found by brentq so that
    the arc ends at θ = −F: the earliest time the body can be inside F of a resting reference slowly
    enough to stay. It costs time against the first touch, nothing as a_rel → ∞, and a bound that
    ignores braking would pass this test only at a_rel = ∞."""
    from scipy.integrate import solve_ivp
    from scipy.optimize import brentq

    import reentry_bound as rb

    J, b, Ua, Ub, F, a_rel = 0.21, 1.0, 30.0, 31.0, 0.02, 200.0
    vf = np.sqrt(4.0 * a_rel * F)
    t = np.arange(0.0, 3.0, 1e-4)
    z = np.zeros_like(t)
    for theta0, v0 in ((-5.0, 0.0), (-5.0, -10.0), (-12.0, 25.0), (5.0, 10.0)):
        sgn = np.sign(-theta0)

        def arc(sw):
            a = solve_ivp(lambda _t, y: [y[1], (Ua - b * y[1]) / J], (0.0, sw), [sgn * theta0, sgn * v0],
                          rtol=1e-11, atol=1e-12) if sw > 0 else None
            y0 = a.y[:, -1] if a is not None else [sgn * theta0, sgn * v0]
            if y0[1] <= vf:  # slow enough without braking
                return sw, float(y0[0])
            ev = lambda _t, y: y[1] - vf
            ev.terminal, ev.direction = True, -1
            br = solve_ivp(lambda _t, y: [y[1], (-Ub - b * y[1]) / J], (0.0, 5.0), y0, events=ev, rtol=1e-11,
                           atol=1e-12)
            return sw + float(br.t_events[0][0]), float(br.y_events[0][0][0])

        sw = brentq(lambda x: arc(x)[1] + F, 0.0, 2.0, xtol=1e-12)
        want = arc(sw)[0]
        got = rb.first_settle(t, theta0, v0, z, F + z, Ua, Ub, J, b, a_rel)
        assert abs(got - want) <= 2e-4, (theta0, v0, got, want)  # the first grid time at or after it
        touch = rb.first_entry(t, theta0, v0, z, F + z, Ua / b, J / b)
        assert got > touch + 0.01  # stopping within the funnel costs time
        assert rb.first_settle(t, theta0, v0, z, F + z, Ua, Ub, J, b, np.inf) == touch
    # a reference that runs toward the load is met sooner; one that never comes within reach: inf
    assert rb.first_settle(t, -5.0, 0.0, -3.0 * t, F + z, Ua, Ub, J, b, a_rel) < rb.first_settle(
        t, -5.0, 0.0, z, F + z, Ua, Ub, J, b, a_rel)
    assert rb.first_settle(t, -5.0, 0.0, 40.0 * t, F + z, Ua, Ub, J, b, a_rel) == np.inf
