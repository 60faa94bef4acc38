"""The ``anfc`` command: reproduce the paper's comparison, simulate one run, list presets.

Thin layer: parse, validate into frozen config, call the library, write outputs atomically.
Bad input raises ValueError, printed as one line with exit status 2 (``cliutil.guarded``).
"""
from __future__ import annotations

import argparse
import os
import sys
import tomllib

import numpy as np

from .. import files
from ..config import presets, run, schema
from ..sim import controllers
from ..sim.references import PAPER_CASES
from . import common as cliutil

CASE_TITLES = {"case1": "Case 1: $x_d = 7\\sin(2\\pi t/4)$", "case2": "Case 2: $x_d = 9\\sin(2\\pi t/6)$"}


def _with_horizon(p: presets.Preset, horizon) -> presets.Preset:
    """The preset with --horizon (seconds) applied, validated."""
    if horizon is not None:
        try:
            h = schema.check("sim.horizon", horizon)
        except ValueError as exc:
            raise ValueError(f"--horizon: {exc}") from None
        p = p.replace(sim=p.sim.replace(horizon=h))
    return schema.validate(p)


def _summary(m: dict, controller: str, transient: float) -> dict:
    out = {
        f"max_abs_e1_after_{transient:g}s": m["max_abs_e1_after"],
        "rms_e1": m["rms_e1"],
        "violation_fraction": m["violation_fraction"],
        "max_violation_depth": m["max_violation_depth"],
        "peak_abs_u": m["peak_abs_u"],
        "diverged": m["diverged"],
        "max_abs_e1": m["max_abs_e1"],
        "iae_e1": m["iae_e1"],
        "iae_e1_after": m["iae_e1_after"],
        "tv_u": m["tv_u"],
        "rms_du": m["rms_du"],
        "saturated_share": m["saturated_share"],
        "t_diverged": m["t_diverged"],
    }
    if controllers.get(controller).own_funnel:
        out["violation_fraction_per_surface"] = m["violation_fraction_per_surface"]
        out["max_violation_depth_per_surface"] = m["max_violation_depth_per_surface"]
    return out


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, list):
        return "/".join(_fmt(x) for x in v)
    return f"{v:.4g}"


def metrics_markdown(table: dict, preset: presets.Preset) -> str:
    tr = preset.sim.transient
    key = f"max_abs_e1_after_{tr:g}s"
    lines = [f"# Metrics: preset `{preset.name}`, horizon {preset.sim.horizon:g} s, h = {preset.sim.h:g} s",
             "",
             f"F1 = {preset.anfc.phi0[0]:g}·exp(−{preset.anfc.a[0]:g}t) + {preset.anfc.phiinf[0]:g} rad "
             "(the ANFC tracking funnel, applied to every controller).", "",
             f"| case | controller | max\\|e1\\| after {tr:g} s [rad] | RMS e1 [rad] | share \\|e1\\| ≥ F1 | "
             "max depth [rad] | peak \\|u\\| [N·m] | TV(u) [N·m] | RMS Δu [N·m] | share saturated | diverged |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for case, rows in table.items():
        for c, m in rows.items():
            div = _fmt(m["diverged"]) + (f" (t = {m['t_diverged']:.3g} s)" if m["diverged"] else "")
            lines.append(f"| {case} | {c.upper()} | {_fmt(m[key])} | {_fmt(m['rms_e1'])} | "
                         f"{_fmt(m['violation_fraction'])} | {_fmt(m['max_violation_depth'])} | "
                         f"{_fmt(m['peak_abs_u'])} | {_fmt(m['tv_u'])} | {_fmt(m['rms_du'])} | "
                         f"{_fmt(m['saturated_share'])} | {div} |")
    anfc_rows = [(case, rows["anfc"]) for case, rows in table.items() if "anfc" in rows]
    if anfc_rows:
        lines += ["", "ANFC share of samples outside each funnel F1..F4: "
                  + "; ".join(f"{case}: {_fmt(m['violation_fraction_per_surface'])}" for case, m in anfc_rows)]
    return "\n".join(lines) + "\n"


def _run_one(preset: presets.Preset, controller: str, ref, x0=None):
    from ..sim.rollout import check_initial_errors, rollout

    params = preset.params(controller)
    if controllers.get(controller).own_funnel:  # x0 and the reference must start inside its funnels
        check_initial_errors(params, ref, preset.sim, x0)
    return rollout(controller, params, preset.plant, ref, preset.spec, preset.sim, x0=x0,
                   sensor=preset.sensor_params())


def cmd_reproduce(args) -> int:
    from tqdm import tqdm

    from ..experiments import trajectory_figure as plots
    from ..sim import metrics, references

    cliutil.enable_x64(args.dtype)
    preset = _with_horizon(presets.load(args.preset), args.horizon)
    out = cliutil.prepare_out(args.out)
    table, records = {}, {}
    jobs = [(case, c) for case in references.PAPER_CASES for c in controllers.names()]
    for case, c in tqdm(jobs, desc="reproduce", unit="run", file=sys.stderr):
        ref = references.paper_case(case, preset.ramp)
        res = _run_one(preset, c, ref)
        table.setdefault(case, {})[c] = _summary(metrics.to_python(res.metrics), c, preset.sim.transient)
        records.setdefault(case, {})[c] = res.record
    for case in records:
        plots.plot_case(records[case], f"{CASE_TITLES[case]} — preset {preset.name}",
                        os.path.join(out, f"{case}.png"))
    files.write_json(os.path.join(out, "metrics.json"), table)
    md = metrics_markdown(table, preset)
    files.write_text(os.path.join(out, "metrics.md"), md)
    files.write_text(os.path.join(out, "preset.toml"), presets.to_toml(preset))
    print(md)
    print(f"wrote {out}/metrics.json, metrics.md, case1.png, case2.png, preset.toml")
    return 0


def _load_config(args):
    """(preset, RunSpec) from --preset/--horizon, or --config FILE.toml (a preset plus an optional [run])."""
    if args.config is None:
        return _with_horizon(presets.load(args.preset), args.horizon), run.parse_run(
            {}, args.controller, args.case)
    text = files.read_text(args.config, "--config")
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"--config {args.config!r} is not valid TOML: {exc}") from None
    spec = run.parse_run(d.pop("run", {}), args.controller, args.case)
    base = presets.load(args.preset) if args.preset != "default" else None
    return _with_horizon(presets.from_dict(d, base, origin=args.config), args.horizon), spec


