"""Tuning: parameter space, loss vs the rollout record, gradients vs finite differences,
optax steps, checkpoint/resume, bad input. Short horizons (x64 on in conftest)."""
from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from tuning import cascade, cli, loss as loss_mod, optimize, problem, run, space as space_mod

from anfc_jax.sim import rollout as _rollout

H = 0.3  # s: short horizon for everything that compiles a gradient


def _objective(preset_name="default", params="k,phiinf2,lam1_2", horizon=H, batch=2, perturb=0.1):
    c = run.TuneConfig(preset=preset_name, controller="anfc", params=params, horizon=horizon, batch=batch,
                       perturb=perturb, init="start")
    s = run.validate(c)
    pre = s.preset
    plants, refs = problem.training_set(pre, batch, perturb, 0)
    base = pre.params("anfc")
    obj = run.make_objective(s, base, pre.sim.gain_form, plants, refs, pre.spec, run._start_phiinf(base, pre.spec))
    return s, obj, jnp.asarray(s.space.encode(base))


# ------------------------------------------------------------------ parameter space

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
    ("k", {"k": (10.0, 1.0)}, None),  # inverted bounds are caught by parse_bounds (below)
])
def test_space_bad_names(params, bounds, match):
    if match is None:
        with pytest.raises(ValueError, match="lower bound must be < upper bound"):
            space_mod.parse_bounds("k=10:1")
        return
    with pytest.raises(ValueError, match=match):
        space_mod.make_space("anfc", params, bounds)


def test_start_outside_bounds_is_refused():
    sp = space_mod.make_space("anfc", "k1", {"k1": (10.0, 100.0)})
    with pytest.raises(ValueError, match=r"start point k1 = 1.68 is outside its bounds \(10, 100\)"):
        sp.encode(presets.get("default").params("anfc"))


def test_cascade_reproduces_the_working_set_on_the_default_model():
    pre = presets.get("paper")  # printed values, default model: the cascade must give SPEC §7's set
    p = cascade.cascade_params(pre, "anfc")
    np.testing.assert_allclose(p.phiinf, [0.028, 2.0, 0.2, 20.0], rtol=1e-12)
    np.testing.assert_allclose(p.k, 3 * np.array([20, 60, 150, 400.0]) * p.phiinf, rtol=1e-12)
    np.testing.assert_allclose(p.lam[2], [15, 120, 1500, 800], rtol=1e-12)
    np.testing.assert_allclose(p.phi0, [0.12, 8.571428571428571, 0.8571428571428571, 85.71428571428571],
                               rtol=1e-12)  # F1 = spec; inner funnels widen like F1 (φ0 = φ∞·0.12/0.028)
    d = presets.get("default").params("anfc")  # the default preset's gains, CTDs and φ∞
    for f in ("k", "lam", "phiinf", "a"):
        np.testing.assert_allclose(getattr(p, f), getattr(d, f), rtol=1e-12)
    soft = pre.model._replace(k=250.0)  # half the resonance -> half the bandwidths, λ3, λ4 / 4
    p2 = cascade.cascade_params(pre.replace(model=soft), "anfc")
    np.testing.assert_allclose(cascade.bandwidths(soft, 1e-3), [10, 30, 75, 200], rtol=1e-12)
    np.testing.assert_allclose(p2.lam[0], [7.5, 60, 375, 200], rtol=1e-12)
    # ω4 is capped by the sample rate: a stiffer shaft does not raise it above 0.4/h
    np.testing.assert_allclose(cascade.bandwidths(pre.model._replace(k=4000.0), 1e-3)[3], 400.0)


# ------------------------------------------------------------------ loss vs record, gradients

