"""``anfc compare``: ANFC, ANC and PID on the same N references and the same plant draws.

Case i = (reference ``families.generate`` case i, plant draw ``plant_draws.generate`` case
i); families cycle with i and plant kinds cycle with i // n_families, so every (family,
kind) pair is equally represented. All three controllers share one sample time, horizon
and divergence rule (the ANFC preset's ``[sim]``); each keeps its own preset's gain form,
recovery switch, gains and nominal model. Violations of every controller are counted
against the ANFC preset's first funnel F1.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Optional, Sequence

import numpy as np

from .. import __version__
from ..config import presets
from . import batch, families, plant_draws
from ..sim import controllers
from ..sim.params import validate_sim

CONTROLLERS = controllers.names()

META_COLUMNS = ("case", "family", "plant_kind", "J_m", "J_l", "b_m", "b_l", "k", "alpha", "deadzone",
                "dl_step", "dl_t_step")
SUMMARY_KEYS = ("violation_rate", "max_abs_e1_p50", "max_abs_e1_p95", "max_abs_e1_max", "rms_e1_mean",
                "peak_abs_u_max", "tv_u_mean", "diverged")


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


@dataclasses.dataclass(frozen=True)
class Resolved:
    cfg: CompareConfig
    loaded: dict  # controller -> Preset
    sims: dict  # controller -> SimConfig
    horizon: float
    ramp: float

    @property
    def spec(self):
        return self.loaded["anfc"].spec

    @property
    def base_plant(self):
        return self.loaded["anfc"].plant


def resolve(c: CompareConfig) -> Resolved:
    """Validate everything and load the presets (ValueError with a message on bad input)."""
    if isinstance(c.n, bool) or not isinstance(c.n, int) or c.n <= 0:
        raise ValueError(f"--n must be an integer > 0, got {c.n!r}")
    families.check_families(c.families)
    plant_draws.check_kinds(c.plants)
    plant_draws.check_variation(c.variation_pct)
    if isinstance(c.seed, bool) or not isinstance(c.seed, int) or c.seed < 0:
        raise ValueError(f"--seed must be an integer >= 0, got {c.seed!r}")
    loaded, sims, horizon = load_presets(c.presets, "--preset-{ctl}", c.horizon, c.transient,
                                         "sim (--horizon/--transient)")
    ramp = float(loaded["anfc"].ramp if c.ramp is None else c.ramp)
    if not (np.isfinite(ramp) and ramp >= 0):
        raise ValueError(f"--ramp must be >= 0 (0 = raw references), got {ramp!r}")
    return Resolved(c, loaded, sims, horizon, ramp)


def load_presets(sources, label: str, horizon, transient, where: str):
    """(presets, SimConfigs, horizon) of the three controllers. All share the ANFC preset's
    sample time, substeps, horizon and divergence rule; each keeps its own gain form and
    recovery switch. label names a source in errors ("{ctl}" is replaced)."""
    loaded = {}
    for ctl, src in zip(CONTROLLERS, sources):
        try:
            loaded[ctl] = presets.load(src)
        except ValueError as exc:
            raise ValueError(f"{label.format(ctl=ctl)}: {exc}") from None
    a = loaded["anfc"]
    horizon = float(a.sim.horizon if horizon is None else horizon)
    transient = min(a.sim.transient, horizon / 2) if transient is None else float(transient)
    base = a.sim.replace(horizon=horizon, transient=transient, record=False)
    validate_sim(base, where)
    sims = {ctl: base.replace(gain_form=loaded[ctl].sim.gain_form, recovery=loaded[ctl].sim.recovery)
            for ctl in CONTROLLERS}
    return loaded, sims, horizon


def config_dict(r: Resolved) -> dict:
    """Everything the rows depend on (the resume fingerprint covers it)."""
    c = r.cfg
    return {"version": __version__, "n": c.n, "families": list(c.families), "plants": list(c.plants),
            "variation_pct": c.variation_pct, "seed": c.seed, "horizon": r.horizon, "ramp": r.ramp,
            "dtype": c.dtype,
            "sims": {k: dataclasses.asdict(v) for k, v in r.sims.items()},
            "presets": {k: presets.to_dict(p) for k, p in r.loaded.items()},
            "bounds": {"V_MAX": families.V_MAX, "A_MAX": families.A_MAX}}


def case_inputs(r: Resolved, idx):
    """(stacked refs, stacked plants, meta rows) of case indices idx."""
    c = r.cfg
    refs, fams = families.generate(idx, c.families, c.seed, r.horizon, r.ramp)
    plants, kinds = plant_draws.generate(idx, c.plants, r.base_plant, c.variation_pct, c.seed,
                                         r.horizon, n_families=len(c.families))
    meta = [{"case": int(i), "family": f, "plant_kind": k,
             **{name: float(getattr(p, name)) for name in META_COLUMNS[3:]}}
            for i, f, k, p in zip(idx, fams, kinds, plants)]
    return refs, plant_draws.stack(plants), meta


def study(r: Resolved) -> batch.Study:
    memo = {}

    def cached(idx):
        key = (int(idx[0]), len(idx))
        if key not in memo:
            memo.clear()
            memo[key] = case_inputs(r, idx)
        return memo[key]

    def inputs(ctl, idx):
        refs, plants, _ = cached(idx)
        return batch.tile(r.loaded[ctl].params(ctl), len(idx)), plants, refs

    return batch.Study(n_cases=r.cfg.n, controllers=CONTROLLERS, cfgs=r.sims, spec=r.spec,
                       inputs=inputs, meta=lambda idx: cached(idx)[2], meta_columns=META_COLUMNS)


# ------------------------------------------------------------------------------ statistics

def summarize(rows: Sequence[dict], controllers: Sequence[str]) -> dict:
    """{controller: {violation_rate, max|e1| p50/p95/max, mean RMS, max peak |u|, mean TV(u),
    diverged count}} over all runs of each controller."""
    out = {}
    for ctl in controllers:
        rs = [r for r in rows if r["controller"] == ctl]
        if not rs:
            continue
        col = lambda k: np.array([float(r[k]) for r in rs])
        me = col("max_abs_e1")
        out[ctl] = {
            "violation_rate": float(np.mean(col("violated"))),
            "max_abs_e1_p50": float(np.percentile(me, 50)),
            "max_abs_e1_p95": float(np.percentile(me, 95)),
            "max_abs_e1_max": float(np.max(me)),
            "rms_e1_mean": float(np.mean(col("rms_e1"))),
            "peak_abs_u_max": float(np.max(col("peak_abs_u"))),
            "tv_u_mean": float(np.mean(col("tv_u"))),
            "diverged": int(np.sum(col("diverged"))),
        }
    return out


def breakdown(rows: Sequence[dict], controllers: Sequence[str], key: str) -> dict:
    """{controller: {group: violation rate}} for key = 'family' or 'plant_kind'."""
    groups = sorted({r[key] for r in rows}, key=lambda g: str(g))
    out = {}
    for ctl in controllers:
        out[ctl] = {}
        for g in groups:
            v = [r["violated"] for r in rows if r["controller"] == ctl and r[key] == g]
            if v:
                out[ctl][g] = float(np.mean(v))
    return out


def markdown_table(summary: dict) -> str:
    head = ("| controller | violation rate | max\\|e1\\| p50 (rad) | p95 (rad) | max (rad) | mean RMS e1 (rad) "
            "| max peak \\|u\\| (N·m) | mean TV(u) (N·m) | diverged |")
    lines = [head, "|" + "---|" * 9]
    for ctl, s in summary.items():
        lines.append(f"| {ctl.upper()} | {s['violation_rate']:.3f} | {s['max_abs_e1_p50']:.4g} | "
                     f"{s['max_abs_e1_p95']:.4g} | {s['max_abs_e1_max']:.4g} | {s['rms_e1_mean']:.4g} | "
                     f"{s['peak_abs_u_max']:.4g} | {s['tv_u_mean']:.4g} | {s['diverged']} |")
    return "\n".join(lines)


def _rate_table(title: str, table: dict) -> str:
    groups = sorted({g for d in table.values() for g in d})
    lines = [f"| {title} | " + " | ".join(c.upper() for c in table) + " |", "|" + "---|" * (len(table) + 1)]
    for g in groups:
        lines.append(f"| {g} | " + " | ".join(f"{table[c].get(g, float('nan')):.3f}" for c in table) + " |")
    return "\n".join(lines)


def summary_markdown(r: Resolved, summary: dict, by_family: dict, by_plant: dict, n_runs: int) -> str:
    c = r.cfg
    F1 = r.spec
    txt = [
        "# anfc compare",
        "",
        f"N = {c.n} cases (reference × plant draw) × {len(summary)} controllers = {n_runs} runs; "
        f"horizon {r.horizon:g} s, h = {r.sims['anfc'].h:g} s, {c.dtype}, seed {c.seed}, ramp-in {r.ramp:g} s.",
        f"Presets: ANFC `{c.presets[0]}`, ANC `{c.presets[1]}`, PID `{c.presets[2]}`. "
        f"Families: {', '.join(c.families)}. Plant draws: {', '.join(c.plants)} "
        f"(±{c.variation_pct:g} % for perturbed).",
        f"Violation: any sample with |e1| ≥ F1(t) = {float(F1.phi0[0]):g}·e^(−{float(F1.a[0]):g}t) + "
        f"{float(F1.phiinf[0]):g} rad (the ANFC preset's first funnel, for all controllers), or divergence.",
        "",
        markdown_table(summary),
        "",
        "Violation rate per reference family:",
        "",
        _rate_table("family", by_family),
        "",
        "Violation rate per plant draw:",
        "",
        _rate_table("plant", by_plant),
        "",
    ]
    return "\n".join(txt)


def worst_cases(rows: Sequence[dict], controller: str, k: int = 3) -> list[int]:
    """Case indices of the k worst runs of a controller (diverged first, then max|e1|)."""
    rs = [r for r in rows if r["controller"] == controller]
    rs.sort(key=lambda r: (-int(r["diverged"]), -float(r["max_abs_e1"]), int(r["case"])))
    return [int(r["case"]) for r in rs[:k]]


def write_outputs(r: Resolved, rows: Sequence[dict], out: str, worst_k: int = 3, figures: bool = True) -> dict:
    from .. import io
    from . import figures as compare_plots

    summary = summarize(rows, CONTROLLERS)
    by_family = breakdown(rows, CONTROLLERS, "family")
    by_plant = breakdown(rows, CONTROLLERS, "plant_kind")
    io.write_json(os.path.join(out, "summary.json"), summary)
    io.write_json(os.path.join(out, "breakdown.json"), {"family": by_family, "plant_kind": by_plant})
    io.write_text(os.path.join(out, "summary.csv"), batch.rows_to_csv(
        [{"controller": c, **s} for c, s in summary.items()], ("controller", *SUMMARY_KEYS)))
    io.write_text(os.path.join(out, "summary.md"), summary_markdown(r, summary, by_family, by_plant, len(rows)))
    if figures:
        phiinf1 = float(r.spec.phiinf[0])
        compare_plots.cdf_figure(rows, CONTROLLERS, phiinf1, float(r.spec.phi0[0]),
                                 os.path.join(out, "cdf_max_e1.png"), transient=r.sims["anfc"].transient)
        compare_plots.violation_figure(by_family, by_plant, os.path.join(out, "violation_rate.png"))
        traces = {}
        for ctl in CONTROLLERS:
            cases = worst_cases(rows, ctl, worst_k)
            if not cases:
                continue
            refs, plants, meta = case_inputs(r, np.array(cases))
            rec = batch.record_runs(ctl, r.sims[ctl], batch.tile(r.loaded[ctl].params(ctl), len(cases)),
                                    plants, refs, r.spec)
            info = {(row["case"]): row for row in rows if row["controller"] == ctl}
            traces[ctl] = [(meta[j], info[cases[j]], rec.t[j], rec.e[j, :, 0], rec.F[j, :, 0])
                           for j in range(len(cases))]
        compare_plots.worst_figure(traces, os.path.join(out, "worst_trajectories.png"))
    return summary
