"""Tuning without gradients: the parameter space, bounds, the registry-derived families, the
model-based cascade start (in closed loop on another plant) and the batch aggregation."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.sim import controllers, references, rollout
from tuning import cascade, loss as loss_mod, space as space_mod


def test_space_roundtrip_and_bounds():
    pre = presets.get("default")
    sp = space_mod.make_space("anfc", "k,lam2,m1,phiinf3,gamma", {"k": (0.1, 1e6), "m1": (0.1, 0.9)})
    assert sp.size == 4 + 4 + 1 + 1 + 2
    p = pre.params("anfc")
    p = p._replace(phi0=np.array([0.12, 8.6, 0.86, 86.0]))  # widening inner funnels (tie below)
    u = sp.encode(p)
    np.testing.assert_allclose(np.asarray(sp.decode(u)), sp.values(p), rtol=1e-12)
    # far outside in u: values stay strictly inside the bounds, gradient is not cut to 0 inside
    v = np.asarray(sp.decode(u + 1e3))
    lo = np.array([e.lo for e in sp.entries])
    hi = np.array([e.hi for e in sp.entries])
    assert np.all(v <= hi * (1 + 1e-12)) and np.all(v > lo)
    g = jax.grad(lambda uu: jnp.sum(jnp.log(sp.decode(uu))))(jnp.asarray(u))
    assert np.all(np.abs(np.asarray(g)[[0, 1, 2, 3]] - 1.0) < 1e-3)  # log-gain entries: slope 1 inside
    applied = sp.apply(u + 0.1, p)
    np.testing.assert_allclose(np.asarray(applied.k), np.asarray(p.k) * np.exp(0.1), rtol=1e-4)  # walls: e^(-d/τ) ≈ 1e-5
    np.testing.assert_allclose(np.asarray(applied.lam)[0], np.asarray(p.lam)[0])  # frozen row
    # funnel tie: φ0_3 follows φ∞3 with the start ratio, φ0_2 untouched
    np.testing.assert_allclose(np.asarray(applied.phi0)[2] / np.asarray(applied.phiinf)[2],
                               p.phi0[2] / p.phiinf[2], rtol=1e-12)
    assert float(applied.phi0[1]) == p.phi0[1]


@pytest.mark.parametrize("params,bounds,match", [
    ("k,bogus", None, "unknown parameter 'bogus'"),
    ("", None, "empty"),
    ("k9", None, "out of range"),
    ("kp", None, "unknown parameter 'kp' for controller anfc"),
    ("k", {"k": (10.0, 1.0)}, r"--bounds: k: lower bound must be < upper bound, got 10:1"),  # inverted
    ("k3", {"k3": (5.0, 5.0)}, r"--bounds: k3: lower bound must be < upper bound, got 5:5"),  # empty
    ("k", {"k": (1.0, math.inf)}, r"--bounds: k: bounds must be finite"),
    ("k", {"k": (0.0, 10.0)}, r"--bounds: k1: lower bound must be > 0"),
    ("m", {"m": (0.2, 1.5)}, r"--bounds: m1: bounds must lie in \(0, 1\)"),
    ("k", {"k": (1.0,)}, r"--bounds: k: expected a pair of numbers"),
    ("k", {"lam": (1.0, 2.0)}, r"--bounds: 'lam' is not among the tuned parameters"),
])
def test_space_bad_names_and_bounds(params, bounds, match):
    with pytest.raises(ValueError, match=match):
        space_mod.make_space("anfc", params, bounds)


def test_parse_bounds_checks_its_text_and_the_range():
    assert space_mod.parse_bounds("k=1:1e5, phiinf2=0.1:10") == {"k": (1.0, 1e5), "phiinf2": (0.1, 10.0)}
    for text, msg in [("k=10:1", "lower bound must be < upper bound, got 10:1"), ("k=1", "expected NAME=LO:HI"),
                      ("k=a:2", "must be numbers"), ("k=1:nan", "must be finite")]:
        with pytest.raises(ValueError, match=msg):
            space_mod.parse_bounds(text)


def test_families_follow_the_registry():
    """Funnel families exist exactly for controllers with funnels of their own, the DSC families
    for the DSC designs; every family a controller accepts names a leaf of its parameters."""
    pre = presets.get("default")
    for name in controllers.names():
        e = controllers.get(name)
        fams = {f for f in space_mod.FAMILIES if space_mod.applies(f, name)}
        assert ("phiinf" in fams) == e.own_funnel and ("lam" in fams) == e.dsc, name
        sp = space_mod.make_space(name, ",".join(sorted(fams)))
        assert np.all(np.isfinite(sp.values(pre.params(name))))
    with pytest.raises(ValueError, match=r"--controller must be one of \['anfc', 'anc', 'pid'\], got 'lqr'"):
        space_mod.make_space("lqr")


def test_start_outside_bounds_is_refused():
    sp = space_mod.make_space("anfc", "k1", {"k1": (10.0, 100.0)})
    with pytest.raises(ValueError, match=r"start point k1 = 1.68 is outside its bounds \(10, 100\)"):
        sp.encode(presets.get("default").params("anfc"))


def test_cascade_start_on_another_plant_keeps_f1():
    """From the printed (diverging) paper gains, the cascade derived for a softer, heavier
    model (k = 500 N·m/rad, J_l = 0.3 kg·m²) keeps case 1 inside F1 on that plant."""
    pre = presets.get("paper")
    soft = pre.replace(model=pre.model._replace(k=500.0, J_l=0.3), plant=pre.plant._replace(k=500.0, J_l=0.3))
    h = soft.sim.h
    w = cascade.bandwidths(soft.model, h)
    assert np.all(np.diff(w) > 0) and w[-1] <= 0.4 / h  # each loop faster than the one it serves
    w_r = math.sqrt(500.0 * (1 / 0.3 + 1 / soft.model.J_m))  # the model's resonance, rad/s
    assert w[-1] < 1.3 * w_r  # the innermost loop is set by the resonance, not the sample rate
    assert cascade.bandwidths(soft.model._replace(k=1e5), h)[-1] == pytest.approx(0.4 / h)  # capped
    p = cascade.cascade_params(soft, "anfc")
    np.testing.assert_array_equal(p.phiinf[0], soft.spec.phiinf[0])  # F1 stays the user's spec
    cfg = soft.sim.replace(gain_form="derived")  # 20 s
    res = rollout.rollout("anfc", p, soft.plant, references.paper_case("case1", ramp=soft.ramp), soft.spec, cfg)
    t, e, F = (np.asarray(x) for x in (res.record.t, res.record.e, res.record.F))
    assert not bool(res.diverged)
    ratio = np.abs(e[:, 0]) / F[:, 0]
    assert ratio.max() < 1.0 and ratio[t >= cfg.transient].max() < 0.5, (ratio.max(), ratio[t >= 2].max())


def test_cascade_is_only_for_dsc_controllers():
    non_dsc = [n for n in controllers.names() if not controllers.get(n).dsc]
    assert non_dsc
    for name in non_dsc:
        with pytest.raises(ValueError, match="defined for the DSC controllers"):
            cascade.cascade_params(presets.get("default"), name)


def test_cvar_and_worst_aggregate():
    v = jnp.array([1.0, 5.0, 2.0, 4.0])
    lc = loss_mod.LossConfig()
    assert float(loss_mod.aggregate(v, lc)) == 3.0
    assert float(loss_mod.aggregate(v, lc.replace(aggregate="worst"))) == 5.0
    assert float(loss_mod.aggregate(v, lc.replace(aggregate="cvar", cvar_alpha=0.5))) == 4.5
    assert float(loss_mod.aggregate(v, lc.replace(aggregate="cvar", cvar_alpha=0.3))) == 4.5  # ⌈0.3·4⌉ = 2


def test_parse_weights():
    lc = loss_mod.parse_weights("barrier=3, effort=0", loss_mod.LossConfig())
    assert (lc.barrier, lc.effort, lc.track) == (3.0, 0.0, 1.0)
    for text, msg in [("nope=1", "unknown weight 'nope'"), ("track=-1", "finite number >= 0"), ("track", "NAME=VALUE")]:
        with pytest.raises(ValueError, match=msg):
            loss_mod.parse_weights(text, loss_mod.LossConfig())


def test_entry_names_parse_back():
    """Every entry's name selects exactly that entry (families ending in a digit included)."""
    for name in controllers.names():
        fams = [f for f in space_mod.FAMILIES if space_mod.applies(f, name)]
        for e in space_mod.make_space(name, ",".join(fams)).entries:
            assert space_mod.make_space(name, e.name).entries == (e,), e.name
    assert [e.name for e in space_mod.make_space("anfc", "phi0").entries] == ["phi01", "phi02", "phi03", "phi04"]
