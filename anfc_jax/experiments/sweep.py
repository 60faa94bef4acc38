"""``anfc sweep``: a grid or random sweep over plant or controller parameters (TOML).

Format (every key optional except ``[params]``)::

    mode = "grid"                 # "grid" (Cartesian product) or "random"
    samples = 32                  # random mode: number of points
    seed = 0                      # references, plant draws and random points
    controllers = ["anfc", "anc", "pid"]
    n_refs = 16                   # references (cases) per point, the same ones at every point
    families = ["sine", "multisine", "p2p", "chirp", "bandlimited"]
    plants = ["nominal"]          # plant draws applied on top of each point's plant
    plant_variation = 20.0        # %, for "perturbed" draws
    horizon = 5.0                 # s (default: the ANFC preset's)
    preset = "default"            # base preset of all controllers, or per controller:
    # preset_anfc = "tuned.toml"; preset_anc = "..."; preset_pid = "..."
    metric = "violation_rate"     # what the heat map shows (a key of summary.json)

    [params]
    "plant.alpha" = [0.01, 0.02, 0.03]                              # values
    "anfc.k[0]" = {min = 10.0, max = 300.0, num = 5, scale = "log"}  # a range (grid: num points)

Names: ``plant.F`` (truth plant, all controllers), ``model.F`` (nominal model of ANFC/ANC),
``pid.F``, ``anfc.F`` / ``anc.F`` (``k``, ``lam``, ``m``, ``gamma``, ``sigma``; ANFC also
``phi0``, ``phiinf``, ``a``, ``rec_eps``, ``rec_tau``), ``esn.F`` (``rho``, ``input_gain``,
``C``, ``leak``, ``input_scale``; ANFC and ANC). Vectors take an index (``anfc.k[3]``,
``anfc.lam[1][2]``) or, without one, set every entry. When ``plant.alpha`` is swept and
``plant.r`` is not, r is rescaled with α (r·α, the backlash shape, is kept). Violations are
counted against the base ANFC preset's funnel F1 at every point, so points stay comparable.
Random mode draws ranges uniformly (log-uniformly for ``scale = "log"``) and value lists by
uniform choice.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import os
import re
import tomllib
from typing import Optional

import numpy as np

from .. import __version__, io
from ..config import presets
from . import batch, compare, families, plant_draws
from ..sim import controllers
from ..sim.params import ModelParams, PIDParams, PlantParams

CONTROLLERS = controllers.names()
from ..config.presets import DSCSpec

TOP_KEYS = ("mode", "samples", "seed", "controllers", "n_refs", "families", "plants", "plant_variation",
            "horizon", "transient", "preset", "preset_anfc", "preset_anc", "preset_pid", "metric", "params")
_FUNNEL = ("phi0", "phiinf", "a", "rec_eps", "rec_tau")
_DSC_FIELDS = tuple(f.name for f in dataclasses.fields(DSCSpec))
SECTIONS = {
    "plant": PlantParams._fields,
    "model": ModelParams._fields,
    "pid": PIDParams._fields,
    "anfc": _DSC_FIELDS,
    "anc": tuple(f for f in _DSC_FIELDS if f not in _FUNNEL),
    "esn": ("rho", "input_gain", "C", "leak", "input_scale"),
}
AFFECTS = {"plant": CONTROLLERS, "model": ("anfc", "anc"), "pid": ("pid",), "anfc": ("anfc",),
           "anc": ("anc",), "esn": ("anfc", "anc")}
_NAME = re.compile(r"^([a-z]+)\.([A-Za-z_0-9]+)((?:\[\d+\])*)$")


@dataclasses.dataclass(frozen=True)
class Param:
    name: str  # as written, e.g. "anfc.k[0]"
    section: str
    field: str
    index: tuple  # () or (i,) or (i, j)
    values: tuple = ()  # explicit values (grid points or choices)
    lo: Optional[float] = None
    hi: Optional[float] = None
    num: Optional[int] = None
    scale: str = "lin"

    def grid(self) -> np.ndarray:
        if self.values:
            return np.array(self.values, float)
        if self.scale == "log":
            return np.geomspace(self.lo, self.hi, self.num)
        return np.linspace(self.lo, self.hi, self.num)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.values:
            return np.array(self.values, float)[rng.integers(0, len(self.values), n)]
        if self.scale == "log":
            return np.exp(rng.uniform(math.log(self.lo), math.log(self.hi), n))
        return rng.uniform(self.lo, self.hi, n)


@dataclasses.dataclass(frozen=True)
class Sweep:
    params: tuple  # of Param
    mode: str = "grid"
    samples: int = 0
    seed: int = 0
    controllers: tuple = CONTROLLERS
    n_refs: int = 16
    families: tuple = families.FAMILIES
    plants: tuple = ("nominal",)
    plant_variation: float = 20.0
    horizon: Optional[float] = None
    transient: Optional[float] = None
    presets: tuple = ("default", "default", "default")
    metric: str = "violation_rate"


def _err(msg: str):
    raise ValueError(f"sweep config: {msg}")


def _number(where, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _err(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _int(where, v, lo) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        _err(f"{where} must be an integer >= {lo}, got {v!r}")
    return v


def parse_name(name: str) -> tuple:
    m = _NAME.match(name)
    allowed = "; ".join(f"{s}.{{{','.join(f)}}}" for s, f in SECTIONS.items())
    if not m or m.group(1) not in SECTIONS or m.group(2) not in SECTIONS[m.group(1)]:
        _err(f"unknown parameter name {name!r}; allowed: {allowed} (vectors may take [i])")
    section, field = m.group(1), m.group(2)
    index = tuple(int(i) for i in re.findall(r"\[(\d+)\]", m.group(3)))
    vector = section in ("anfc", "anc") and field not in ("rec_eps", "rec_tau") or field == "input_scale"
    size = {"gamma": 2, "sigma": 2}.get(field, 4)
    max_dims = 2 if field == "lam" else 1
    if index and not vector:
        _err(f"{name!r}: {section}.{field} is a scalar and takes no index")
    if len(index) > max_dims or any(i >= size for i in index):
        _err(f"{name!r}: index out of range for {section}.{field} (size {size}{'×4' if field == 'lam' else ''})")
    return section, field, index


def _param(name: str, spec, mode: str) -> Param:
    section, field, index = parse_name(name)
    base = dict(name=name, section=section, field=field, index=index)
    if isinstance(spec, list):
        if not spec:
            _err(f"params.{name!r}: the list of values is empty")
        vals = tuple(_number(f"params.{name!r}[{i}]", v) for i, v in enumerate(spec))
        if len(set(vals)) != len(vals):
            _err(f"params.{name!r}: repeated values {list(vals)}")
        return Param(values=vals, **base)
    if not isinstance(spec, dict):
        _err(f"params.{name!r} must be a list of values or a table {{min, max, num, scale}}, got {spec!r}")
    unknown = sorted(set(spec) - {"values", "min", "max", "num", "scale"})
    if unknown:
        _err(f"params.{name!r}: unknown key {unknown[0]!r} (allowed: values, min, max, num, scale)")
    if "values" in spec:
        if set(spec) - {"values"}:
            _err(f"params.{name!r}: give either values or min/max/num, not both")
        return _param(name, spec["values"], mode)
    if "min" not in spec or "max" not in spec:
        _err(f"params.{name!r}: a range needs min and max")
    lo, hi = _number(f"params.{name!r}.min", spec["min"]), _number(f"params.{name!r}.max", spec["max"])
    if not lo < hi:
        _err(f"params.{name!r}: min must be < max, got min={lo!r}, max={hi!r}")
    scale = spec.get("scale", "lin")
    if scale not in ("lin", "log"):
        _err(f"params.{name!r}.scale must be 'lin' or 'log', got {scale!r}")
    if scale == "log" and lo <= 0:
        _err(f"params.{name!r}: a log range needs min > 0, got {lo!r}")
    num = spec.get("num")
    if mode == "grid":
        if num is None:
            _err(f"params.{name!r}: a grid range needs num (number of points)")
        num = _int(f"params.{name!r}.num", num, 2)
    elif num is not None:
        _err(f"params.{name!r}: num is for grid mode; random mode uses the top-level samples")
    return Param(lo=lo, hi=hi, num=num, scale=scale, **base)


def from_dict(d: dict) -> Sweep:
    if not isinstance(d, dict):
        _err("the file must be a TOML table")
    unknown = sorted(set(d) - set(TOP_KEYS))
    if unknown:
        _err(f"unknown key {unknown[0]!r}; allowed keys: {list(TOP_KEYS)}")
    mode = d.get("mode", "grid")
    if mode not in ("grid", "random"):
        _err(f"mode must be 'grid' or 'random', got {mode!r}")
    ps = d.get("params")
    if not isinstance(ps, dict) or not ps:
        _err("[params] must be a table with at least one parameter")
    params = tuple(_param(n, s, mode) for n, s in ps.items())
    samples = 0
    if mode == "random":
        if "samples" not in d:
            _err("random mode needs samples (number of points)")
        samples = _int("samples", d["samples"], 1)
    elif "samples" in d:
        _err("samples is for random mode; a grid is the product of the parameter values")
    kw = {}
    for key in ("controllers", "families", "plants"):
        if key in d:
            v = d[key]
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                _err(f"{key} must be a list of names, got {v!r}")
            kw[key] = tuple(v)
    ctl = kw.get("controllers", CONTROLLERS)
    if not ctl or any(c not in CONTROLLERS for c in ctl) or len(set(ctl)) != len(ctl):
        _err(f"controllers must be distinct names from {list(CONTROLLERS)}, got {list(ctl)}")
    kw["controllers"] = tuple(c for c in CONTROLLERS if c in ctl)
    try:
        families.check_families(kw.get("families", families.FAMILIES))
        plant_draws.check_kinds(kw.get("plants", ("nominal",)))
        if "plant_variation" in d:
            kw["plant_variation"] = plant_draws.check_variation(_number("plant_variation", d["plant_variation"]))
    except ValueError as exc:
        _err(str(exc))
    if "seed" in d:
        kw["seed"] = _int("seed", d["seed"], 0)
    if "n_refs" in d:
        kw["n_refs"] = _int("n_refs", d["n_refs"], 1)
    for key in ("horizon", "transient"):
        if key in d:
            kw[key] = _number(key, d[key])
    pre = ["default"] * 3
    if "preset" in d:
        pre = [str(d["preset"])] * 3
    for i, c in enumerate(CONTROLLERS):
        if f"preset_{c}" in d:
            pre[i] = str(d[f"preset_{c}"])
    metric = d.get("metric", "violation_rate")
    if metric not in compare.SUMMARY_KEYS:
        _err(f"metric must be one of {list(compare.SUMMARY_KEYS)}, got {metric!r}")
    names = [p.name for p in params]
    targets = [(p.section, p.field) for p in params]
    if len(set(targets)) != len(targets) and any(not p.index for p in params):
        _err(f"a vector swept as a whole cannot also be swept by index: {names}")
    return Sweep(params=params, mode=mode, samples=samples, presets=tuple(pre), metric=metric, **kw)


def load(path: str) -> Sweep:
    text = io.read_text(path, "sweep config")
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"sweep config {path!r} is not valid TOML: {exc}") from None
    return from_dict(d)


def points(sw: Sweep) -> np.ndarray:
    """(n_points, n_params) parameter values; the grid's first parameter varies slowest."""
    if sw.mode == "grid":
        return np.array(list(itertools.product(*[p.grid() for p in sw.params])), float)
    rng = np.random.default_rng([sw.seed, 2])
    return np.stack([p.sample(rng, sw.samples) for p in sw.params], axis=1)


