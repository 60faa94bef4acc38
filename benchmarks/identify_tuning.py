"""Target 2 of issue 16: tuning on the identified model against tuning on the true model, scored on the truth.

    python benchmarks/identify_tuning.py [--identified runs/ident/identified.toml] [--truth servo.toml]
        [--guess guess.toml] [--data recording.csv.gz | --record 30 [--excite-seed 0]] [--steps 30] [--batch 8]
        [--val-n 32] [--val-every 10] [--horizon 4] [--val-horizon 6] [--seed 0] [--n 256] [--compare-seed 77]
        [--plants nominal] [--work /tmp/identify_tuning] [--out benchmarks/results/identify_tuning.json]

1. ``anfc identify`` on the shipped example (``examples/identify/recording.csv.gz`` from ``guess.toml``),
   unless ``--identified`` names its ``identified.toml``; it differs from the truth ``servo.toml`` in
   ``[plant]`` and ``[model]`` only. Another servo: ``--truth``, ``--guess`` and either ``--data`` or
   ``--record SECONDS`` (``anfc excite`` from the guess played on the truth by ``anfc simulate
   --torque-file``), e.g. ``--truth examples/identify/soft/servo.toml --guess
   examples/identify/soft/guess.toml --record 30``.
2. For every controller, ``anfc-tune`` twice with the same options and the same ``--seed`` (paired: the
   same training, validation and held-out case indices and noise paths; the plant draws are around each
   preset's own ``[plant]`` and the references scaled to its own ``[model]``, which is what tuning on the
   identified model means): once from ``identified.toml``, once from ``servo.toml``.
3. Both triples of tuned presets scored on the **true** plant: each tuned preset's ``[plant]`` replaced by
   the truth's (its ``[model]``, the controller's nominal model, kept), then the batch of ``anfc compare``
   (``compare.resolve`` → ``job`` → ``run_job``, the code of the command) with the same ``--n``,
   ``--compare-seed``, ``--plants`` and the ANFC slot's sim and sensor, and the references scaled to the
   **truth's** limits in both (the command would take them from the ANFC preset's ``[model]``, 2e-4
   apart here: the two scorings would not run the same references).
4. p95 of max|e1| over the non-diverged runs per controller, tuned-on-identified / tuned-on-true, and
   whether within 10 % (the issue's target).

Everything runs in this process (one JAX cache for the six tunings); run it under ``nice`` on a shared
machine. Writes ``--out`` (JSON) and the tuning/compare folders under ``--work``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
EXAMPLE = os.path.join(ROOT, "examples", "identify")
TARGET = 0.10  # the issue's: within 10 % of tuning on the true model


def _record(a, work: str, log) -> str:
    """``anfc excite`` from ``--guess`` (``--record`` s, ``--excite-seed``) played on ``--truth`` by
    ``anfc simulate --torque-file``: the recording a user with only the guess would make."""
    from anfc_jax import cli as anfc

    path = os.path.join(work, "record", "recording.csv")
    if not os.path.exists(path):
        t0 = time.perf_counter()
        ex = os.path.join(work, "excite")
        rc = anfc.main(["excite", "--preset", a.guess, "--duration", str(a.record), "--seed", str(a.excite_seed),
                        "--out", ex])
        if rc:
            raise SystemExit(f"anfc excite failed ({rc})")
        rc = anfc.main(["simulate", "--preset", a.truth, "--torque-file", os.path.join(ex, "excitation.csv"),
                        "--dtype", "float64", "--out", os.path.dirname(path)])
        if rc:
            raise SystemExit(f"anfc simulate --torque-file failed ({rc})")
        log(f"excite + simulate: {time.perf_counter() - t0:.1f} s")
    return path


def _identify(a, work: str, log) -> str:
    from anfc_jax import cli as anfc

    out = os.path.join(work, "ident")
    path = os.path.join(out, "identified.toml")
    if not os.path.exists(path):
        data = _record(a, work, log) if a.record else a.data
        t0 = time.perf_counter()
        rc = anfc.main(["identify", "--data", data, "--preset", a.guess, "--out", out])
        if rc:
            raise SystemExit(f"anfc identify failed ({rc})")
        log(f"identify: {time.perf_counter() - t0:.1f} s")
    return path


def _tune(preset: str, controller: str, out: str, a) -> dict:
    from tuning import cli as tune_cli

    argv = ["--preset", preset, "--controller", controller, "--steps", str(a.steps), "--batch", str(a.batch),
            "--val-n", str(a.val_n), "--val-every", str(a.val_every), "--horizon", str(a.horizon),
            "--val-horizon", str(a.val_horizon), "--holdout", str(a.holdout), "--holdout-horizon",
            str(a.val_horizon), "--seed", str(a.seed), "--no-figures", "--quiet", "--overwrite", "--out", out]
    t0 = time.perf_counter()
    rc = tune_cli.main(argv)
    if rc:
        raise SystemExit(f"anfc-tune {' '.join(argv)} failed ({rc})")
    h = json.load(open(os.path.join(out, "history.json")))
    res = h["result"]
    return {"argv": argv, "wall_s": round(time.perf_counter() - t0, 1), "start": h["start"]["name"],
            "selected": res["where"], "line": res["line"], "validation": res["summary"],
            "rollouts": h["rollouts"]}


def _score(tuned: dict, truth, a, out: str, limits) -> dict:
    """compare's batch for the three tuned presets on the truth's plant, references at ``limits``."""
    from anfc_jax.config import presets
    from anfc_jax.experiments import batch, compare

    @dataclasses.dataclass(frozen=True)
    class Scoring(compare.Resolved):
        fixed_limits: tuple = ()  # families.Limits

        @property
        def limits(self):
            return self.fixed_limits

    paths = []
    os.makedirs(out, exist_ok=True)
    for ctl in compare.CONTROLLERS:
        p = presets.load(tuned[ctl]).replace(plant=truth.plant)
        paths.append(os.path.join(out, f"{ctl}_on_truth.toml"))
        presets.save(p, paths[-1])
    cfg = compare.CompareConfig(n=a.n, presets=tuple(paths), plants=tuple(a.plants.split(",")), seed=a.compare_seed)
    r0 = compare.resolve(cfg)
    r = Scoring(**{f.name: getattr(r0, f.name) for f in dataclasses.fields(r0)}, fixed_limits=limits)
    folder = os.path.join(out, "compare")
    if os.path.isdir(folder):  # this script's own folder of an earlier run
        import shutil
        shutil.rmtree(folder)
    chunk = batch.prepare(folder, "compare", compare.config_dict(r), None, r.n_cases, False)
    t0 = time.perf_counter()
    rows = batch.run_job(compare.job(r), folder, chunk, progress=False, log=lambda *_: None)
    summary = compare.write_outputs(r, rows, folder, with_figures=False)
    return {"wall_s": round(time.perf_counter() - t0, 1), "horizon": r.horizon,
            "summary": {c: {k: summary[c][k] for k in ("max_abs_e1_p95", "max_abs_e1_p50", "max_abs_e1_after_p95",
                                                       "violation_rate_runs", "diverged", "saturated_share_mean",
                                                       "tv_u_mean")} for c in summary}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--identified", default=None, help="identified.toml (default: run anfc identify into --work)")
    ap.add_argument("--truth", default=os.path.join(EXAMPLE, "servo.toml"),
                    help="the true servo: scored on, tuned on for the reference (default: the example's)")
    ap.add_argument("--guess", default=os.path.join(EXAMPLE, "guess.toml"), help="anfc identify --preset")
    ap.add_argument("--data", default=os.path.join(EXAMPLE, "recording.csv.gz"), help="anfc identify --data")
    ap.add_argument("--record", type=float, default=None,
                    help="s: instead of --data, record anfc excite --duration RECORD from --guess played on "
                         "--truth by anfc simulate --torque-file (into --work/record)")
    ap.add_argument("--excite-seed", type=int, default=0, help="anfc excite --seed with --record")
    ap.add_argument("--controllers", default="anfc,anc,pid")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--val-n", type=int, default=32)
    ap.add_argument("--val-every", type=int, default=10)
    ap.add_argument("--horizon", type=float, default=4.0, help="training horizon (s)")
    ap.add_argument("--val-horizon", type=float, default=6.0, help="validation and held-out horizon (s)")
    ap.add_argument("--holdout", type=int, default=8, help="anfc-tune's own held-out runs (it only reports them)")
    ap.add_argument("--seed", type=int, default=0, help="anfc-tune --seed, the same for both tunings")
    ap.add_argument("--n", type=int, default=256, help="compare cases on the truth")
    ap.add_argument("--compare-seed", type=int, default=77)
    ap.add_argument("--plants", default="nominal", help="compare --plants on the truth (default: the truth itself)")
    ap.add_argument("--work", default="/tmp/identify_tuning")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_tuning.json"))
    a = ap.parse_args(argv)

    from anfc_jax.cli.common import enable_x64
    enable_x64("float64")
    from anfc_jax.config import presets
    from anfc_jax.experiments import families

    log = lambda m: print(m, file=sys.stderr, flush=True)
    t_all = time.perf_counter()
    os.makedirs(a.work, exist_ok=True)
    ident = a.identified or _identify(a, a.work, log)
    truth = presets.load(a.truth)
    ip = presets.load(ident)
    controllers = [c.strip() for c in a.controllers.split(",") if c.strip()]
    fields = ("J_m", "J_l", "b_m", "b_l", "k", "alpha", "Fc_m", "Fc_l", "c_s")
    model_error = {f: float(getattr(ip.plant, f)) / float(getattr(truth.plant, f)) - 1 for f in fields}
    sources = {"identified": ident, "true": a.truth}
    tunings = {s: {} for s in sources}
    tuned = {s: {} for s in sources}
    for ctl in controllers:
        for s, pre in sources.items():
            out = os.path.join(a.work, f"tune_{s}_{ctl}")
            tunings[s][ctl] = _tune(pre, ctl, out, a)
            tuned[s][ctl] = os.path.join(out, "tuned.toml")
            log(f"{ctl} on {s}: {tunings[s][ctl]['line']} ({tunings[s][ctl]['wall_s']} s)")
    for s in sources:  # a controller not tuned here runs the truth preset as given
        for ctl in ("anfc", "anc", "pid"):
            tuned[s].setdefault(ctl, a.truth)
    limits = families.limits_of(truth)
    scores = {s: _score(tuned[s], truth, a, os.path.join(a.work, f"score_{s}"), limits) for s in sources}
    table = {}
    for ctl in controllers:
        pi, pt = (scores[s]["summary"][ctl]["max_abs_e1_p95"] for s in ("identified", "true"))
        ratio = None if pi is None or pt is None else pi / pt
        table[ctl] = {"p95_max_abs_e1_identified": pi, "p95_max_abs_e1_true": pt, "ratio": ratio,
                      "within_10pct": None if ratio is None else bool(abs(ratio - 1) <= TARGET),
                      "diverged_identified": scores["identified"]["summary"][ctl]["diverged"],
                      "diverged_true": scores["true"]["summary"][ctl]["diverged"]}
        log(f"{ctl}: p95 max|e1| tuned on identified {pi}, on true {pt}, ratio {ratio}")
    from benchmarks.common import environment
    res = {"target": "issue 16 target 2: p95 max|e1| on the true plant, tuned on identified within 10 % of tuned on true",
           "identified": ident, "truth": a.truth, "guess": a.guess,
           "data": (f"anfc excite --duration {a.record} --seed {a.excite_seed} from the guess, played on the truth"
                    if a.record else a.data) if not a.identified else None, "identified_vs_truth_rel": model_error,
           "budget": {k: getattr(a, k) for k in ("steps", "batch", "val_n", "val_every", "horizon", "val_horizon",
                                                 "holdout", "seed")},
           "compare": {"n": a.n, "seed": a.compare_seed, "plants": a.plants, "limits": list(limits),
                       "horizon": scores["true"]["horizon"]},
           "results": table, "tunings": tunings, "scores": scores,
           "total_wall_s": round(time.perf_counter() - t_all, 1), "environment": environment(),
           "machine": platform.node()}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump(res, fh, indent=1, default=float)
        fh.write("\n")
    print(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
