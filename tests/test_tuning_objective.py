"""The tuning objective: case streams (fresh, pure functions of seed/step/index, disjoint noise),
the ordered loss, the loss against the rollout record, gradients against finite differences,
two-level checkpointing, a diverging start, the optimisers. Short horizons (x64 on in conftest).

The jobs that compile a gradient are the tuning jobs of ``anfc study --quick`` (tests/test_study.py):
its training horizon and batch and each controller's study parameter space (``study_tune.study_space``),
so this file's ANFC and PID programs (the ANFC gradient ~15 s to compile on the 2-core machine) are
the study's, compiled once in a process and written to the session's compilation cache for the other."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from anfc_jax.experiments import families
from anfc_jax.sim import controllers, references, rollout
from anfc_jax.sim.params import PlantStructure
from tuning import config, data, loss as loss_mod, optimize, problem, study as study_mod
from tuning.engine import Engine

H = study_mod.QUICK["train_horizon"]  # 0.5 s: the training horizon of every job that compiles a gradient
B = study_mod.QUICK["train_batch"]  # 4
STUDY_PARAMS = {"anfc": "k,lam,phiinf2,phiinf3,phiinf4", "pid": "kp,ki,kd,kv,ka"}  # study_tune.study_space
TRANSIENT = 0.2  # s: inside H, so the after-transient figures have samples


def _row(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _sigs(cases) -> set:
    """One signature per case (its reference's numbers)."""
    leaves = [np.asarray(x).reshape(cases.size, -1) for x in jax.tree_util.tree_leaves(cases.refs)]
    return {tuple(np.concatenate([x[i] for x in leaves]).tolist()) for i in range(cases.size)}


@functools.lru_cache(maxsize=None)
def _job(controller="anfc"):
    """(setup, engine, objective on the training horizon, u of the preset) of the study's job of
    ``controller`` (its training Static: the study's start differs only in the traced parameters)."""
    c = config.TuneConfig(preset="default", controller=controller, params=STUDY_PARAMS[controller], horizon=H,
                          batch=B, val_n=study_mod.QUICK["val_n"], val_horizon=study_mod.QUICK["val_horizon"],
                          init="start")
    s = config.validate(c)
    eng = Engine(s.preset, s.settings, log=lambda *_: None, progress=False)
    pre = s.preset
    obj = eng.objective(pre.params(controller), pre.sim.gain_form, validation=False)
    return s, eng, obj, jnp.asarray(s.space.encode(pre.params(controller)))


@functools.lru_cache(maxsize=None)
def _after_transient():
    """(objective, recording SimConfig) of the ANFC job with the transient at TRANSIENT: its
    evaluate() and a recorded batch rollout of the same cases are one program each, shared by the
    two tests that hold the objective against the rollout. The transient enters only the
    after-transient figures (max|e1|), not the trajectory, the loss sums or TV(u)."""
    s, eng, obj, u = _job()
    cfg = obj.static.cfg.replace(transient=TRANSIENT)
    vobj = problem.make_objective(s.space, cfg, s.settings.lc, s.preset.params("anfc"), s.preset.spec)
    return vobj, cfg.replace(record=True)


def _recorded(params, cases, spec):
    """The recorded rollout of every case of ``cases`` (one batch; parameters shared)."""
    _, rcfg = _after_transient()
    return rollout.batch_rollout("anfc", rcfg, params, cases.plants, cases.refs, spec, axes=(None, 0, 0, None))


# ------------------------------------------------------------------ first: the PID gradient

@pytest.mark.slow
def test_two_level_checkpointing_gives_the_same_gradient():
    """Segments of 70 samples, each checkpointed (tuning/loss_scan.py), give the one-level gradient.
    On PID's job: the segmenting wraps the loop's whole carry, the same for every controller, and
    PID's two gradient programs compile in seconds where ANFC's segmented one took a minute here.
    First in the file: its one-level gradient is tests/test_multiprocess.py's one-device gradient,
    which that file (on the other xdist worker) then finds in the session's compilation cache."""
    s, eng, obj, u = _job("pid")
    cases = eng.train_batch(0)
    (L, _), g = obj.value_and_grad(u, cases)
    seg = problem.make_objective(s.space, obj.static.cfg, s.settings.lc, obj.base, obj.spec, segment=70)
    assert seg.static.segment == 70 and seg.static.cfg.n_steps == 500  # 7 segments of 70 samples and a tail of 10
    (L2, _), g2 = seg.value_and_grad(u, cases)
    assert float(L2) == pytest.approx(float(L), rel=1e-13)
    np.testing.assert_allclose(np.asarray(g2), np.asarray(g), rtol=1e-10)


# ------------------------------------------------------------------ the case streams

def test_streams_are_pure_functions_of_seed_step_and_index():
    pre = presets.get("default")
    st = data.training_stream(pre, 7, 0.5)
    a, b = st.batch(3, 4), st.batch(3, 4)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)  # the same step gives the same cases
    c = st.cases(range(12, 16))  # step 3 of a batch of 4 is cases 12..15
    np.testing.assert_array_equal(a.refs.amp, c.refs.amp)
    np.testing.assert_array_equal(a.plants.k, c.plants.k)
    other = st.batch(4, 4)  # the next step: fresh cases
    assert not _sigs(other) & _sigs(a) and len(_sigs(a)) == 4
    fixed = data.training_stream(pre, 7, 0.5, fixed=True)
    np.testing.assert_array_equal(fixed.batch(5, 4).refs.amp, st.batch(0, 4).refs.amp)  # --data fixed
    # validation and held-out streams are other seeds: no case repeats
    val = data.validation_set(pre, 7, 8, 0.5)
    ho = data.holdout_stream(pre, 7, 0.5).cases(range(8))
    tr = st.cases(range(40))
    assert not _sigs(val) & _sigs(tr) and not _sigs(ho) & _sigs(tr) and not _sigs(val) & _sigs(ho)
    # every (family, plant kind) pair once in a block of 20 cases
    blk = [(families.family_of(i, st.families), data.plant_draws.kind_of(i, st.kinds, 5)) for i in range(20)]
    assert len(set(blk)) == 20