# ------------------------------------------------------------------------------ applying a point

def _set(cur, index, value):
    """cur (number, tuple or tuple of tuples) with entry ``index`` (or everything) set."""
    if not index:
        if isinstance(cur, tuple):
            return tuple(_set(c, (), value) for c in cur)
        return float(value)
    lst = list(cur)
    lst[index[0]] = _set(lst[index[0]], index[1:], value)
    return tuple(lst)


def apply(base: dict, sw: Sweep, values) -> dict:
    """{controller: Preset} of one point (validated; ValueError names the point)."""
    out = {}
    for ctl, p in base.items():
        d = {}
        for par, v in zip(sw.params, values):
            if ctl not in AFFECTS[par.section]:
                continue
            section = par.section
            src = {"plant": p.plant._asdict(), "model": p.model._asdict(), "pid": p.pid._asdict(),
                   "anfc": dataclasses.asdict(p.anfc), "anc": dataclasses.asdict(p.anc),
                   "esn": dataclasses.asdict(p.esn)}[section]
            cur = d.get(section, {}).get(par.field, src[par.field])
            cur = tuple(tuple(r) for r in cur) if par.field == "lam" else (tuple(cur) if isinstance(cur, (list, tuple)) else cur)
            d.setdefault(section, {})[par.field] = _set(cur, par.index, v)
        plant = d.get("plant", {})
        if "alpha" in plant and "r" not in plant and p.plant.alpha > 0:
            plant["r"] = p.plant.r * p.plant.alpha / plant["alpha"]
        toml_d = {s: {k: _to_toml_value(v) for k, v in sd.items()} for s, sd in d.items()}
        try:
            out[ctl] = presets.from_dict(toml_d, base=p)
        except ValueError as exc:
            what = ", ".join(f"{par.name}={v:g}" for par, v in zip(sw.params, values))
            raise ValueError(f"sweep point ({what}) for {ctl}: {exc}") from None
    return out