def cmd_simulate(args) -> int:
    from ..sim import metrics

    cliutil.enable_x64(args.dtype)
    preset, spec = _load_config(args)
    controller, ref = spec.controller, spec.ref(preset.ramp)
    out = cliutil.prepare_out(args.out)
    res = _run_one(preset, controller, ref, None if spec.x0 is None else np.asarray(spec.x0, float))
    r = res.record
    files.write_npz(os.path.join(out, "trajectory.npz"), t=r.t, x=r.x, x_d=r.x_d, xd_dot=r.xd_dot, u=r.u,
                 u_cmd=r.u_cmd, e=r.e, F=r.F, viol=r.viol, wnorm=r.wnorm, diverged=r.diverged,
                 x_meas=r.measured)
    m = _summary(metrics.to_python(res.metrics), controller, preset.sim.transient)
    files.write_json(os.path.join(out, "metrics.json"), m)
    files.write_text(os.path.join(out, "preset.toml"), presets.to_toml(preset))
    key = f"max_abs_e1_after_{preset.sim.transient:g}s"
    print(f"{controller}: max|e1| after {preset.sim.transient:g} s = {_fmt(m[key])} rad, "
          f"share |e1| >= F1 = {_fmt(m['violation_fraction'])}, peak |u| = {_fmt(m['peak_abs_u'])} N·m, "
          f"diverged = {_fmt(m['diverged'])}")
    print(f"wrote {out}/trajectory.npz, metrics.json, preset.toml")
    return 0


def cmd_presets(args) -> int:
    if args.action is None:
        for n in presets.names():
            print(f"{n:10s} {presets.get(n).description}")
        return 0
    if args.action != "show":
        raise ValueError(f"presets takes 'show NAME' or nothing, got {args.action!r}")
    if not args.name:
        raise ValueError(f"presets show needs a NAME: one of {presets.names()} or a .toml path")
    sys.stdout.write(presets.to_toml(presets.load(args.name)))
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``anfc`` parser. Plugins (``anfc.commands``) are imported only when needed: none for a
    built-in ``command``, that one for a plugin's name, all of them otherwise (help, a typo)."""
    ap = cliutil.Parser(prog="anfc", description=__doc__.splitlines()[0].replace("``", ""))
    sub = ap.add_subparsers(dest="command", required=True, parser_class=cliutil.Parser)

    def common(p, out_default):
        p.add_argument("--preset", default="default", help="preset name or path of a preset TOML (default: default)")
        p.add_argument("--out", default=out_default, help=f"output folder (default: {out_default})")
        p.add_argument("--horizon", type=float, default=None, help="simulated seconds (default: the preset's)")
        p.add_argument("--dtype", default="float64", choices=("float32", "float64"))

    p = sub.add_parser("reproduce", help="the paper's two cases with ANFC, ANC and PID: figures and metrics")
    common(p, "out/reproduce")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("simulate", help="one closed-loop run; writes trajectory.npz and metrics.json")
    common(p, "out/simulate")
    p.add_argument("--config", default=None, help="preset TOML with an optional [run] table "
                   "(controller, case or reference, x0)")
    p.add_argument("--controller", default=None, choices=controllers.names())
    p.add_argument("--case", default=None, choices=PAPER_CASES)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("presets", help="list presets; 'presets show NAME' prints one as TOML")
    p.add_argument("action", nargs="?", default=None)
    p.add_argument("name", nargs="?", default=None)
    p.set_defaults(func=cmd_presets)

    from . import batch  # anfc compare / anfc sweep

    batch.register(sub)
    plugins = [] if command in sub.choices else _plugins()  # a built-in command imports no plugin
    for ep in plugins:  # sub-commands of packages built on top (e.g. ``anfc study`` from tuning)
        if command in {e.name for e in plugins} and ep.name != command:
            continue  # not asked for: not imported (``anfc study`` imports optax)
        try:
            register = ep.load()
        except ModuleNotFoundError:  # an installed entry point whose package is not importable here
            continue
        register(sub)
    return ap


PLUGIN_GROUP = "anfc.commands"


def _plugins():
    """Entry points of group ``anfc.commands``: callables ``register(subparsers)``. Packages on
    top of the simulator (``tuning``) add sub-commands this way, so ``anfc_jax`` never imports them."""
    from importlib.metadata import entry_points

    return sorted(entry_points(group=PLUGIN_GROUP), key=lambda ep: ep.name)


def _main(argv) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)  # the top level has no valued option
    args = build_parser(command).parse_args(argv)
    return args.func(args)


def main(argv=None) -> int:
    return cliutil.guarded("anfc", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