def test_sensor_noise_paths_are_disjoint_between_streams():  # horizons H: the cases' programs of the jobs below
    pre = presets.get("realistic").replace(sensor=dataclasses_replace_noise(presets.get("realistic").sensor))
    tr = data.training_stream(pre, 0, H).batch(0, 4).sensors.seed
    tr2 = data.training_stream(pre, 0, H).batch(1, 4).sensors.seed
    val = data.validation_set(pre, 0, 4, H).sensors.seed
    ho = data.holdout_stream(pre, 0, H).cases(range(4)).sensors.seed
    seeds = [np.asarray(x).tolist() for x in (tr, tr2, val, ho)]
    flat = sum(seeds, [])
    assert len(set(flat)) == len(flat)  # every run its own noise path, none shared between the sets
    from anfc_jax.experiments.engine import run_sensors
    np.testing.assert_array_equal(ho, run_sensors(pre.sensor_params(), np.arange(4)).seed)  # = anfc compare's


def dataclasses_replace_noise(sensor):
    import dataclasses
    return dataclasses.replace(sensor, noise_load=1e-4, noise_motor=1e-4)


def test_static_structure_covers_every_case_of_the_stream():
    pre = presets.get("default")
    cfg = pre.sim.replace(horizon=H)  # H: the stream's cases are the jobs' below (no new program)
    full = data.structure(cfg, data.training_stream(pre, 0, H))
    assert full.plant_structure == PlantStructure(stribeck=False, backlash="blend", disturbance=True,
                                                  shaft_damping=False)
    assert full.chirp and not full.model_damping  # default: c_s = 0 in [plant] and [model]
    assert full.inner_floor  # default: [anfc] inner_floor = 1, the law's floor terms kept
    assert full.brake_ahead  # default: [anfc] brake_ahead = 0.15 s, the reference evaluated ahead too
    assert full.adapt_gate and full.brake and full.aw  # default: the gate, the braking curve, the compensation on
    assert not full.model_backlash  # default: [model] alpha = 0, the law's backlash terms left out (§4g)
    some = data.training_stream(pre, 0, H, families=("sine", "multisine"), kinds=("nominal", "perturbed"))
    narrow = data.structure(cfg, some)
    assert narrow.plant_structure == PlantStructure(stribeck=False, backlash="smooth", disturbance=False,
                                                    shaft_damping=False)
    assert not narrow.chirp
    for step in range(5):  # every later batch fits the probed structure
        c = some.batch(step, 4)
        assert rollout.narrow(cfg, c.plants, c.refs, model=pre.model, switches=controllers.dsc_switches(pre)) == narrow
    # paper: [anfc] inner_floor = 0 and brake_ahead = 0, the law's floor terms and the look-ahead left out
    paper = data.structure(cfg, data.training_stream(presets.get("paper"), 0, H))
    assert not paper.inner_floor and not paper.brake_ahead
    assert not paper.adapt_gate and not paper.brake and not paper.aw  # the print: none of them (both DSC tables)
    damped = data.structure(cfg, data.training_stream(presets.get("heavy"), 0, H))  # c_s > 0 in both tables
    assert damped.plant_structure.shaft_damping and damped.model_damping


