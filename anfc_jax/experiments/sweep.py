"""``anfc sweep``: the batch job over a sweep's points and its outputs (tables, heat map).

The TOML format, the points and how a point is applied to the presets live in
``sweep_config`` (its names are re-exported here). Case i = (point i // n_refs, reference
i % n_refs): every point sees the same references (scaled to the base ANFC preset's servo,
``families.limits_of``); plant draws are applied on top of each point's plant (load steps as a
share of that plant's u_max). Statistics per point and controller are ``stats.SUMMARY_KEYS``.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from .. import __version__
from ..config import presets
from . import batch, families, plant_draws, setup, stats
from .sweep_config import (AFFECTS, CONTROLLERS, SWEEPABLE, TOP_KEYS, Param, Sweep, apply, from_dict,  # noqa: F401
                           load, parse_name, points, values_for)


# ------------------------------------------------------------------------------ resolve / job

@dataclasses.dataclass(frozen=True)
class Resolved:
    sw: Sweep
    base: dict  # controller -> Preset
    points: np.ndarray
    point_presets: tuple  # per point: {controller: Preset}
    sims: dict
    horizon: float
    ramp: float
    dtype: str

    @property
    def n_cases(self) -> int:
        return len(self.points) * self.sw.n_refs

    @property
    def sensor(self):
        return setup.shared_sensor(self.base["anfc"])

    @property
    def spec(self):
        return self.base["anfc"].spec


def resolve(sw: Sweep, dtype: str = "float64") -> Resolved:
    base, sims, horizon = setup.load_presets(sw.presets, "sweep config preset_{ctl}", sw.horizon,
                                               sw.transient, "sweep config (horizon/transient)")
    pts = points(sw)
    pp = tuple(apply(base, sw, v) for v in pts)
    return Resolved(sw, base, pts, pp, sims, horizon, float(base["anfc"].ramp), dtype)


def config_dict(r: Resolved) -> dict:
    sw = r.sw
    return {"version": __version__, "mode": sw.mode, "seed": sw.seed, "controllers": list(sw.controllers),
            "n_refs": sw.n_refs, "families": list(sw.families), "plants": list(sw.plants),
            "plant_variation": sw.plant_variation, "horizon": r.horizon, "ramp": r.ramp, "dtype": r.dtype,
            "params": [p.name for p in sw.params], "points": r.points.tolist(),
            "sims": {k: dataclasses.asdict(v) for k, v in r.sims.items()},
            "presets": {k: presets.to_dict(p) for k, p in r.base.items()}}


def _meta_columns(sw: Sweep) -> tuple:
    return ("case", "point", "ref", "family", "plant_kind", *[p.name for p in sw.params])


def case_inputs(r: Resolved, idx):
    """(stacked refs, stacked plants, meta rows, point of each case) of case indices idx."""
    sw = r.sw
    pt, j = idx // sw.n_refs, idx % sw.n_refs
    # every point sees the same references: scaled to the base ANFC preset's servo
    refs, fams = families.generate(j, sw.families, sw.seed, r.horizon, r.ramp, families.limits_of(r.base["anfc"]))
    plants, kinds = [], []
    for p_i, j_i in zip(pt, j):
        pl, kd = plant_draws.generate([j_i], sw.plants, r.point_presets[p_i]["anfc"].plant,
                                      sw.plant_variation, sw.seed, r.horizon, len(sw.families))
        plants.append(pl[0])
        kinds.append(kd[0])
    meta = [{"case": int(i), "point": int(p_i), "ref": int(j_i), "family": f, "plant_kind": k,
             **{par.name: float(r.points[p_i][n]) for n, par in enumerate(sw.params)}}
            for i, p_i, j_i, f, k in zip(idx, pt, j, fams, kinds)]
    return refs, plant_draws.stack(plants), meta, pt


def job(r: Resolved) -> batch.Job:
    sw = r.sw
    cached = batch.chunk_cache(lambda idx: case_inputs(r, idx))

    def inputs(ctl, idx):
        refs, plants, _, pt = cached(idx)
        return batch.stack([r.point_presets[p_i][ctl].params(ctl) for p_i in pt]), plants, refs

    return batch.Job(n_cases=r.n_cases, controllers=sw.controllers, cfgs=r.sims, spec=r.spec,
                       inputs=inputs, meta=lambda idx: cached(idx)[2], meta_columns=_meta_columns(sw),
                       sensor=r.sensor, noise_index=lambda idx: np.asarray(idx) % sw.n_refs)


# ------------------------------------------------------------------------------ outputs

def summarize(r: Resolved, rows) -> list[dict]:
    """One entry per point: its parameter values and the compare statistics per controller."""
    by_point = {}
    for row in rows:
        by_point.setdefault(row["point"], []).append(row)
    out = []
    for p_i in range(len(r.points)):
        entry = {"point": p_i, "values": {par.name: float(r.points[p_i][n]) for n, par in enumerate(r.sw.params)}}
        entry.update(stats.summarize_rows(by_point.get(p_i, []), r.sw.controllers))
        out.append(entry)
    return out


def markdown_table(r: Resolved, summary: list, max_rows: int = 60) -> str:
    names = [p.name for p in r.sw.params]
    m = r.sw.metric
    head = "| point | " + " | ".join(names) + " | " + " | ".join(
        f"{c.upper()} violation rate (runs) | {c.upper()} max\\|e1\\| p95" for c in r.sw.controllers) + " |"
    lines = [head, "|" + "---|" * (1 + len(names) + 2 * len(r.sw.controllers))]
    for e in summary[:max_rows]:
        cells = [str(e["point"])] + [f"{e['values'][n]:.4g}" for n in names]
        for c in r.sw.controllers:
            cells += [stats.fmt(e[c]["violation_rate_runs"], ".3f"), stats.fmt(e[c]["max_abs_e1_p95"], ".4g")]
        lines.append("| " + " | ".join(cells) + " |")
    if len(summary) > max_rows:
        lines.append(f"\n({len(summary) - max_rows} more points in summary.csv; heat-map metric: {m})")
    return "\n".join(lines)


def write_outputs(r: Resolved, rows, out: str, with_figures: bool = True) -> list:
    from .. import files
    from . import figures

    sw = r.sw
    summary = summarize(r, rows)
    names = [p.name for p in sw.params]
    files.write_json(os.path.join(out, "summary.json"), {"params": names, "metric": sw.metric, "points": summary})
    flat = [{"point": e["point"], **e["values"], "controller": c, **e[c]} for e in summary for c in sw.controllers]
    files.write_text(os.path.join(out, "summary.csv"),
                  batch.rows_to_csv(flat, ("point", *names, "controller", *stats.SUMMARY_KEYS)))
    md = [f"# anfc sweep ({sw.mode}, {len(r.points)} points × {sw.n_refs} references, horizon {r.horizon:g} s, "
          f"{r.dtype})", "", markdown_table(r, summary), ""]
    files.write_text(os.path.join(out, "summary.md"), "\n".join(md))
    if with_figures:
        label = sw.metric.replace("_", " ")
        vals = {c: np.array([np.nan if e[c][sw.metric] is None else e[c][sw.metric] for e in summary], float)
                for c in sw.controllers}
        if len(sw.params) == 2 and sw.mode == "grid":
            xs, ys = sw.params[0].grid(), sw.params[1].grid()
            # product order: the first parameter varies slowest -> rows = x, transpose for (y, x)
            grids = {c: v.reshape(len(xs), len(ys)).T for c, v in vals.items()}
            figures.heatmap_figure(names[0], xs, names[1], ys, grids, label, os.path.join(out, "heatmap.png"),
                                   bounds=stats.BOUNDS[sw.metric])
        elif len(sw.params) == 1:
            order = np.argsort(r.points[:, 0])
            figures.line_figure(names[0], r.points[order, 0], {c: v[order] for c, v in vals.items()},
                                      label, os.path.join(out, "sweep.png"))
        figures.cdf_figure(rows, sw.controllers, float(r.spec.phiinf[0]), float(r.spec.phi0[0]),
                                 os.path.join(out, "cdf_max_e1.png"), transient=r.sims["anfc"].transient)
    return summary
