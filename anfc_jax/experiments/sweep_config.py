"""``anfc sweep`` configuration: the TOML schema, its points, and applying a point to presets.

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
    metric = "violation_rate_runs"  # what the heat map shows (a key of summary.json)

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
import re
import tomllib
from typing import Optional

import numpy as np

from .. import io
from ..config.presets import DSCSpec
from ..sim import controllers
from ..sim.params import ModelParams, PIDParams, PlantParams
from . import families, plant_draws, stats
from .names import check_controllers

CONTROLLERS = controllers.names()

TOP_KEYS = ("mode", "samples", "seed", "controllers", "n_refs", "families", "plants", "plant_variation",
            "horizon", "transient", "preset", *(f"preset_{c}" for c in CONTROLLERS), "metric", "params")
_FUNNEL = ("phi0", "phiinf", "a", "rec_eps", "rec_tau")
_DSC_FIELDS = tuple(f.name for f in dataclasses.fields(DSCSpec))
_DSC_SECTIONS = tuple(controllers.get(c).section for c in CONTROLLERS if controllers.get(c).dsc)
SECTIONS = {
    "plant": PlantParams._fields,
    "model": ModelParams._fields,
    "pid": PIDParams._fields,
    # a DSC design without funnels of its own (ANC) takes none of the funnel fields
    **{controllers.get(c).section: tuple(f for f in _DSC_FIELDS if controllers.get(c).own_funnel or f not in _FUNNEL)
       for c in CONTROLLERS if controllers.get(c).dsc},
    "esn": ("rho", "input_gain", "C", "leak", "input_scale"),
}


def _readers(section: str) -> tuple:
    """The controllers whose runs a parameter of ``section`` changes (from the registry)."""
    entries = [controllers.get(c) for c in CONTROLLERS]
    if section == "plant":  # the truth plant of every run
        return CONTROLLERS
    if section in ("model", "esn"):  # nominal model and reservoir of the DSC designs
        return tuple(e.name for e in entries if e.dsc)
    return tuple(e.name for e in entries if e.section == section)


AFFECTS = {s: _readers(s) for s in SECTIONS}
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
    metric: str = "violation_rate_runs"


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
    vector = section in _DSC_SECTIONS and field not in ("rec_eps", "rec_tau") or field == "input_scale"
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
    try:
        kw["controllers"] = check_controllers("controllers", kw.get("controllers", CONTROLLERS))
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
    try:
        metric = stats.check_key(d.get("metric", "violation_rate_runs"), "metric")
    except ValueError as exc:
        _err(str(exc))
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


def _section(p, section: str):
    return getattr(p, section)  # the preset's tables carry the section names


def _replaced(obj, changes: dict):
    """A NamedTuple (``_replace``) or frozen dataclass (``dataclasses.replace``) with fields changed."""
    return obj._replace(**changes) if hasattr(obj, "_replace") else dataclasses.replace(obj, **changes)


def apply_one(p, sw: Sweep, values, ctl: str):
    """The preset ``p`` of controller ``ctl`` at one point (not yet validated)."""
    changes = {}
    for par, v in zip(sw.params, values):
        if ctl not in AFFECTS[par.section]:
            continue
        sec = changes.setdefault(par.section, {})
        cur = sec.get(par.field, getattr(_section(p, par.section), par.field))
        sec[par.field] = _set(cur, par.index, v)
    plant = changes.get("plant", {})
    if "alpha" in plant and "r" not in plant and p.plant.alpha > 0 and plant["alpha"] > 0:
        plant["r"] = p.plant.r * p.plant.alpha / plant["alpha"]  # keep r·α, the backlash shape (α = 0: no gap, r unused)
    return p.replace(**{s: _replaced(_section(p, s), c) for s, c in changes.items()})


def apply(base: dict, sw: Sweep, values) -> dict:
    """{controller: Preset} of one point, validated (ValueError names the point)."""
    # Preset.validate checks every section through the one schema (config/schema.py)
    out = {}
    for ctl, p in base.items():
        try:
            out[ctl] = apply_one(p, sw, values, ctl).validate()
        except ValueError as exc:
            what = ", ".join(f"{par.name}={v:g}" for par, v in zip(sw.params, values))
            raise ValueError(f"sweep point ({what}) for {ctl}: {exc}") from None
    return out