def test_online_loss_matches_the_rollout_record():
    s, obj, u = _objective()
    L, parts = obj.value(u)
    pre = s.preset
    cfg = pre.sim.replace(horizon=H, record=True)
    lc = s.lc
    for b in range(2):
        plant = jax.tree_util.tree_map(lambda x: x[b], obj.plants)
        ref = jax.tree_util.tree_map(lambda x: x[b], obj.refs)
        params = s.space.apply(u, pre.params("anfc"))  # the same (round-tripped) parameters
        rec = _rollout.rollout("anfc", params, plant, ref, pre.spec, cfg).record
        e, F, u_rec = np.asarray(rec.e), np.asarray(rec.F), np.asarray(rec.u)
        bar = lc.softness * np.logaddexp(0, (np.abs(e) / F - lc.onset) / lc.softness)
        track = np.sqrt(np.mean((e[:, 0] / 0.028) ** 2) + 1e-12)
        eff = np.mean((u_rec / plant.u_max) ** 2)
        du = np.diff(u_rec, prepend=u_rec[0])
        per_run = (lc.barrier * bar.mean(axis=0).sum() / 4 + lc.track * track + lc.effort * eff
                   + lc.smooth * np.mean((du / plant.u_max) ** 2))
        if b == 0:
            total = per_run / 2
        else:
            total += per_run / 2
    assert not np.asarray(rec.diverged).any()
    np.testing.assert_allclose(float(L), total, rtol=1e-12)


def test_gradient_matches_central_finite_differences():
    s, obj, u = _objective()
    (L, _), g = obj.value_and_grad(u)
    assert np.all(np.isfinite(np.asarray(g))) and np.linalg.norm(np.asarray(g)) > 1e-3
    # The CTD's smoothed power |δ|^p·sgn(δ) has a curvature ~ ε^(p-2) near δ = 0, so the loss has
    # fine structure: central differences converge to the AD gradient only for small steps
    # (measured: rel. error 8e-4 at 1e-5, 2e-6 at 1e-6, 1e-6 at 1e-7).
    eps = 1e-7
    fd = []
    for i in range(u.size):
        d = jnp.zeros_like(u).at[i].set(eps)
        fd.append((float(obj.value(u + d)[0]) - float(obj.value(u - d)[0])) / (2 * eps))
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5)


def test_two_level_checkpointing_gives_the_same_gradient():
    s, obj, u = _objective()
    (L, _), g = obj.value_and_grad(u)
    seg = run.make_objective(s.__class__(s.cfg.replace(segment=70), s.preset, s.space, s.lc, s.adam),
                             obj.base, s.preset.sim.gain_form, obj.plants, obj.refs, obj.spec, obj.phiinf_start)
    assert seg.static.segment == 70  # 4 segments of 70 samples and a tail of 20
    (L2, _), g2 = seg.value_and_grad(u)
    assert float(L2) == pytest.approx(float(L), rel=1e-13)
    np.testing.assert_allclose(np.asarray(g2), np.asarray(g), rtol=1e-10)


def test_cmaes_runner_minimises_and_treats_nan_as_bad():
    target = np.array([0.5, -1.0, 2.0])

    def pop(U):
        U = np.asarray(U)
        v = np.sum((U - target) ** 2, axis=1)
        return np.where(U[:, 0] > 1.5, np.nan, v)  # NaN region must never look good

    r = optimize.run_cmaes(pop, np.zeros(3), -5 * np.ones(3), 5 * np.ones(3), 1.0, 8, 60, seed=1)
    assert r["loss"] < 1e-4 and np.all(np.abs(r["u"] - target) < 1e-2)
    assert len(r["history"]) == 60


def test_a_few_adam_steps_lower_the_loss():
    s, obj, u = _objective()
    c = optimize.AdamConfig(steps=6, lr=0.05, patience=0)
    st = optimize.run_adam(obj.value_and_grad, optimize.init_state(u, c), c)
    losses = [h["loss"] for h in st["history"]]
    assert len(losses) == 6
    assert losses[-1] < 0.8 * losses[0], losses
    assert st["best_loss"] == min(losses)


def test_diverging_start_gives_finite_loss_and_gradient():
    """The paper preset diverges within ~0.1 s: loss and gradient must stay finite."""
    s, obj, u = _objective("paper", params="k,lam,phiinf2,phiinf3,phiinf4", horizon=0.4)
    (L, parts), g = obj.value_and_grad(u)
    assert float(parts["diverged_runs"]) == 2.0  # both runs diverge
    assert float(parts["diverged"]) > 10.0  # most of the horizon is lost: 100·fraction
    assert np.isfinite(float(L)) and np.all(np.isfinite(np.asarray(g)))
    assert np.linalg.norm(np.asarray(g)) > 0


# ------------------------------------------------------------------ CLI: resume and bad input

