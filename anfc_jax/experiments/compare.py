"""``anfc compare``: ANFC, ANC and PID on the same N references and the same plant draws.

Case i = (reference ``families.generate`` case i, plant draw ``plant_draws.generate`` case
i); families cycle with i and plant kinds cycle with i // n_families, so every (family,
kind) pair is equally represented. Both scale with the servo of the ANFC preset (reference
limits ``families.limits_of``, load steps as a share of its u_max). All three controllers
share one sample time, horizon and divergence rule (the ANFC preset's ``[sim]``); each keeps
its own preset's gain form, recovery switch, gains and nominal model. Violations of every
controller are counted against the ANFC preset's first funnel F1.

With a reference file (``--reference-file``, ``ref_table``) every case runs that one reference:
case i = (the file's x_d, plant draw ``plant_draws.generate`` case i with one "family", so the
plant kinds cycle with i), each case with its own sensor-noise path; the file must cover the
horizon and start inside the ANFC preset's funnels, and the ramp-in and the torque-demand axis do
not apply (the file is the reference). The family column reads ``file``.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Optional, Sequence

import jax
import numpy as np

from .. import __version__
from ..config import presets
from . import batch, families, feasibility, plant_draws, setup, stats
from ..sim import controllers, ref_table
from ..config.fields import integer, number

CONTROLLERS = controllers.names()

PLANT_COLUMNS = ("J_m", "J_l", "b_m", "b_l", "k", "alpha", "deadzone", "dl_step", "dl_t_step")
# u_req: peak torque the rigid-body model needs for the reference on the run's truth plant (N·m)
META_COLUMNS = ("case", "family", "plant_kind", *PLANT_COLUMNS, "u_req", "u_req_over_umax")
SUMMARY_KEYS = stats.SUMMARY_KEYS
# the options of CompareConfig that are not preset fields (config/fields.py rules)
OPTIONS = {"--n": integer("> 0"), "--seed": integer(">= 0"), "--ramp": number(">= 0", "s", note="0 = raw references")}


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    n: int = 4096
    presets: tuple = ("default", "default", "default")  # names or paths for (anfc, anc, pid)
    families: tuple = families.FAMILIES
    plants: tuple = plant_draws.PLANT_KINDS
    variation_pct: float = 20.0
    seed: int = 0
    horizon: Optional[float] = None  # s; None = the ANFC preset's
    transient: Optional[float] = None  # s; None = the preset's, capped at horizon/2
    ramp: Optional[float] = None  # s; None = the ANFC preset's ramp-in
    dtype: str = "float64"
    demand: tuple = ()  # torque demands D: each of the n references scaled to u_req = D·u_max (() = off)
    div_error: Optional[float] = None  # rad, the divergence rule's |e1| bound; None = the ANFC preset's (inf
    # with demand: a lag of rad is what an infeasible reference forces, not a divergence)
    reference_file: Optional[str] = None  # CSV/CSV.gz/NPZ (t, x_d[, xd_dot[, xd_ddot]]): every case runs it


# the torque-demand axis (``--demand``): extra columns of every row
DEMAND_META = ("demand", "ref_case", "rest_s")


@dataclasses.dataclass(frozen=True)
class Resolved:
    cfg: CompareConfig
    loaded: dict  # controller -> Preset
    sims: dict  # controller -> SimConfig
    horizon: float
    ramp: float
    table: Optional[ref_table.TableRef] = None  # the --reference-file reference (None: the families)

    @property
    def n_families(self) -> int:
        """Reference "families" the plant kinds cycle over (1 with a reference file)."""
        return 1 if self.table is not None else len(self.cfg.families)

    @property
    def n_cases(self) -> int:
        """Cases of the study: n references, each once per demand (case = demand index·n + reference)."""
        return self.cfg.n * max(1, len(self.cfg.demand))

    @property
    def spec(self):
        return self.loaded["anfc"].spec

    @property
    def base_plant(self):
        return self.loaded["anfc"].plant

    @property
    def limits(self) -> families.Limits:
        """Reference limits of the servo the cases are drawn for (the ANFC preset's)."""
        return families.limits_of(self.loaded["anfc"])

    @property
    def sensor(self):
        return setup.shared_sensor(self.loaded["anfc"])


def resolve(c: CompareConfig) -> Resolved:
    """Validate everything and load the presets (ValueError with a message on bad input)."""
    OPTIONS["--n"].check("--n", c.n)
    families.check_families(c.families)
    plant_draws.check_kinds(c.plants)
    plant_draws.check_variation(c.variation_pct)
    OPTIONS["--seed"].check("--seed", c.seed)
    loaded, sims, horizon = setup.load_presets(c.presets, "--preset-{ctl}", c.horizon, c.transient,
                                         "sim (--horizon/--transient)")
    ramp = float(loaded["anfc"].ramp) if c.ramp is None else OPTIONS["--ramp"].check("--ramp", c.ramp)
    check_demands(c.demand)
    if c.demand and c.div_error is None:
        # an infeasible reference leaves every controller rad behind (PID included): with --demand a run
        # diverges when it leaves the state bound or a value is not finite; the lag is what it measures
        c = dataclasses.replace(c, div_error=float("inf"))
    if c.div_error is not None:
        if isinstance(c.div_error, bool) or not isinstance(c.div_error, (int, float)) or not c.div_error > 0:
            raise ValueError(f"--div-error must be a number > 0 (rad; inf = no |e1| bound), got {c.div_error!r}")
        sims = {k: v.replace(div_error=float(c.div_error)) for k, v in sims.items()}
    if c.demand:
        sims = {k: v.replace(demand=True) for k, v in sims.items()}
    table = None if c.reference_file is None else load_reference(c.reference_file, loaded["anfc"], sims["anfc"],
                                                                  horizon, bool(c.demand))
    return Resolved(c, loaded, sims, horizon, ramp, table)


def load_reference(path: str, anfc, sim, horizon: float, demand: bool = False) -> ref_table.TableRef:
    """The --reference-file table, checked: it covers the horizon and starts inside the ANFC
    preset's funnels (x0 = 0, as every case); no torque-demand axis (it scales analytic terms)."""
    if demand:
        raise ValueError("--reference-file: --demand scales the families' references; a reference file is run as it is")
    return setup.load_for_runs(path, "--reference-file", [("--horizon (or the ANFC preset's sim.horizon)", horizon)],
                                   anfc.params("anfc"), sim, who="--preset-anfc anfc")


def check_demands(demands) -> tuple:
    """The torque demands of ``--demand``: distinct finite numbers > 0."""
    for d in demands:
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not (np.isfinite(d) and d > 0):
            raise ValueError(f"--demand must be numbers > 0 (multiples of u_max), got {d!r}")
    if len(set(demands)) != len(demands):
        raise ValueError(f"--demand: each demand at most once, got {list(demands)}")
    return tuple(float(d) for d in demands)


def config_dict(r: Resolved) -> dict:
    """Everything the rows depend on (the resume fingerprint covers it)."""
    c = r.cfg
    return {"version": __version__, "n": c.n, "families": list(c.families), "plants": list(c.plants),
            "variation_pct": c.variation_pct, "seed": c.seed, "horizon": r.horizon, "ramp": r.ramp,
            "dtype": c.dtype, **({"demand": list(c.demand)} if c.demand else {}),
            "sims": {k: dataclasses.asdict(v) for k, v in r.sims.items()},
            "presets": {k: presets.to_dict(p) for k, p in r.loaded.items()},
            "bounds": _bounds(r.limits),
            **({"reference_file": {"path": c.reference_file, "sha256": ref_table.digest(r.table)}}
               if r.table is not None else {})}


def _bounds(lim: families.Limits) -> dict:
    """The reference limits as the fingerprint records them (no speed limit: None)."""
    return {"V_MAX": lim.v_max if np.isfinite(lim.v_max) else None, "A_MAX": lim.a_max}




def case_inputs(r: Resolved, idx):
    """(stacked refs, stacked plants, meta rows) of case indices idx.

    With ``--demand``, case c is reference c % n (its family, plant draw and random numbers those of
    case c % n without the option) scaled to the demand D_(c // n) on its truth plant."""
    c = r.cfg
    idx = np.asarray(idx, dtype=int)
    base = idx % c.n if c.demand else idx
    if r.table is not None:
        refs, fams = ref_table.batch(r.table, len(idx), r.horizon), ["file"] * len(idx)
    else:
        refs, fams = families.generate(base, c.families, c.seed, r.horizon, r.ramp, r.limits)
    plants, kinds = plant_draws.generate(base, c.plants, r.base_plant, c.variation_pct, c.seed,
                                         r.horizon, n_families=r.n_families)
    stacked = plant_draws.stack(plants)
    extra = [{} for _ in idx]
    if c.demand:
        d = np.array(c.demand)[idx // c.n]
        refs = _scale_each(refs, stacked, r.horizon, d)
        rest = rest_after(refs, r.horizon)
        extra = [{"demand": float(dj), "ref_case": int(b), "rest_s": float(rj)} for dj, b, rj in zip(d, base, rest)]
    u_req = feasibility.required_torque(refs, stacked, r.horizon)
    meta = [{"case": int(i), "family": f, "plant_kind": k, **{name: float(getattr(p, name)) for name in PLANT_COLUMNS},
             "u_req": float(u), "u_req_over_umax": float(u) / float(p.u_max), **x}
            for i, f, k, p, u, x in zip(idx, fams, kinds, plants, u_req, extra)]
    return refs, stacked, meta


def _scale_each(refs, plants, horizon: float, demands):
    """Each reference j scaled to demands[j] on plant j (one ``scale_to_demand`` per distinct demand)."""
    out = refs
    for d in np.unique(demands):
        sel = np.nonzero(demands == d)[0]
        take = lambda t: jax.tree_util.tree_map(lambda a: np.asarray(a)[sel], t)
        scaled, _ = feasibility.scale_to_demand(take(refs), take(plants), horizon, float(d))
        out = jax.tree_util.tree_map(lambda o, s: _put(o, sel, s), out, scaled)
    return out


def _put(a, sel, v):
    a = np.array(a, dtype=float, copy=True)
    a[sel] = v
    return a


def rest_after(refs, horizon: float) -> np.ndarray:
    """Seconds of rest at the end of each reference (x_d constant from then on up to the horizon): the end
    of its last move for a reference of moves only, 0 for one with sines or a chirp (never at rest)."""
    amp = np.asarray(refs.amp, float)
    osc = np.any(amp != 0, axis=-1) | (np.asarray(refs.chirp_amp, float) != 0)
    dx = np.asarray(refs.move_dx, float)
    end = np.where(dx != 0, np.asarray(refs.move_t0, float) + np.asarray(refs.move_dur, float), 0.0).max(axis=-1)
    return np.where(osc, 0.0, np.maximum(horizon - end, 0.0))


def job(r: Resolved) -> batch.Job:
    cached = batch.chunk_cache(lambda idx: case_inputs(r, idx))

    def inputs(ctl, idx):
        refs, plants, _ = cached(idx)
        return batch.tile(r.loaded[ctl].params(ctl), len(idx)), plants, refs

    demand = bool(r.cfg.demand)
    return batch.Job(n_cases=r.n_cases, controllers=CONTROLLERS, cfgs=r.sims, spec=r.spec,
                     inputs=inputs, meta=lambda idx: cached(idx)[2],
                     meta_columns=META_COLUMNS + (DEMAND_META if demand else ()),
                     sensor=r.sensor, noise_index=(lambda idx: np.asarray(idx) % r.cfg.n) if demand else None,
                     metric_columns=batch.METRIC_COLUMNS + (batch.DEMAND_COLUMNS if demand else ()))


# ------------------------------------------------------------------------------ tables

TABLE = (("violation_rate_runs", "violation rate (runs)", ".3f"),
         ("violation_share_samples", "violation share (samples)", ".4f"),
         ("max_abs_e1_p50", "max\\|e1\\| p50 (rad)", ".4g"), ("max_abs_e1_p95", "p95 (rad)", ".4g"),
         ("max_abs_e1_max", "max (rad)", ".4g"), ("max_abs_e1_after_p95", "after transient p95 (rad)", ".4g"),
         ("rms_e1_mean", "mean RMS e1 (rad)", ".4g"), ("peak_abs_u_max", "max peak \\|u\\| (N·m)", ".4g"),
         ("tv_u_mean", "mean TV(u) (N·m)", ".4g"), ("rms_du_mean", "mean RMS Δu (N·m)", ".4g"),
         ("saturated_share_mean", "mean saturated share", ".3f"), ("diverged", "diverged", "d"))


def markdown_table(summary: dict) -> str:
    """One row per controller; percentiles and means over its non-diverged runs."""
    lines = ["| controller | " + " | ".join(t[1] for t in TABLE) + " |", "|" + "---|" * (len(TABLE) + 1)]
    for ctl, s in summary.items():
        lines.append(f"| {ctl.upper()} | " + " | ".join(stats.fmt(s[k], f) for k, _, f in TABLE) + " |")
    return "\n".join(lines)


def _rate_table(title: str, table: dict) -> str:
    groups = sorted({g for d in table.values() for g in d})
    lines = [f"| {title} | " + " | ".join(c.upper() for c in table) + " |", "|" + "---|" * (len(table) + 1)]
    for g in groups:
        lines.append(f"| {g} | " + " | ".join(stats.fmt(table[c].get(g), ".3f") for c in table) + " |")
    return "\n".join(lines)


def feasibility_line(rows: Sequence[dict]) -> str:
    """How many cases ask more torque of the rigid-body model than the limit allows."""
    ratio = np.array([float(r["u_req_over_umax"]) for r in rows if r["controller"] == rows[0]["controller"]])
    return (f"Feasibility: u_req/u_max (peak torque the rigid-body model needs over the torque limit) "
            f"median {np.median(ratio):.3g}, max {np.max(ratio):.3g}; {int(np.sum(ratio > 1))} of {ratio.size} "
            f"cases above 1 (not trackable exactly within the limit by any controller).")


def summary_markdown(r: Resolved, summary: dict, by_family: dict, by_plant: dict, rows: Sequence[dict]) -> str:
    c = r.cfg
    F1 = r.spec
    txt = [
        "# anfc compare",
        "",
        f"N = {c.n} cases (reference × plant draw) × {len(summary)} controllers = {len(rows)} runs; "
        f"horizon {r.horizon:g} s, h = {r.sims['anfc'].h:g} s, {c.dtype}, seed {c.seed}"
        + (f", ramp-in {r.ramp:g} s." if r.table is None else "."),
        f"Presets: ANFC `{c.presets[0]}`, ANC `{c.presets[1]}`, PID `{c.presets[2]}`. "
        + (f"Reference: every case runs the file `{c.reference_file}` ({ref_table.describe(r.table)}; no ramp-in). "
         if r.table is not None else f"Families: {', '.join(c.families)}. ") + f"Plant draws: {', '.join(c.plants)} "
        f"(±{c.variation_pct:g} % for perturbed).",
        f"Violation: any sample with |e1| ≥ F1(t) = {float(F1.phi0[0]):g}·e^(−{float(F1.a[0]):g}t) + "
        f"{float(F1.phiinf[0]):g} rad (the ANFC preset's first funnel, for all controllers), or divergence. "
        f"Percentiles and means are over the non-diverged runs (– where there is none); the after-transient "
        f"figures start at t = {r.sims['anfc'].transient:g} s.",
        feasibility_line(rows),
        "",
        markdown_table(summary),
        "",
        "Violation rate (share of runs) per reference family:",
        "",
        _rate_table("family", by_family),
        "",
        "Violation rate (share of runs) per plant draw:",
        "",
        _rate_table("plant", by_plant),
        "",
    ]
    return "\n".join(txt)


DEMAND_TABLE = (("diverged", "diverged", "d"), ("lost_1rad", "max\\|e1\\| ≥ 1 rad or div.", "d"),
                ("max_abs_e1_over_p50", "max\\|e1\\| while over p50 (rad)", ".4g"),
                ("max_abs_e1_over_p95", "p95", ".4g"), ("max_abs_e1_over_max", "max", ".4g"),
                ("max_abs_e1_post_p50", "max\\|e1\\| after p50 (rad)", ".4g"),
                ("max_abs_e1_post_p95", "p95", ".4g"), ("max_abs_e1_post_max", "max", ".4g"),
                ("t_reenter_f1_p50", "re-entry into F1 p50 (s)", ".3g"), ("t_reenter_f1_p95", "p95", ".3g"),
                ("reenter_dwell_share", "back in F1 ≤ 1 s, dwelling runs", ".3f"), ("dwell_runs", "of", "d"),
                ("reenter_tail_share", "back in F1 ≤ 1 s, runs with ≥ 1 s left", ".3f"), ("tail_runs", "of", "d"),
                ("saturated_share_mean", "mean saturated share", ".3f"))


def demand_markdown(r: Resolved, demand: dict) -> str:
    """The torque-demand table: one row per demand and controller."""
    lines = [f"## Torque demand (`--demand {','.join(f'{d:g}' for d in r.cfg.demand)}`)", "",
             f"Each of the {r.cfg.n} references is scaled so that u_req = D·u_max on its truth plant. \"Over\": the "
             f"samples from the first to the last whose rigid-body demand exceeds u_max; \"after\": the samples after "
             f"the last one. Re-entry: time from the last over-limit sample until |e1| < F1 holds to the end "
             f"(percentiles over the runs that get back). Dwelling runs: the reference is at rest for ≥ 1 s at the "
             f"end. Divergence rule: |e1| ≥ {r.sims['anfc'].div_error:g} rad, |x| ≥ {r.sims['anfc'].div_bound:g} "
             f"or a non-finite value. Figures over the non-diverged runs.", "",
             "| D | controller | " + " | ".join(t[1] for t in DEMAND_TABLE) + " |",
             "|" + "---|" * (len(DEMAND_TABLE) + 2)]
    for d, per in demand.items():
        for ctl, s in per.items():
            lines.append(f"| {d} | {ctl.upper()} | " + " | ".join(stats.fmt(s[k], f) for k, _, f in DEMAND_TABLE) + " |")
    return "\n".join(lines)


def worst_cases(rows: Sequence[dict], controller: str, k: int = 3) -> list[int]:
    """Case indices of the k worst runs of a controller (diverged first, then max|e1|)."""
    rs = [r for r in rows if r["controller"] == controller]
    key = lambda r: (-int(r["diverged"]), -(float(r["max_abs_e1"]) if r["max_abs_e1"] is not None else np.inf),
                     int(r["case"]))
    return [int(r["case"]) for r in sorted(rs, key=key)[:k]]


def _worst_traces(r: Resolved, rows: Sequence[dict], worst_k: int) -> dict:
    """{controller: [(meta, row, t, e1, F1)]} of each controller's worst runs, re-simulated."""
    traces = {}
    for ctl in CONTROLLERS:
        cases = worst_cases(rows, ctl, worst_k)
        if not cases:
            continue
        refs, plants, meta = case_inputs(r, np.array(cases))
        rec = batch.record_runs(ctl, r.sims[ctl], batch.tile(r.loaded[ctl].params(ctl), len(cases)),
                                plants, refs, r.spec, sensor=batch.run_sensors(r.sensor, cases))
        info = {row["case"]: row for row in rows if row["controller"] == ctl}
        traces[ctl] = [(meta[j], info[cases[j]], rec.t[j], rec.e[j, :, 0], rec.F[j, :, 0])
                       for j in range(len(cases))]
    return traces


def write_outputs(r: Resolved, rows: Sequence[dict], out: str, worst_k: int = 3, with_figures: bool = True) -> dict:
    """summary.{json,csv,md}, breakdown.json and (unless ``with_figures`` is False) the figures."""
    from .. import files
    from . import figures

    summary = stats.summarize_rows(rows, CONTROLLERS)
    by_family = stats.violation_rate_by(rows, CONTROLLERS, "family")
    by_plant = stats.violation_rate_by(rows, CONTROLLERS, "plant_kind")
    files.write_json(os.path.join(out, "summary.json"), summary)
    files.write_json(os.path.join(out, "breakdown.json"), {"family": by_family, "plant_kind": by_plant})
    files.write_text(os.path.join(out, "summary.csv"), batch.rows_to_csv(
        [{"controller": c, **s} for c, s in summary.items()], ("controller", *SUMMARY_KEYS)))
    text = summary_markdown(r, summary, by_family, by_plant, rows)
    demand = None
    if r.cfg.demand:
        demand = stats.demand_summary(rows, CONTROLLERS, r.horizon)
        files.write_json(os.path.join(out, "demand.json"), demand)
        text += "\n" + demand_markdown(r, demand) + "\n"
    files.write_text(os.path.join(out, "summary.md"), text)
    if with_figures:
        figures.cdf_figure(rows, CONTROLLERS, float(r.spec.phiinf[0]), float(r.spec.phi0[0]),
                           os.path.join(out, "cdf_max_e1.png"), transient=r.sims["anfc"].transient)
        figures.violation_figure(by_family, by_plant, os.path.join(out, "violation_rate.png"))
        if worst_k > 0:  # --worst 0: no worst-run figure (and no re-simulation for it)
            figures.worst_figure(_worst_traces(r, rows, worst_k), os.path.join(out, "worst_trajectories.png"))
        if demand is not None:
            figures.demand_figure(demand, CONTROLLERS, os.path.join(out, "demand_e1.png"), float(r.spec.phiinf[0]))
    return summary