def test_tv_reference_is_the_rigid_body_torque_variation():
    pre = presets.get("default")
    refs = references.stack([references.sine(7.0, 4.0, ramp=0.0)])  # raw: analytic derivatives
    h, n = pre.sim.h, 3000
    tv = data.tv_reference(refs, pre.model, h, n)[0]
    w = 2 * np.pi / 4.0
    t = np.arange(n) * h
    J, b = pre.model.J_m + pre.model.J_l, pre.model.b_m + pre.model.b_l
    u_ff = -J * 7.0 * w * w * np.sin(w * t) + b * 7.0 * w * np.cos(w * t)
    assert tv == pytest.approx(np.sum(np.abs(np.diff(u_ff))), rel=1e-10)


# ------------------------------------------------------------------ the ordered loss

def _acc(n, n_live, raw_track):
    """A run's sums with only the tracking part set (e1/φ∞1 = raw_track on every live sample)."""
    z = jnp.zeros(())
    return loss_mod.Acc(jnp.asarray(float(n)), jnp.asarray(float(n_live)), jnp.zeros(4), n_live * raw_track ** 2,
                        z, z, z, z, z, jnp.zeros(4), z, z, z)


def test_every_diverged_run_costs_more_than_any_bounded_run_and_later_is_cheaper():
    lc = loss_mod.LossConfig()
    bounded = [float(loss_mod.run_loss(_acc(100, 100, r), lc)[0]) for r in (0.1, 10.0, 1e3, 1e8)]
    assert bounded == sorted(bounded) and max(bounded) < lc.cap  # monotone, capped
    assert bounded[0] == pytest.approx(0.1, rel=1e-2)  # small losses are left as they are
    # diverged after k live samples, with small and with huge errors before the divergence
    div = {(k, r): float(loss_mod.run_loss(_acc(100, k, r), lc)[0]) for k in (0, 1, 50, 99) for r in (0.0, 1e8)}
    assert min(div.values()) > max(bounded)
    for r in (0.0, 1e8):
        assert div[(0, r)] > div[(1, r)] > div[(50, r)] > div[(99, r)]
    assert div[(1, 1e8)] < div[(0, 0.0)]  # one sample longer alive beats any pre-divergence error
    # the gradient of a diverged run is that of its live part (a slope out of divergence)
    g = jax.grad(lambda r: loss_mod.run_loss(_acc(100, 50, r), lc)[0])(2.0)
    assert float(g) > 0


def test_nothing_counts_after_divergence():
    lc = loss_mod.LossConfig()
    acc = loss_mod.acc_init(jnp.float64)
    e, F = jnp.array([0.01, 0.1, 0.01, 1.0]), jnp.array([0.03, 2.0, 0.2, 20.0])
    step = lambda a, u, div: loss_mod.acc_update(a, e, F, 0.03, u, 2 * u, jnp.asarray(div), jnp.asarray(True),
                                                 30.0, 0.028, 1e-3, lc)
    a1 = step(step(acc, 1.0, False), 5.0, False)
    a2 = step(step(a1, 29.0, True), -29.0, True)  # a frozen loop's chattering torque
    for name in ("barrier", "track", "effort", "smooth", "chatter", "saturation", "tv", "viol", "n_sat", "n_live"):
        np.testing.assert_array_equal(getattr(a2, name), getattr(a1, name), err_msg=name)
    assert float(a2.n) == 4 and float(a1.tv) == pytest.approx(4.0, rel=1e-12)