SMALL = ["--preset", "default", "--controller", "anfc", "--params", "k,phiinf2,lam1_2", "--horizon", str(H),
         "--batch", "2", "--steps", "4", "--checkpoint-every", "2", "--holdout", "3", "--holdout-horizon", "0.5",
         "--init", "start", "--quiet", "--lr", "0.05"]


def _final(out):
    with np.load(os.path.join(out, "checkpoint.npz")) as z:
        return z["best_u"].copy(), z["u"].copy()


def test_resume_equals_uninterrupted(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    assert cli.main(SMALL + ["--out", a, "--no-figures"]) == 0
    assert cli.main(SMALL + ["--out", b, "--stop-after", "2", "--no-figures"]) == 0
    assert not os.path.exists(os.path.join(b, "tuned.toml"))  # stopped at its first checkpoint
    with np.load(os.path.join(b, "checkpoint.npz")) as z:
        assert json.loads(str(z["meta"]))["step"] == 2
    assert cli.main(SMALL + ["--out", b, "--resume"]) == 0
    ua, ub = _final(a), _final(b)
    np.testing.assert_array_equal(ua[0], ub[0])
    np.testing.assert_array_equal(ua[1], ub[1])
    ha = json.load(open(os.path.join(a, "history.json")))
    hb = json.load(open(os.path.join(b, "history.json")))
    assert [h["loss"] for h in ha["steps"]] == [h["loss"] for h in hb["steps"]]
    assert set(hb["steps"][0]) >= {"loss", "barrier", "track", "effort", "smooth", "diverged", "grad_norm", "wall_s"}
    for f in ("tuned.toml", "history.json", "loss.png", "before_after.png"):
        assert os.path.getsize(os.path.join(b, f)) > 0
    tuned = presets.load(os.path.join(b, "tuned.toml"))  # a complete preset the simulator accepts
    assert tuned.anfc.k[0] == pytest.approx(ha["tuned"]["k1"], rel=1e-12)
    assert tuned.anfc.phiinf[1] == pytest.approx(ha["tuned"]["phiinf2"], rel=1e-12)
    assert tuned.anfc.phi0[1] == presets.get("default").anfc.phi0[1]  # ratio tie: constant F2 stays constant
    assert ha["tuned"]["k1"] != pytest.approx(presets.get("default").anfc.k[0], rel=1e-3)  # it moved

    # a different configuration on --resume: one message naming the field, exit 2, nothing overwritten
    before = {f: open(os.path.join(b, f), "rb").read() for f in ("checkpoint.npz", "history.json", "tuned.toml")}
    bad = [x if x != "0.05" else "0.07" for x in SMALL]
    assert cli.main(bad + ["--out", b, "--resume"]) == 2
    assert cli.main(SMALL + ["--out", b]) == 2  # checkpoint present, no --resume
    for f, data in before.items():
        assert open(os.path.join(b, f), "rb").read() == data


@pytest.mark.parametrize("extra,msg", [
    (["--params", "k,nope"], "unknown parameter 'nope'"),
    (["--params", ","], "empty"),
    (["--bounds", "k=5:1"], "lower bound must be < upper bound, got 5:1"),
    (["--bounds", "k1=10:100"], "start point k1 = 1.68 is outside its bounds"),
    (["--batch", "0"], "--batch must be an integer >= 1, got 0"),
    (["--steps", "-3"], "--steps must be an integer >= 1, got -3"),
    (["--controller", "lqr"], "--controller must be one of"),
    (["--preset", "nosuch"], "unknown preset 'nosuch'"),
    (["--resume"], "no checkpoint"),
])
def test_bad_input_one_line_exit_2(tmp_path, capsys, extra, msg):
    out = str(tmp_path / "o")
    args = ["--preset", "default", "--steps", "2", "--batch", "1", "--init", "start", "--out", out, "--quiet"] + extra
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("anfc-tune: error:") and msg in err[0], err
    assert not os.path.exists(out)


def test_cvar_and_worst_aggregate():
    v = jnp.array([1.0, 5.0, 2.0, 4.0])
    lc = loss_mod.LossConfig()
    assert float(loss_mod.aggregate(v, lc)) == 3.0
    assert float(loss_mod.aggregate(v, lc.replace(aggregate="worst"))) == 5.0
    assert float(loss_mod.aggregate(v, lc.replace(aggregate="cvar", cvar_alpha=0.5))) == 4.5