def _to_toml_value(v):
    if isinstance(v, tuple):
        return [_to_toml_value(x) for x in v]
    return float(v) if not isinstance(v, (int, str)) or isinstance(v, bool) else v


# ------------------------------------------------------------------------------ resolve / study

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
    def spec(self):
        return self.base["anfc"].spec


def resolve(sw: Sweep, dtype: str = "float64") -> Resolved:
    base, sims, horizon = compare.load_presets(sw.presets, "sweep config preset_{ctl}", sw.horizon,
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


def study(r: Resolved) -> batch.Study:
    sw = r.sw
    memo = {}

    def cached(idx):
        key = (int(idx[0]), len(idx))
        if key not in memo:
            memo.clear()
            pt, j = idx // sw.n_refs, idx % sw.n_refs
            refs, fams = families.generate(j, sw.families, sw.seed, r.horizon, r.ramp)
            plants, kinds = [], []
            for p_i, j_i in zip(pt, j):
                pl, kd = plant_draws.generate([j_i], sw.plants, r.point_presets[p_i]["anfc"].plant,
                                              sw.plant_variation, sw.seed, r.horizon, len(sw.families))
                plants.append(pl[0])
                kinds.append(kd[0])
            meta = [{"case": int(i), "point": int(p_i), "ref": int(j_i), "family": f, "plant_kind": k,
                     **{par.name: float(r.points[p_i][n]) for n, par in enumerate(sw.params)}}
                    for i, p_i, j_i, f, k in zip(idx, pt, j, fams, kinds)]
            memo[key] = (refs, plant_draws.stack(plants), meta, pt)
        return memo[key]

    def inputs(ctl, idx):
        refs, plants, _, pt = cached(idx)
        ps = [r.point_presets[p_i][ctl].params(ctl) for p_i in pt]
        import jax
        params = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x, float) for x in xs]), *ps)
        return params, plants, refs

    return batch.Study(n_cases=r.n_cases, controllers=sw.controllers, cfgs=r.sims, spec=r.spec,
                       inputs=inputs, meta=lambda idx: cached(idx)[2], meta_columns=_meta_columns(sw))