# ------------------------------------------------------------------ loss vs record, gradients

@pytest.mark.slow
def test_online_loss_matches_the_rollout_record():
    s, eng, obj, u = _job()
    cases = eng.train_batch(0)
    _, runs = _after_transient()[0].evaluate(u, cases)  # the job's TV(u) (evaluate's program of the next test)
    ratio = 0.9 * float(np.sum(runs["tv_u"]) / np.sum(cases.tv_ref))  # a budget 10 % below the batch's TV
    cases = cases.with_budget(ratio, 0.0)
    L, parts = obj.value(u, cases)
    lc = s.settings.lc
    params = obj.params(u)  # the same (round-tripped) parameters
    recs = _recorded(params, cases, s.preset.spec).record  # the rollout's own loop, one run per case
    per_run, tvs = [], []
    for b in range(B):
        plant = _row(cases.plants, b)
        rec = _row(recs, b)
        assert not np.asarray(rec.diverged).any()
        e, F, u_rec, uc = np.asarray(rec.e), np.asarray(rec.F), np.asarray(rec.u), np.asarray(rec.u_cmd)
        bar = lc.softness * np.logaddexp(0, (np.abs(e) / F - lc.onset) / lc.softness)  # own F2..F4 = spec here
        track = np.sqrt(np.mean((e[:, 0] / 0.028) ** 2) + 1e-12)
        du = np.diff(u_rec, prepend=u_rec[0])
        sabs = lambda x, eps: np.sqrt(x * x + eps * eps) - eps
        tv = np.sum(np.abs(du))
        tvs.append(tv)
        sat = 0.02 * np.logaddexp(0, (np.abs(uc) / plant.u_max - 1) / 0.02)
        raw = (lc.barrier * bar.mean(axis=0).sum() / 4 + lc.track * track
               + lc.effort * np.mean((u_rec / plant.u_max) ** 2) + lc.smooth * np.mean((du / plant.u_max) ** 2)
               + lc.chatter * np.mean(sabs(du / plant.u_max, 1e-3)) + lc.saturation * np.mean(sat))
        per_run.append(raw / (1 + raw / lc.cap))
    budget = lc.budget * (np.sum(tvs) / (0.9 * ratio * np.sum(cases.tv_ref)) - 1) ** 2  # onset 0.9 of it
    assert budget == pytest.approx(100 * (1 / 0.81 - 1) ** 2, rel=1e-6)
    np.testing.assert_allclose(float(L), np.mean(per_run) + budget, rtol=1e-10)
    assert float(parts["budget"]) == pytest.approx(budget, rel=1e-8)
    assert float(parts["diverged_runs"]) == 0.0


def test_evaluate_reports_the_rollout_metrics():
    s, eng, obj, u = _job()
    cases = eng.train_batch(0)
    vobj, _ = _after_transient()  # samples after the transient
    loss, runs = vobj.evaluate(u, cases)
    res = _recorded(vobj.params(u), cases, s.preset.spec)  # its metrics are those of record=False (the same acc)
    m = {k: np.asarray(v) for k, v in res.metrics.items()}
    np.testing.assert_allclose(runs["viol"][:, 0], m["violation_fraction"], rtol=1e-12)
    assert np.all(m["max_abs_e1_after"] > 0)
    np.testing.assert_allclose(runs["max_abs_e1_after"], m["max_abs_e1_after"], rtol=1e-12)
    np.testing.assert_allclose(runs["saturated_share"], m["saturated_share"], rtol=1e-12)
    np.testing.assert_allclose(runs["tv_u"], m["tv_u"], rtol=1e-9)  # value of r + (|x| − r)


