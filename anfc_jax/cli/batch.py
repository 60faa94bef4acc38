"""``anfc compare`` and ``anfc sweep``: parse, validate, run the batch, write the outputs.

``register(subparsers)`` adds both sub-commands to the main ``anfc`` parser; ``main(argv)``
is a stand-alone entry with the same parsers (``python -m anfc_jax.cli compare ...`` goes through
the main ``anfc`` parser).
Every bad input raises ValueError before anything is written (one line, exit status 2).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from .. import distributed, files
from ..config.fields import integer
from ..experiments import families, plant_draws
from .common import Parser

PROG = "anfc"
CHUNK = integer("> 0")  # --chunk (config/fields.py rule)


def _csv_list(allowed, what):
    def parse(s: str) -> tuple:
        items = tuple(x.strip() for x in s.split(",") if x.strip())
        for x in items:
            if x not in allowed:
                raise argparse.ArgumentTypeError(f"unknown {what} {x!r}; choose from {list(allowed)}")
        return items
    return parse


def _demands(s: str) -> tuple:
    out = []
    for x in (x.strip() for x in s.split(",")):
        try:
            out.append(float(x))
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {x!r} (give D or D1,D2,... with D > 0)") from None
    return tuple(out)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="results folder (created)")
    p.add_argument("--chunk", type=int, default=None,
                   help="cases per chunk (default: sized to free memory, at most 512, whole shards on every device)")
    p.add_argument("--resume", action="store_true", help="continue the run stored in --out (same configuration)")
    p.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    distributed.add_arguments(p, cpu_default="auto")


def register(subparsers) -> None:
    c = subparsers.add_parser("compare", help="ANFC vs ANC vs PID over many references and plant draws",
                              description="Run ANFC, ANC and PID on the same N seeded references and plant "
                                          "draws (or every case on one reference from --reference-file); write runs.csv, "
                                          "summary.{json,csv,md} and figures.")
    c.add_argument("--n", type=int, default=4096, help="number of cases (reference × plant draw), default 4096")
    c.add_argument("--preset-anfc", default="default", help="preset name or TOML path for ANFC (default: default)")
    c.add_argument("--preset-anc", default="default", help="preset name or TOML path for ANC")
    c.add_argument("--preset-pid", default="default", help="preset name or TOML path for PID")
    c.add_argument("--families", type=_csv_list(families.FAMILIES, "reference family"),
                   default=None, help=f"comma list of {','.join(families.FAMILIES)} (default: all)")
    c.add_argument("--reference-file", default=None, metavar="FILE",
                   help="every case runs this reference instead of the families: CSV (.csv.gz too) or NPZ with "
                        "columns t, x_d [, xd_dot [, xd_ddot]] (s, rad, rad/s, rad/s²), covering the horizon; "
                        "the cases differ in their plant draws and noise paths (docs/identify.md)")
    c.add_argument("--plants", type=_csv_list(plant_draws.PLANT_KINDS, "plant draw"),
                   default=plant_draws.PLANT_KINDS,
                   help=f"comma list of {','.join(plant_draws.PLANT_KINDS)} (default: all)")
    c.add_argument("--plant-variation", type=float, default=20.0, metavar="PCT",
                   help="± %% range of the perturbed plant draws (default 20)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--horizon", type=float, default=None, help="s (default: the ANFC preset's, 20 s)")
    c.add_argument("--transient", type=float, default=None, help="s, start of the *_after metrics")
    c.add_argument("--ramp", type=float, default=None, help="s, reference ramp-in (default: preset's; 0 = raw)")
    c.add_argument("--worst", type=int, default=3, help="worst runs per controller to plot (default 3; 0: no worst-run figure)")
    c.add_argument("--demand", type=_demands, default=(), metavar="D[,D...]",
                   help="torque demands: scale each reference so that its rigid-body demand u_req is D·u_max, "
                        "once per D (N cases per D); adds the over-limit metrics, demand.json and demand_e1.png")
    c.add_argument("--div-error", type=float, default=None, metavar="RAD",
                   help="|e1| at which a run counts as diverged (default: the ANFC preset's sim.div_error; inf = none)")
    _common(c)
    c.set_defaults(func=cmd_compare)

    s = subparsers.add_parser("sweep", help="grid or random sweep over plant/controller parameters (TOML)",
                              description="Sweep plant or controller parameters given in a TOML file; "
                                          "see docs/compare.md for the format.")
    s.add_argument("--config", required=True, help="sweep TOML file")
    _common(s)
    s.set_defaults(func=cmd_sweep)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr)


def cmd_compare(args) -> int:
    from ..experiments import batch, compare
    from .common import enable_x64

    if args.worst < 0:
        raise ValueError(f"--worst must be >= 0, got {args.worst}")
    if args.chunk is not None:
        CHUNK.check("--chunk", args.chunk)
    if args.reference_file is not None:
        for flag, v in (("--families", args.families), ("--ramp", args.ramp), ("--demand", args.demand or None)):
            if v is not None:
                raise ValueError(f"{flag} does not apply with --reference-file (every case runs the file as it is)")
    distributed.settings(args)  # checks the process arguments before anything starts
    enable_x64(args.dtype)
    distributed.initialize(args)
    cfg = compare.CompareConfig(
        n=args.n, presets=(args.preset_anfc, args.preset_anc, args.preset_pid),
        families=tuple(args.families or families.FAMILIES), reference_file=args.reference_file,
        plants=tuple(args.plants), variation_pct=args.plant_variation,
        seed=args.seed, horizon=args.horizon, transient=args.transient, ramp=args.ramp, dtype=args.dtype,
        demand=args.demand, div_error=args.div_error)
    r = compare.resolve(cfg)
    chunk = batch.prepare(args.out, "compare", compare.config_dict(r), args.chunk, r.n_cases, args.resume)
    per = f" × {len(cfg.demand)} demands" if cfg.demand else ""
    _log(f"anfc compare: N={cfg.n}{per}, 3 controllers, chunk {chunk}, horizon {r.horizon:g} s, "
         f"{args.dtype}, {distributed.describe()}")
    return _run_and_write(args, compare.job(r), chunk, lambda rows: compare.markdown_table(
        compare.write_outputs(r, rows, args.out, worst_k=args.worst, with_figures=not args.no_figures)))


def _run_and_write(args, job, chunk: int, write) -> int:
    """Run the missing chunks of a batch job, then (process 0 only) write the outputs, the timing
    and print the summary table that ``write(rows)`` returns."""
    from ..experiments import batch

    t0 = time.time()
    if not distributed.is_writer():  # other processes compute their shards and write nothing
        batch.run_job(job, args.out, chunk, progress=False, log=_log)
        return 0
    with files.OutLock(args.out, f"anfc {args.command}"):  # one writer per folder
        rows = batch.run_job(job, args.out, chunk, progress=not args.no_progress, log=_log)
        t_runs = time.time() - t0
        table = write(rows)
        _write_timing(args.out, t_runs, time.time() - t0, chunk)
    print(table)
    _log(f"wrote {len(rows)} rows to {os.path.join(args.out, 'runs.csv')} ({t_runs:.1f} s of runs)")
    return 0


def _write_timing(out: str, t_runs: float, t_total: float, chunk: int) -> None:
    import jax
    files.write_json(os.path.join(out, "timing.json"), {
        "wall_s_runs": round(t_runs, 3), "wall_s_total": round(t_total, 3), "chunk": chunk,
        "devices": len(jax.devices()), "platform": jax.devices()[0].platform,
        "cpu_count": os.cpu_count(), "note": "this invocation only (a resumed run times only the rest)"})


def cmd_sweep(args) -> int:
    from ..experiments import batch, sweep
    from .common import enable_x64

    if args.chunk is not None:
        CHUNK.check("--chunk", args.chunk)
    sw = sweep.load(args.config)  # validates names and ranges before x64 matters
    distributed.settings(args)
    enable_x64(args.dtype)
    distributed.initialize(args)
    r = sweep.resolve(sw, args.dtype)
    chunk = batch.prepare(args.out, "sweep", sweep.config_dict(r), args.chunk, r.n_cases, args.resume)
    _log(f"anfc sweep: {len(r.points)} points × {sw.n_refs} references × {len(sw.controllers)} controllers, "
         f"chunk {chunk}, horizon {r.horizon:g} s, {args.dtype}, {distributed.describe()}")
    return _run_and_write(args, sweep.job(r), chunk, lambda rows: sweep.markdown_table(
        r, sweep.write_outputs(r, rows, args.out, with_figures=not args.no_figures)))


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="anfc batch commands (compare, sweep)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    register(sub)
    return p


def main(argv=None) -> int:
    from .common import guarded

    def run(a):
        args = build_parser().parse_args(a)
        return args.func(args)
    return guarded(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