# ------------------------------------------------------------------------------ outputs

def summarize(r: Resolved, rows) -> list[dict]:
    """One entry per point: its parameter values and the compare statistics per controller."""
    by_point = {}
    for row in rows:
        by_point.setdefault(row["point"], []).append(row)
    out = []
    for p_i in range(len(r.points)):
        entry = {"point": p_i, "values": {par.name: float(r.points[p_i][n]) for n, par in enumerate(r.sw.params)}}
        entry.update(compare.summarize(by_point.get(p_i, []), r.sw.controllers))
        out.append(entry)
    return out


def markdown_table(r: Resolved, summary: list, max_rows: int = 60) -> str:
    names = [p.name for p in r.sw.params]
    m = r.sw.metric
    head = "| point | " + " | ".join(names) + " | " + " | ".join(
        f"{c.upper()} violation | {c.upper()} max\\|e1\\| p95" for c in r.sw.controllers) + " |"
    lines = [head, "|" + "---|" * (1 + len(names) + 2 * len(r.sw.controllers))]
    for e in summary[:max_rows]:
        cells = [str(e["point"])] + [f"{e['values'][n]:.4g}" for n in names]
        for c in r.sw.controllers:
            cells += [f"{e[c]['violation_rate']:.3f}", f"{e[c]['max_abs_e1_p95']:.4g}"]
        lines.append("| " + " | ".join(cells) + " |")
    if len(summary) > max_rows:
        lines.append(f"\n({len(summary) - max_rows} more points in summary.csv; heat-map metric: {m})")
    return "\n".join(lines)