@pytest.mark.slow
def test_gradient_matches_central_finite_differences():
    """The objective's gradient with the CTDs' exact derivative (SimConfig.ctd_grad = "exact") against
    central differences; anfc-tune's (the stable CTD derivative, derivation §2) near it."""
    s, eng, obj_tune, u = _job()
    cases = eng.train_batch(0)
    pre = s.preset
    obj = problem.make_objective(s.space, obj_tune.static.cfg.replace(ctd_grad="exact"), s.settings.lc,
                                 pre.params("anfc"), pre.spec)
    assert obj_tune.static.cfg.ctd_grad == "stable"
    (L, _), g = obj.value_and_grad(u, cases)
    assert np.all(np.isfinite(np.asarray(g))) and np.linalg.norm(np.asarray(g)) > 1e-3
    (L_tune, _), g_tune = obj_tune.value_and_grad(u, cases)
    assert float(L_tune) == float(L)  # the same values
    # the stable derivative departs from the exact one where a CTD sits near δ = 0 (this 0.5 s job is
    # mostly the ramp-in from rest): measured <= 2.2e-4 relative on the gains and widths
    kp = [i for i, n in enumerate(s.space.names) if n[:1] == "k" or n.startswith("phiinf")]
    np.testing.assert_allclose(np.asarray(g_tune)[kp], np.asarray(g)[kp], rtol=5e-4)
    # The CTD's smoothed power |δ|^p·sgn(δ) has a curvature ~ ε^(p-2) near δ = 0, so the loss has
    # fine structure: central differences converge to the AD gradient only for small steps
    # (measured: rel. error 8e-4 at 1e-5, 2e-6 at 1e-6, 1e-6 at 1e-7).
    eps = 1e-7
    # the gains k, the widths φ∞2..4 and λ1 (which the loss does not depend on): the study's space
    # also holds λ2..4, whose entries are 1e-6..1e-2 here, where the difference quotient's rounding
    # floor (below) would decide them, not rtol; they are left out
    idx = [i for i, n in enumerate(s.space.names) if n[:1] == "k" or n.startswith(("phiinf", "lam1_"))]
    assert len(idx) == 4 + 3 + 4
    fd = []
    for i in idx:
        d = jnp.zeros_like(u).at[i].set(eps)
        # the values are the same bits in both modes: the tuner's compiled forward serves
        fd.append((float(obj_tune.value(u + d, cases)[0]) - float(obj_tune.value(u - d, cases)[0])) / (2 * eps))
    # a parameter the loss does not depend on has g = 0 exactly, and its difference quotient is the
    # rounding of the two loss values over 2·eps (measured <= 2.8e-9: 10 ulp of L = 0.28): the
    # absolute bound is that noise floor, 16 ulp of max(L, 1) over 2·eps (1.8e-8); every other
    # entry is >= 0.049 here (measured rel. error <= 1e-6), so rtol decides them
    noise = 16 * np.finfo(float).eps * max(abs(float(L)), 1.0) / (2 * eps)
    np.testing.assert_allclose(np.asarray(g)[idx], fd, rtol=1e-5, atol=noise)


@pytest.mark.slow
def test_diverging_start_gives_finite_loss_and_gradient():
    """The paper's printed gains k = (2, 4, 8, 3) diverge (SPEC.md; here in the default job's
    program, which the tests above compiled): loss and gradient stay finite, every run costs more
    than the cap."""
    s, eng, obj, u = _job()
    u = u.at[:4].set(np.log([2.0, 4.0, 8.0, 3.0]))  # k1..k4 are the first entries, log-encoded
    assert [e.name for e in s.space.entries][:4] == ["k1", "k2", "k3", "k4"]
    np.testing.assert_allclose(np.asarray(obj.params(u).k), [2.0, 4.0, 8.0, 3.0], rtol=1e-12)
    cases = eng.train_batch(0)
    (L, parts), g = obj.value_and_grad(u, cases)
    assert float(parts["diverged_runs"]) == B  # every run diverges
    assert float(parts["diverged"]) > 10.0  # most of the horizon is lost: 100·fraction
    assert float(L) > s.settings.lc.cap and np.isfinite(float(L))
    assert np.all(np.isfinite(np.asarray(g))) and np.linalg.norm(np.asarray(g)) > 0


# ------------------------------------------------------------------ optimisers

