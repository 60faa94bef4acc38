"""``anfc-tune`` end to end, tiny: outputs, resume (in-process and after a real SIGKILL), corrupt
and foreign checkpoints, the CMA-ES optimiser, the baseline, --tighten, bad input."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.config import presets
from tuning import cli, config, evaluate, optimize, pipeline, space, study as study_mod
from tuning.engine import Engine

# The study's --quick tuning job (tuning.study.QUICK; ANFC's study parameter space, the tuner's
# default): its training, validation and CMA-ES programs are those test_tuning_objective.py and
# test_study.py compile (one xdist worker, tests/conftest.py SAME_WORKER), found compiled, not
# compiled again (the ANFC gradient alone takes ~13 s on the 2-core machine)
Q = study_mod.QUICK
PARAMS = space.DEFAULT_PARAMS["anfc"]  # k, lam, phiinf2..4 (= study_tune.study_space("anfc"))
SMALL = ["--preset", "default", "--controller", "anfc", "--params", PARAMS, "--horizon", str(Q["train_horizon"]),
         "--batch", str(Q["train_batch"]), "--steps", "8", "--checkpoint-every", "4", "--val-every", "4",
         "--val-n", str(Q["val_n"]), "--val-horizon", str(Q["val_horizon"]), "--holdout", "3",
         "--holdout-horizon", "0.5", "--init", "start", "--quiet", "--lr", "0.05", "--popsize", str(Q["popsize"])]
B = Q["train_batch"]  # 4 rollouts per Adam step
POPSIZE = Q["popsize"]  # the baseline: 8 Adam steps of 4 rollouts = 2 generations of 4 candidates
TIGHTEN = ["--tighten", "--tighten-factor", "0.3", "--tighten-steps", "1"]


def _history(out):
    with open(os.path.join(out, "history.json")) as fh:
        return json.load(fh)


def _arrays(out):
    with np.load(os.path.join(out, "checkpoint.npz")) as z:
        return {k: z[k].copy() for k in z.files if k != "meta"}


def _snapshot(out):
    return {f: open(os.path.join(out, f), "rb").read() for f in sorted(os.listdir(out))}


@pytest.fixture(scope="module")
def ref_run(tmp_path_factory):
    """One uninterrupted run with the baseline, --tighten and figures."""
    out = str(tmp_path_factory.mktemp("tune") / "ref")
    assert cli.main(SMALL + ["--out", out, "--baseline"] + TIGHTEN) == 0
    return out


def _assert_same_run(a, b):
    xa, xb = _arrays(a), _arrays(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)
    ha, hb = _history(a), _history(b)
    for key in ("loss", "grad_norm", "barrier", "track"):
        assert [h[key] for h in ha["steps"]] == [h[key] for h in hb["steps"]], key
    assert ha["validations"] == hb["validations"] and ha["result"] == hb["result"]
    assert open(os.path.join(a, "tuned.toml")).read() == open(os.path.join(b, "tuned.toml")).read()


@pytest.mark.slow
def test_outputs_of_a_run(ref_run):
    h = _history(ref_run)
    assert len(h["steps"]) == 8 and h["rollouts"]["adam"] == 8 * B
    assert set(h["steps"][0]) >= {"loss", "barrier", "track", "effort", "chatter", "saturation", "budget",
                                  "diverged", "grad_norm", "wall_s"}
    assert [v["where"] for v in h["validations"]] == ["start:preset", "adam:4", "adam:8"]
    for f in ("tuned.toml", "history.json", "loss.png", "before_after.png", "checkpoint.npz"):
        assert os.path.getsize(os.path.join(ref_run, f)) > 0
    res = h["result"]
    assert res["where"] == min(h["validations"], key=lambda v: tuple(v["key"]))["where"]  # the best validated
    tuned = presets.load(os.path.join(ref_run, "tuned.toml"))  # a complete preset the simulator accepts
    d = presets.get("default")
    if res["where"] == "start:preset":  # nothing validated better: the preset comes back as it was
        assert tuned == d and "returned unchanged" in res["line"]
    else:
        assert tuned.anfc.k[0] == pytest.approx(h["tuned"]["k1"], rel=1e-12)
        assert tuned.anfc.phiinf[1] == pytest.approx(h["tuned"]["phiinf2"], rel=1e-12)
        assert tuned.anfc.phi0[1] == d.anfc.phi0[1]  # ratio tie: constant F2 stays constant
        assert tuned.anfc.lam[0][1] == pytest.approx(h["tuned"]["lam1_2"], rel=1e-12)
        assert tuned.anfc.phiinf[0] == d.anfc.phiinf[0]  # only phiinf2..4 of the φ∞ are tuned: F1 stays
    assert set(h["holdout"]["after"]) >= {"violation_rate_runs", "max_abs_e1_after_p95", "tv_u_mean", "diverged",
                                         "saturated_share_mean", "inner_violation_rate_runs"}
    assert h["start"]["effort_basis"].startswith("1.4 x the preset")


@pytest.mark.slow
def test_the_written_preset_scores_what_history_says(ref_run):
    """tuned.toml, read back and validated again, gives the selected point's validation record.

    Scored by the start's validation objective (the loss's width term is measured from the start's
    φ∞, and this job widens φ∞4), whose parameters at tuned.toml's point are every entry of
    tuned.toml's table, the entries not tuned included."""
    h = _history(ref_run)
    s = config.validate(cli_config(SMALL))
    eng = Engine(s.preset, s.settings, log=lambda *_: None, progress=False)
    start = eng.prepare()
    tp = presets.load(os.path.join(ref_run, "tuned.toml"))
    assert tp.sim.gain_form == start.gain_form
    u = s.space.encode(tp.params("anfc"))
    scored, written = start.val.params(u), tp.params("anfc")
    assert jax.tree_util.tree_structure(scored) == jax.tree_util.tree_structure(written)
    for a, b in zip(jax.tree_util.tree_leaves(scored), jax.tree_util.tree_leaves(written)):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-12)
    rec = eng.validate(start.val, u, "check", keep=False)
    assert rec["summary"]["loss"] == pytest.approx(h["result"]["summary"]["loss"], rel=1e-9)


