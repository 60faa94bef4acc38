"""``anfc-tune``: gradient-based (optax) gain tuning of ANFC, ANC and PID.

    anfc-tune --preset P --controller C [--params k,lam,...] --steps N --batch B --out DIR [--resume]

(C: a registered controller, ``anfc_jax.sim.controllers.names()``). The options fill a
``config.TuneConfig``; ``pipeline.tune`` runs the job.

Writes DIR/tuned.toml (a complete preset for ``anfc simulate`` / ``anfc reproduce``),
DIR/history.json, DIR/loss.png, DIR/before_after.png and DIR/checkpoint.npz. Bad input
prints one line and exits with status 2 before anything is written.
"""
from __future__ import annotations

import argparse
import math
import os

from anfc_jax import distributed
from anfc_jax.cli import common as cliutil
from anfc_jax.sim import controllers

from .config import DEFAULT_LR, TuneConfig
from .space import DEFAULT_PARAMS

DIST_KEYS = ("coordinator", "num_processes", "process_id", "distributed", "cpu_devices",  # anfc_jax.distributed
             "cpu_devices_default")
PROG = "anfc-tune"


def _int(s):
    try:
        return int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None


def _float(s):
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {s!r}")
    return v


def _opt_float(s):
    return None if s in ("", "none") else _float(s)