def test_cmaes_runner_minimises_treats_nan_as_bad_and_validates():
    target = np.array([0.5, -1.0, 2.0])
    gens_seen, validated = [], []

    def pop(U, g):
        gens_seen.append(g)
        U = np.asarray(U)
        v = np.sum((U - target) ** 2, axis=1)
        return np.where(U[:, 0] > 1.5, np.nan, v)  # NaN region must never look good

    r = optimize.run_cmaes(pop, np.zeros(3), -5 * np.ones(3), 5 * np.ones(3), 1.0, 8, 60, seed=1,
                           validate=lambda w, u: validated.append((w, np.linalg.norm(u - target))), val_every=20)
    assert r["loss"] < 1e-4 and np.all(np.abs(r["u"] - target) < 1e-2)
    assert gens_seen == list(range(60)) and len(r["history"]) == 60
    assert [w for w, _ in validated] == [f"cmaes:{g}:{k}" for g in (20, 40, 60) for k in ("mean", "best")]
    assert validated[-2][1] < 1e-2  # the final mean is at the target
    assert [optimize.cmaes_generations(n, 16) for n in (150, 16, 15, 1)] == [9, 1, 1, 1]


@pytest.mark.slow
def test_adam_uses_the_step_batch_validates_and_stops_on_patience():
    s, eng, obj, u = _job()
    steps_seen, vals = [], []

    def vg(u_, step):
        steps_seen.append(step)
        return obj.value_and_grad(u_, eng.train_batch(0))

    c = optimize.AdamConfig(steps=12, lr=0.05, patience=2, val_every=2)
    st = optimize.run_adam(vg, optimize.init_state(u, c), c,  # only step 2 is a best
                           validate=lambda w, uu: vals.append(w) or {"improved": w == "adam:2"})
    assert steps_seen == [0, 1, 2, 3, 4, 5]  # stopped after two validations without a best (4, 6)
    assert vals == ["adam:2", "adam:4", "adam:6"] and st["stopped"].startswith("early stop")
    losses = [h["loss"] for h in st["history"]]
    assert losses[-1] < losses[0]  # it descends on the (fixed) batch


@pytest.mark.slow
def test_adam_backs_off_to_the_best_point_with_half_the_step():
    s, eng, obj, u = _job()
    cases = eng.train_batch(0)
    best = np.asarray(u) + 0.01
    seen = []

    def validate(w, uu):
        seen.append((w, np.asarray(uu).copy()))
        return {"improved": False, "backoff": best if w in ("adam:2", "adam:4") else None}

    c = optimize.AdamConfig(steps=6, lr=0.05, patience=0, val_every=2, max_backoffs=1)
    st = optimize.run_adam(lambda uu, k: obj.value_and_grad(uu, cases), optimize.init_state(u, c), c,
                           validate=validate)
    assert st["lr_scale"] == 0.5  # one back-off allowed: the second request is ignored
    assert [h.get("backoff") for h in st["history"]] == [None, 0.5, None, None, None, None]
    step2 = st["history"][2]  # the step after the back-off starts from the best point
    (L, _), _ = obj.value_and_grad(jnp.asarray(best), cases)
    assert step2["loss"] == pytest.approx(float(L), rel=1e-12)
    d3 = np.abs(seen[1][1] - best).max()  # two steps of half the rate from the best point
    d1 = np.abs(seen[0][1] - np.asarray(u)).max()
    assert d3 < 0.75 * d1


@pytest.mark.slow
def test_a_bounded_batch_is_never_counted_as_diverged_once_compiled():
    """Regression: 1 − n_live/n, once compiled, came out 1e-16 instead of 0 for the light servo's
    6000-sample runs, and every bounded batch then cost the cap (100). Divergence is decided on the
    sample counts. A batch of 2 and the forward loss (the program Adam's gradient differentiates):
    with the old 1 − n_live/n restored it gives diverged = 3.3e-15 and L = 100.0 (checked; the
    gradient program fails the same way, and costs a minute more here)."""
    c = config.TuneConfig(preset="light", controller="anfc", init="model", batch=2, val_n=1, val_horizon=0.5)
    s = config.validate(c)
    eng = Engine(s.preset, s.settings, log=lambda *_: None, progress=False)
    name, p, gf = eng.candidates()[0]
    obj = eng.objective(p, gf, validation=False)
    u = jnp.asarray(s.space.encode(p))
    L, parts = obj.value(u, eng.train_batch(0))
    assert float(parts["diverged_runs"]) == 0 and float(parts["diverged"]) == 0.0
    assert float(L) < 1.0  # the tracking part of a working start, not the cap
