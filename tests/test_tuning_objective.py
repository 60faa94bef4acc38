"""The tuning objective: its batch (shared generators), the loss against the rollout record,
gradients against finite differences, two-level checkpointing, a diverging start, optimisers.
Short horizons (x64 on in conftest)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.sim import references, rollout
from tuning import config, optimize, problem

H = 0.3  # s: short horizon for everything that compiles a gradient
B = 3  # the paper's two cases and one random case


def _objective(preset_name="default", params="k,phiinf2,lam1_2", horizon=H, batch=B, perturb=0.1):
    c = config.TuneConfig(preset=preset_name, controller="anfc", params=params, horizon=horizon, batch=batch,
                          perturb=perturb, init="start")
    s = config.validate(c)
    pre = s.preset
    plants, refs = problem.training_set(pre, batch, perturb, 0, horizon)
    obj = problem.make_objective(s, pre.params("anfc"), pre.sim.gain_form, plants, refs, pre.spec)
    return s, obj, jnp.asarray(s.space.encode(pre.params("anfc")))


def _row(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


# ------------------------------------------------------------------ the batch

def test_training_batch_paper_cases_first_then_perturbed_draws():
    pre = presets.get("default")
    p = 0.1
    plants, refs = problem.training_set(pre, 5, p, 7, 0.5)  # (horizons and sizes as in the CLI tests)
    for i, case in enumerate(references.PAPER_CASES):  # the paper's cases on the nominal plant
        assert _row(plants, i) == tuple(float(v) for v in pre.plant)
        np.testing.assert_array_equal(_row(refs, i).amp, references.paper_case(case, ramp=pre.ramp).amp)
    for i in range(2, 5):
        q = _row(plants, i)
        f = {n: getattr(q, n) / getattr(pre.plant, n) for n in ("J_m", "J_l", "b_m", "b_l", "k", "alpha", "Fc_m")}
        assert all(1 - p <= v <= 1 + p for v in f.values()) and len(set(f.values())) == len(f)
        assert q.r * q.alpha == pytest.approx(pre.plant.r * pre.plant.alpha, rel=1e-12)  # backlash shape kept
        assert q.Fs_m / q.Fc_m == pytest.approx(pre.plant.Fs_m / pre.plant.Fc_m, rel=1e-12)
        assert (q.u_max, q.deadzone) == (pre.plant.u_max, pre.plant.deadzone)  # only the named fields move
        assert np.count_nonzero(_row(refs, i).freq) >= 1 and np.all(np.asarray(_row(refs, i).freq) < 1.0)
    # a case does not depend on the batch size (periods are not rescaled with the horizon)
    p3, r3 = problem.training_set(pre, 3, p, 7, H)
    assert _row(p3, 2) == _row(plants, 2)
    np.testing.assert_array_equal(r3.freq[2], refs.freq[2])
    hp, hr = problem.holdout_set(pre, 3, p, 7, 0.5)  # another seed: other draws
    assert not np.any(np.isin(hr.freq[:, 0], refs.freq[:, 0])) and not np.any(np.isin(hp.k, plants.k[2:]))
    nominal, _ = problem.training_set(pre, 3, 0.0, 7, H)  # --perturb 0: every plant nominal
    assert _row(nominal, 2) == tuple(float(v) for v in pre.plant)


# ------------------------------------------------------------------ loss vs record, gradients

def test_online_loss_matches_the_rollout_record():
    s, obj, u = _objective()
    L, parts = obj.value(u)
    pre = s.preset
    cfg = pre.sim.replace(horizon=H, record=True)
    lc = s.lc
    params = s.space.apply(u, pre.params("anfc"))  # the same (round-tripped) parameters
    per_run = []
    for b in range(B):
        plant = _row(obj.plants, b)
        rec = rollout.rollout("anfc", params, plant, _row(obj.refs, b), pre.spec, cfg).record
        assert not np.asarray(rec.diverged).any()
        e, F, u_rec = np.asarray(rec.e), np.asarray(rec.F), np.asarray(rec.u)
        bar = lc.softness * np.logaddexp(0, (np.abs(e) / F - lc.onset) / lc.softness)
        track = np.sqrt(np.mean((e[:, 0] / 0.028) ** 2) + 1e-12)
        eff = np.mean((u_rec / plant.u_max) ** 2)
        du = np.diff(u_rec, prepend=u_rec[0])
        per_run.append(lc.barrier * bar.mean(axis=0).sum() / 4 + lc.track * track + lc.effort * eff
                       + lc.smooth * np.mean((du / plant.u_max) ** 2)
                       # total variation of u, |Δu| rounded below 1e-3·u_max
                       + lc.chatter * np.mean(np.sqrt((du / plant.u_max) ** 2 + 1e-6) - 1e-3))
    np.testing.assert_allclose(float(L), np.mean(per_run), rtol=1e-12)
    assert float(parts["diverged_runs"]) == 0.0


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
    s70 = config.Setup(s.cfg.replace(segment=70), s.preset, s.space, s.lc, s.adam)
    seg = problem.make_objective(s70, obj.base, s.preset.sim.gain_form, obj.plants, obj.refs, obj.spec)
    assert seg.static.segment == 70  # 4 segments of 70 samples and a tail of 20
    (L2, _), g2 = seg.value_and_grad(u)
    assert float(L2) == pytest.approx(float(L), rel=1e-13)
    np.testing.assert_allclose(np.asarray(g2), np.asarray(g), rtol=1e-10)


def test_diverging_start_gives_finite_loss_and_gradient():
    """The paper preset diverges within ~0.1 s: loss and gradient must stay finite."""
    s, obj, u = _objective("paper")
    (L, parts), g = obj.value_and_grad(u)
    assert float(parts["diverged_runs"]) == B  # every run diverges
    assert float(parts["diverged"]) > 10.0  # most of the horizon is lost: 100·fraction
    assert np.isfinite(float(L)) and np.all(np.isfinite(np.asarray(g)))
    assert np.linalg.norm(np.asarray(g)) > 0


def test_cmaes_runner_minimises_and_treats_nan_as_bad():
    target = np.array([0.5, -1.0, 2.0])

    def pop(U):
        U = np.asarray(U)
        v = np.sum((U - target) ** 2, axis=1)
        return np.where(U[:, 0] > 1.5, np.nan, v)  # NaN region must never look good

    r = optimize.run_cmaes(pop, np.zeros(3), -5 * np.ones(3), 5 * np.ones(3), 1.0, 8, 60, seed=1)
    assert r["loss"] < 1e-4 and np.all(np.abs(r["u"] - target) < 1e-2)
    assert len(r["history"]) == 60
    assert [optimize.cmaes_generations(n, 16) for n in (150, 16, 15, 1)] == [9, 1, 1, 1]


def test_a_few_adam_steps_lower_the_loss():
    s, obj, u = _objective()
    c = optimize.AdamConfig(steps=6, lr=0.05, patience=0)
    st = optimize.run_adam(obj.value_and_grad, optimize.init_state(u, c), c)
    losses = [h["loss"] for h in st["history"]]
    assert len(losses) == 6
    assert losses[-1] < 0.8 * losses[0], losses
    assert st["best_loss"] == min(losses)