def cli_config(argv) -> config.TuneConfig:
    """The TuneConfig the CLI builds from ``argv`` (without --out and the flags that are not options)."""
    args = cli.build_parser().parse_args(argv + ["--out", "x"])
    skip = ("out", "resume", "overwrite", "stop_after", "no_figures", "quiet", *cli.DIST_KEYS)
    return config.TuneConfig(figures=not args.no_figures, **{k: v for k, v in vars(args).items() if k not in skip})


@pytest.mark.slow
def test_resume_equals_uninterrupted(ref_run, tmp_path):
    b = str(tmp_path / "b")
    assert cli.main(SMALL + ["--out", b, "--stop-after", "4", "--no-figures"]) == 0
    assert not os.path.exists(os.path.join(b, "tuned.toml"))  # stopped at its first checkpoint
    with np.load(os.path.join(b, "checkpoint.npz")) as z:
        assert json.loads(str(z["meta"]))["step"] == 4
    assert cli.main(SMALL + ["--out", b, "--resume", "--no-figures"]) == 0
    _assert_same_run(ref_run, b)

    # a different configuration on --resume, or a checkpoint without --resume: exit 2, nothing changed
    before = _snapshot(b)
    assert cli.main([x if x != "0.05" else "0.07" for x in SMALL] + ["--out", b, "--resume"]) == 2
    assert cli.main(SMALL + ["--out", b]) == 2
    assert _snapshot(b) == before


# The killed process: the third checkpoint (0: after the start phase, 1: step 4, 2: step 8)
# sleeps before it is written, so steps 5..8 are lost with the process; the test kills it
# there with SIGKILL.
KILLED = r"""
import sys, time
import tuning.checkpoint as ck
from tuning import cli
marker, argv = sys.argv[1], sys.argv[2:]
save, calls = ck.save, []
def slow_save(*a, **kw):
    calls.append(1)
    if len(calls) == 3:
        open(marker, "w").close()
        time.sleep(600)
    save(*a, **kw)
ck.save = slow_save
sys.exit(cli.main(argv))
"""