def write_outputs(r: Resolved, rows, out: str, figures: bool = True) -> list:
    from .. import io
    from . import figures as compare_plots

    sw = r.sw
    summary = summarize(r, rows)
    names = [p.name for p in sw.params]
    io.write_json(os.path.join(out, "summary.json"), {"params": names, "metric": sw.metric, "points": summary})
    flat = [{"point": e["point"], **e["values"], "controller": c, **e[c]} for e in summary for c in sw.controllers]
    io.write_text(os.path.join(out, "summary.csv"),
                  batch.rows_to_csv(flat, ("point", *names, "controller", *compare.SUMMARY_KEYS)))
    md = [f"# anfc sweep ({sw.mode}, {len(r.points)} points × {sw.n_refs} references, horizon {r.horizon:g} s, "
          f"{r.dtype})", "", markdown_table(r, summary), ""]
    io.write_text(os.path.join(out, "summary.md"), "\n".join(md))
    if figures:
        label = sw.metric.replace("_", " ")
        vals = {c: np.array([e[c][sw.metric] for e in summary], float) for c in sw.controllers}
        if len(sw.params) == 2 and sw.mode == "grid":
            xs, ys = sw.params[0].grid(), sw.params[1].grid()
            # product order: the first parameter varies slowest -> rows = x, transpose for (y, x)
            grids = {c: v.reshape(len(xs), len(ys)).T for c, v in vals.items()}
            compare_plots.heatmap_figure(names[0], xs, names[1], ys, grids, label, os.path.join(out, "heatmap.png"))
        elif len(sw.params) == 1:
            order = np.argsort(r.points[:, 0])
            compare_plots.line_figure(names[0], r.points[order, 0], {c: v[order] for c, v in vals.items()},
                                      label, os.path.join(out, "sweep.png"))
        compare_plots.cdf_figure(rows, sw.controllers, float(r.spec.phiinf[0]), float(r.spec.phi0[0]),
                                 os.path.join(out, "cdf_max_e1.png"), transient=r.sims["anfc"].transient)
    return summary
