"""``anfc study`` sub-command, plugged into ``anfc`` through the entry-point group
``anfc.commands`` (``anfc_jax`` never imports ``tuning``).

    anfc study --n N (--budget-seconds S | --budget-rollouts R) --out DIR [--preset P]
               [--resume] [--quick] [--controllers A,B,...]

Bad input prints one line and exits with status 2 before anything is written.
"""
from __future__ import annotations

import argparse
import sys

from anfc_jax import distributed

from . import cli as tuning_cli
from . import study as study_mod


_finite = tuning_cli._float  # the same number option parser as anfc-tune


def _ratios(s: str) -> tuple:
    """'anfc=6.6,anc=5.3' -> (('anfc', 6.6), ('anc', 5.3)); '4.2' -> every controller 4.2."""
    from anfc_jax.sim import controllers

    s = s.strip()
    if "=" not in s:
        v = _finite(s)
        return tuple((c, v) for c in controllers.names())
    out = []
    for item in s.split(","):
        name, _, val = item.partition("=")
        if not val:
            raise argparse.ArgumentTypeError(f"expected CTL=RHO, got {item!r}")
        out.append((name.strip(), _finite(val)))
    return tuple(out)


def register(subparsers) -> None:
    d = study_mod.StudyConfig()
    p = subparsers.add_parser(
        "study", help="tune ANFC, ANC and PID with the same budget, then paired held-out comparison",
        description="Tune every registered controller with anfc-tune's engine at the same budget (start "
                    "phase, then Adam and CMA-ES, half each, on fresh minibatches, the best validated point "
                    "kept), score all on one held-out set and report paired differences with bootstrap CIs. "
                    "Writes DIR/study.json, summary.md, tuned_<ctl>.toml, pareto.png and cdf_max_e1.png "
                    "(docs/study.md).")
    a = p.add_argument
    a("--n", type=int, default=d.n, help=f"held-out cases (default {d.n})")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--budget-seconds", type=_finite, default=None, metavar="S",
                   help="wall-clock seconds of optimisation per controller (compilation excluded)")
    g.add_argument("--budget-rollouts", type=_finite, default=None, metavar="R",
                   help=f"forward-equivalent rollouts per controller (default {study_mod.DEFAULT_ROLLOUTS}, "
                        f"{study_mod.QUICK_ROLLOUTS} with --quick; an Adam step costs batch × the measured "
                        "t(grad)/t(forward))")
    a("--out", required=True, help="results folder")
    a("--preset", default=d.preset, help="preset name or TOML path: start point, plant, funnel (default: default)")
    a("--resume", action="store_true", help="continue the study stored in --out (same options)")
    a("--quick", action="store_true", help="tiny sizes (short horizons, small batch) for tests: < 3 min")
    a("--seed", type=int, default=d.seed, help="training seed; the held-out set uses another (default 0)")
    a("--train-batch", type=int, default=d.train_batch,
      help=f"cases per training minibatch, fresh every step (default {d.train_batch})")
    a("--train-horizon", type=_finite, default=d.train_horizon, help="s (default %(default)s)")
    a("--val-n", type=int, default=d.val_n, help=f"validation cases (default {d.val_n})")
    a("--val-horizon", type=_finite, default=None, help="validation horizon in s (default: the held-out one)")
    a("--horizon", type=_finite, default=None, help="held-out horizon in s (default: the preset's)")
    a("--popsize", type=int, default=d.popsize, help="CMA-ES population (default %(default)s)")
    a("--grad-cost-ratio", type=_ratios, default=(), metavar="CTL=RHO,...",
      help="charge Adam steps at these t(grad)/t(forward) ratios instead of measuring them (to repeat a "
           "study's budget exactly: take them from its study.json); one number applies to all")
    a("--chunk", type=int, default=None, help="held-out cases per chunk (default: sized to memory)")
    a("--controllers", type=lambda v: tuple(x.strip() for x in v.split(",")), default=(), metavar="A,B,...",
      help="the controllers to tune and pair, at least two (default: every registered one: "
           "anfc, anc, pid)")
    a("--dtype", default=d.dtype, choices=("float32", "float64"))
    a("--no-progress", action="store_true", help="no progress bars")
    a("--no-figures", action="store_true", help="tables only")
    distributed.add_arguments(p, cpu_default="auto")
    p.set_defaults(func=cmd_study)


def config_from_args(args) -> study_mod.StudyConfig:
    if args.budget_seconds is not None:
        unit, amount = "seconds", args.budget_seconds
    elif args.budget_rollouts is not None:
        unit, amount = "rollouts", args.budget_rollouts
    else:
        unit, amount = "rollouts", None  # the default budget (smaller with --quick)
    return study_mod.StudyConfig(n=args.n, budget_unit=unit, budget=amount, preset=args.preset, seed=args.seed,
                                 train_batch=args.train_batch, train_horizon=args.train_horizon,
                                 val_n=args.val_n, val_horizon=args.val_horizon,
                                 heldout_horizon=args.horizon, popsize=args.popsize,
                                 grad_cost_ratio=args.grad_cost_ratio, quick=args.quick, dtype=args.dtype,
                                 controllers=args.controllers)


def cmd_study(args) -> int:
    from anfc_jax.cli.common import enable_x64

    distributed.settings(args)  # checks the process arguments before anything starts
    enable_x64(args.dtype)
    distributed.initialize(args)
    c = config_from_args(args)

    def log(msg):
        print(msg, file=sys.stderr)

    if not distributed.is_writer():  # the other processes compute their shards and write nothing in --out
        import tempfile
        study_mod.run(c, tempfile.mkdtemp(prefix="anfc-study-worker-"), resume=False, chunk=args.chunk,
                      progress=False, figures=False, log=lambda msg: None)
        return 0
    doc = study_mod.run(c, args.out, resume=args.resume, chunk=args.chunk, progress=not args.no_progress,
                        figures=not args.no_figures, log=log)
    with open(f"{args.out}/summary.md") as fh:
        print(fh.read())
    log(f"wrote {args.out}/study.json, summary.md, tuned_*.toml" + ("" if args.no_figures else
                                                                     ", pareto.png, cdf_max_e1.png"))
    return 0 if doc else 1