@pytest.mark.slow
def test_resume_after_sigkill_is_bit_identical(ref_run, tmp_path, subprocess_env):
    out, marker = str(tmp_path / "killed"), str(tmp_path / "marker")
    # subprocess_env: the session's compilation cache, so it loads ref_run's programs
    proc = subprocess.Popen([sys.executable, "-c", KILLED, marker] + SMALL + ["--out", out, "--no-figures"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=subprocess_env)
    try:
        t_end = time.monotonic() + 600
        while not os.path.exists(marker):
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.monotonic() < t_end, "the run never reached its second checkpoint"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(60) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    with np.load(os.path.join(out, "checkpoint.npz")) as z:
        assert json.loads(str(z["meta"]))["step"] == 4  # the last checkpoint written
    assert not os.path.exists(os.path.join(out, "tuned.toml"))
    assert cli.main(SMALL + ["--out", out, "--resume", "--no-figures"]) == 0
    _assert_same_run(ref_run, out)


def _truncated(src, dst):
    data = open(src, "rb").read()
    open(dst, "wb").write(data[: len(data) // 2])


def _foreign(src, dst):
    with open(dst, "wb") as fh:
        np.savez(fh, weights=np.ones(3), bias=np.zeros(2))


def _rewritten(src, dst, change):
    """A copy of the checkpoint src with its arrays (and the decoded meta) changed in place."""
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    change(arrays, meta)
    arrays["meta"] = np.array(json.dumps(meta))
    with open(dst, "wb") as fh:
        np.savez(fh, **arrays)


def _misfit(src, dst):  # an anfc-tune checkpoint whose arrays are not this configuration's
    _rewritten(src, dst, lambda arrays, meta: arrays.update(u=np.zeros(2)))


def _other_config(src, dst):
    _rewritten(src, dst, lambda arrays, meta: meta["fingerprint"].update(seed=5))


@pytest.mark.slow
@pytest.mark.parametrize("make,msg", [
    (_truncated, "is not a readable .npz file (truncated or another format)"),
    (_foreign, "is not an anfc-tune checkpoint: it has no 'meta' entry"),
    (_misfit, "does not fit this configuration: array 'u' is float64 (2,), expected float64 (23,)"),
    (_other_config, "was written by a different configuration: seed = 5 there, 0 now"),
])
def test_bad_checkpoint_exit_2_one_line_nothing_changed(ref_run, tmp_path, capsys, make, msg):
    out = str(tmp_path / "o")
    os.makedirs(out)
    ck = os.path.join(out, "checkpoint.npz")
    make(os.path.join(ref_run, "checkpoint.npz"), ck)
    open(os.path.join(out, "history.json"), "w").write("{}\n")
    before = _snapshot(out)
    capsys.readouterr()
    assert cli.main(SMALL + ["--out", out, "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("anfc-tune: error: --resume: checkpoint") and ck in err[0], err
    assert msg in err[0], err
    assert _snapshot(out) == before


@pytest.mark.slow
def test_cmaes_optimizer_never_ends_above_its_start(tmp_path):
    out = str(tmp_path / "cm")
    assert cli.main(SMALL + ["--out", out, "--optimizer", "cmaes", "--no-figures"]) == 0  # 8 steps = 2 gens of 4
    h = _history(out)
    assert h["rollouts"]["cmaes"] == 2 * POPSIZE * B and len(h["cmaes"]["history"]) == 2
    wheres = [v["where"] for v in h["validations"]]
    assert wheres == ["start:preset", "cmaes:2:mean", "cmaes:2:best"]  # val-every 4 > 2 generations: at the end
    start = h["validations"][0]
    assert tuple(h["result"]["key"]) <= tuple(start["key"])  # never worse than its start on validation
    assert h["result"]["where"] in wheres


@pytest.mark.slow
def test_baseline_spends_the_rollouts_of_the_local_stage(ref_run):
    h = _history(ref_run)
    b = h["baseline"]
    adam_steps = len(h["steps"])
    assert b["generations"] == adam_steps // POPSIZE == len(b["history"])
    assert b["rollouts"] == b["generations"] * POPSIZE * B == h["rollouts"]["adam"]  # 8 steps × 4 = 2 gens × 4 × 4
    bp = presets.load(os.path.join(ref_run, "baseline_cmaes.toml"))
    assert bp.description == "CMA-ES baseline" and bp.sim.gain_form == "derived"
    assert b["holdout"]["n_runs"] == 3 and b["selected"].startswith("baseline:")
    assert optimize.cmaes_generations(7, POPSIZE) == 1  # the rule rounds down (7 steps -> 1 generation of 4)


@pytest.mark.slow
def test_tighten_stops_at_the_first_level_above_one_percent(ref_run):
    t = _history(ref_run)["tighten"]
    levels = t["levels"]
    assert len(levels) >= 2
    start = t["start_phiinf1"]
    np.testing.assert_allclose([lv["phiinf1"] for lv in levels], start * 0.3 ** np.arange(1, len(levels) + 1),
                               rtol=1e-12)
    for lv in levels[:-1]:
        assert lv["ok"] and lv["violation_share_samples"] <= 0.01 and lv["diverged"] == 0
    last = levels[-1]
    assert not last["ok"] and (last["violation_share_samples"] > 0.01 or last["diverged"] > 0)
    assert t["smallest_phiinf1"] == levels[-2]["phiinf1"]
    # the written preset, scored again from its TOML on the same held-out set, is that level's
    tp = presets.load(os.path.join(ref_run, "tightened.toml"))
    assert tp.spec.phiinf[0] == pytest.approx(levels[-2]["phiinf1"], rel=1e-12)
    s = config.validate(cli_config(SMALL))
    job = pipeline.Job(s, "", {}, None)
    cases, T = pipeline.holdout_cases(job)
    ev = evaluate.holdout("anfc", tp.params("anfc"), tp.sim, cases, tp.spec, T)
    assert ev["violation_share_samples"] == pytest.approx(levels[-2]["violation_share_samples"], abs=1e-12)


def test_the_default_preset_is_default():
    assert cli.build_parser().parse_args(["--out", "x"]).preset == "default"  # paper's printed gains diverge


@pytest.mark.parametrize("extra,msg", [
    (["--params", "k,nope"], "unknown parameter 'nope'"),
    (["--params", ","], "empty"),
    (["--bounds", "k=5:1"], "lower bound must be < upper bound, got 5:1"),
    (["--bounds", "k1=10:100"], "start point k1 = 1.68 is outside its bounds"),
    (["--batch", "0"], "--batch must be an integer >= 1, got 0"),
    (["--steps", "-3"], "--steps must be an integer >= 1, got -3"),
    (["--patience", "-1"], "--patience must be an integer >= 0, got -1"),
    (["--controller", "lqr"], "--controller must be one of"),
    (["--optimizer", "sgd"], "--optimizer must be one of ['adam', 'cmaes', 'both']"),
    (["--global", "x"], "--global must be one of ['auto', 'none', 'cmaes']"),
    (["--init", "x"], "--init must be one of ['auto', 'start', 'model']"),
    (["--data", "stale"], "--data must be one of ['fresh', 'fixed']"),
    (["--families", "sine,square"], "square"),
    (["--plants", "nominal,rigid"], "rigid"),
    (["--plant-variation", "100"], "--plant-variation must be in [0, 100)"),
    (["--val-n", "0"], "--val-n must be an integer >= 1, got 0"),
    (["--val-horizon", "-1"], "--val-horizon must be > 0"),
    (["--constraints", "f1=2"], "--constraints f1 must be in [0, 1], got 2.0"),
    (["--constraints", "speed=1"], "--constraints: expected NAME=VALUE with NAME one of"),
    (["--constraints", "effort=x"], "--constraints: effort must be a number, got 'x'"),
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