def build_parser() -> argparse.ArgumentParser:
    d = TuneConfig()
    p = cliutil.Parser(prog=PROG, description="Tune ANFC/ANC/PID parameters for the preset's servo: a "
                       "model-based start, gradient descent through the differentiable closed loop (optax) on "
                       "fresh minibatches of cases scaled to the servo, a validation gate with constraints "
                       "(no divergence, funnels, saturation, effort). docs/tuning.md")
    a = p.add_argument
    a("--preset", default=d.preset, help="preset name or TOML path (default: %(default)s)")
    a("--controller", default=d.controller, help=f"{' | '.join(controllers.names())} (default: %(default)s)")
    a("--params", default=None, help="comma list of tuned parameters, e.g. k,lam,phiinf2 (default: "
                                     + "; ".join(f"{k} {v}" for k, v in DEFAULT_PARAMS.items()) + ")")
    a("--bounds", default="", help="NAME=LO:HI,... bounds of tuned parameters (default: wide, see docs)")
    a("--steps", type=_int, default=d.steps, help="Adam steps (default: %(default)s)")
    a("--batch", type=_int, default=d.batch, help="cases per minibatch, fresh at every step (default: %(default)s)")
    a("--out", required=True, help="output directory")
    a("--resume", action="store_true", help="continue from DIR/checkpoint.npz (same options required)")
    a("--overwrite", action="store_true", help="start again in a DIR that already has a checkpoint")
    a("--stop-after", type=_int, default=None, help="stop after this many steps in this invocation")
    a("--horizon", type=_float, default=d.horizon, help="training horizon in s (default: %(default)s)")
    a("--data", default=d.data, help="fresh (a new minibatch every step) | fixed (the same one; default: %(default)s)")
    a("--families", default=d.families, help="reference families of the cases (default: all)")
    a("--reference-file", default=None, metavar="FILE",
      help="every training, validation and held-out case runs this reference instead of the families: CSV "
           "(.csv.gz too) or NPZ with columns t, x_d [, xd_dot [, xd_ddot]] (s, rad, rad/s, rad/s²), covering "
           "every horizon; the cases differ in their plant draws and noise paths (docs/identify.md)")
    a("--plants", default=d.plants, help="plant draws of the cases (default: all)")
    a("--plant-variation", type=_float, default=d.plant_variation, help="%% of the perturbed draws (default: %(default)s)")
    a("--val-n", type=_int, default=d.val_n, help="validation cases (default: %(default)s)")
    a("--val-horizon", type=_opt_float, default=None, help="validation horizon in s (default: the preset's)")
    a("--val-every", type=_int, default=d.val_every, help="steps between validations (default: %(default)s)")
    a("--constraints", default=d.constraints,
      help="diverged=0,f1=0.02,inner=0.02,saturation=0.001,effort=1.4,ref_effort=3 (limits of the selection)")
    a("--lr", type=_float, default=None, help="Adam learning rate in log-units (default: "
                                             + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_LR.items()) + ")")
    a("--schedule", default=d.schedule, help="cosine | constant (default: %(default)s)")
    a("--clip", type=_float, default=d.clip, help="gradient global-norm clip (default: %(default)s)")
    a("--patience", type=_int, default=d.patience,
      help="early stop after N validations without a better point (0 = off; default: %(default)s)")
    a("--seed", type=_int, default=d.seed, help="seed of the cases and CMA-ES (default: %(default)s)")
    a("--dtype", default=d.dtype, help="float64 | float32 (default: %(default)s)")
    a("--init", default=d.init, help="auto (the best validated of the preset and the model-based starts) | start "
                                     "(the preset) | model (default: %(default)s)")
    a("--global", dest="global_stage", default=d.global_stage,
      help="auto (CMA-ES when the start diverges or saturates) | none | cmaes (default: %(default)s)")
    a("--global-generations", type=_int, default=d.global_generations)
    a("--optimizer", default=d.optimizer, help="adam | cmaes (at Adam's rollouts) | both (half each; default: "
                                               "%(default)s)")
    a("--popsize", type=_int, default=d.popsize, help="CMA-ES population (default: %(default)s)")
    a("--cmaes-sigma", type=_float, default=d.cmaes_sigma, help="CMA-ES step in log-units (default: %(default)s)")
    a("--weights", default=d.weights, help="barrier=10,track=1,effort=1e-3,smooth=1e-3,chatter=1,saturation=10,"
                                           "budget=10,diverged=100,width=1")
    a("--tracking", default=d.tracking, help="rms | iae (default: %(default)s)")
    a("--aggregate", default=d.aggregate, help="mean | cvar | worst over the batch (default: %(default)s)")
    a("--cvar-alpha", type=_float, default=d.cvar_alpha)
    a("--segment", type=_int, default=d.segment, help="two-level checkpoint segment in samples (0 = off)")
    a("--truncate", type=_float, default=d.truncate, help="truncated-backprop window in s (0 = off)")
    a("--checkpoint-every", type=_int, default=d.checkpoint_every)
    a("--holdout", type=_int, default=d.holdout, help="held-out runs (default: %(default)s)")
    a("--holdout-horizon", type=_opt_float, default=None, help="s (default: the preset's horizon)")
    a("--baseline", action="store_true", help="also run CMA-ES at the same number of rollouts and report it")
    a("--tighten", action="store_true", help="then shrink phiinf1 while held-out violations stay <= 1 %%")
    a("--tighten-factor", type=_float, default=d.tighten_factor)
    a("--tighten-steps", type=_int, default=d.tighten_steps)
    a("--no-figures", action="store_true")
    a("--quiet", action="store_true", help="no progress bar")
    distributed.add_arguments(p, cpu_default="auto")
    return p


def _run(argv) -> int:
    args = build_parser().parse_args(argv)
    distributed.settings(args)  # checks the process arguments before anything starts
    cliutil.enable_x64(args.dtype)
    distributed.initialize(args)
    from .pipeline import tune

    skip = ("out", "resume", "overwrite", "stop_after", "no_figures", "quiet", *DIST_KEYS)
    kw = {k: v for k, v in vars(args).items() if k not in skip}
    c = TuneConfig(figures=not args.no_figures, **kw)
    quiet = args.quiet or not distributed.is_writer()
    if distributed.is_writer():
        out = args.out
    else:  # the other processes compute their shards of every step and write nothing in --out
        import tempfile
        out = tempfile.mkdtemp(prefix="anfc-tune-worker-")
        if args.resume and os.path.exists(os.path.join(args.out, "checkpoint.npz")):
            import shutil
            shutil.copy(os.path.join(args.out, "checkpoint.npz"), out)
    tune(c, out, resume=args.resume, overwrite=args.overwrite, stop_after=args.stop_after,
         progress=not quiet, log=(lambda *_: None) if quiet else print)
    return 0


def main(argv=None) -> int:
    return cliutil.guarded(PROG, _run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
