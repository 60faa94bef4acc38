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
``C``, ``leak``, ``input_scale``; ANFC and ANC): the schema's paths (``schema.parse_path``)
of the real-valued fields in ``SWEEPABLE``. Vectors take an index (``anfc.k[3]``,
``anfc.lam[1][2]``) or, without one, set every entry (``anfc.lam[1]``: every entry of row 1).
A point is applied with ``schema.with_values``, so its values get the preset file's checks. When ``plant.alpha`` is swept and
``plant.r`` is not, r is rescaled with α (r·α, the backlash shape, is kept). Violations are
counted against the base ANFC preset's funnel F1 at every point, so points stay comparable.
Random mode draws ranges uniformly (log-uniformly for ``scale = "log"``) and value lists by
uniform choice.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from typing import Optional

import numpy as np

from .. import files
from ..config import schema
from ..config.fields import choice, integer, number
from ..sim import controllers
from . import families, plant_draws, stats
from .names import check_controllers

CONTROLLERS = controllers.names()

TOP_KEYS = ("mode", "samples", "seed", "controllers", "n_refs", "families", "plants", "plant_variation",
            "horizon", "transient", "preset", *(f"preset_{c}" for c in CONTROLLERS), "metric", "params")


def _readers(section: str) -> tuple:
    """The controllers whose runs a parameter of ``section`` changes (from the registry)."""
    entries = [controllers.get(c) for c in CONTROLLERS]
    if section == "plant":  # the truth plant of every run
        return CONTROLLERS
    if section in ("model", "esn"):  # nominal model and reservoir of the DSC designs
        return tuple(e.name for e in entries if e.dsc)
    return tuple(e.name for e in entries if e.section == section)


# What a sweep may set: the real-valued fields (numbers, vectors, matrices) of the schema's
# tables that some controller reads; [sim] and [sensor] are shared by every controller of a
# run (the ANFC preset's), and integer, flag and choice fields are structure, not a point.
_SWEPT_SECTIONS = ["plant", "model", "pid",
                   *(controllers.get(c).section for c in CONTROLLERS if controllers.get(c).dsc), "esn"]
SWEEPABLE = {s: tuple(n for n, f in schema.SECTIONS[s].items() if f.kind in ("number", "vector", "matrix"))
             for s in dict.fromkeys(_SWEPT_SECTIONS)}
AFFECTS = {s: _readers(s) for s in SWEEPABLE}
OPTIONS = {"mode": choice(("grid", "random")), "samples": integer(">= 1"), "seed": integer(">= 0"),
           "n_refs": integer(">= 1"), "value": number(), "num": integer(">= 2"), "scale": choice(("lin", "log"))}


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


def _check(option: str, where: str, v):
    """``v`` checked by the rule ``OPTIONS[option]`` (config/fields.py), named ``where``."""
    try:
        return OPTIONS[option].check(where, v)
    except ValueError as exc:
        _err(str(exc))


def parse_name(name: str) -> tuple:
    """(section, field, index) of a swept parameter: the schema's path (``schema.parse_path``)
    of a field in ``SWEEPABLE``."""
    head = name.split("[", 1)[0] if isinstance(name, str) else ""
    section, _, field = head.partition(".")
    if field not in SWEEPABLE.get(section, ()):
        allowed = "; ".join(f"{s}.{{{','.join(f)}}}" for s, f in SWEEPABLE.items())
        _err(f"unknown parameter name {name!r}; allowed: {allowed} (vectors may take [i])")
    try:
        return schema.parse_path(name)
    except ValueError as exc:
        _err(str(exc))


def _param(name: str, spec, mode: str) -> Param:
    section, field, index = parse_name(name)
    base = dict(name=name, section=section, field=field, index=index)
    if isinstance(spec, list):
        if not spec:
            _err(f"params.{name!r}: the list of values is empty")
        vals = tuple(_check("value", f"params.{name!r}[{i}]", v) for i, v in enumerate(spec))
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
    lo, hi = _check("value", f"params.{name!r}.min", spec["min"]), _check("value", f"params.{name!r}.max", spec["max"])
    if not lo < hi:
        _err(f"params.{name!r}: min must be < max, got min={lo!r}, max={hi!r}")
    scale = _check("scale", f"params.{name!r}.scale", spec.get("scale", "lin"))
    if scale == "log" and lo <= 0:
        _err(f"params.{name!r}: a log range needs min > 0, got {lo!r}")
    num = spec.get("num")
    if mode == "grid":
        if num is None:
            _err(f"params.{name!r}: a grid range needs num (number of points)")
        num = _check("num", f"params.{name!r}.num", num)
    elif num is not None:
        _err(f"params.{name!r}: num is for grid mode; random mode uses the top-level samples")
    return Param(lo=lo, hi=hi, num=num, scale=scale, **base)


def from_dict(d: dict) -> Sweep:
    if not isinstance(d, dict):
        _err("the file must be a TOML table")
    unknown = sorted(set(d) - set(TOP_KEYS))
    if unknown:
        _err(f"unknown key {unknown[0]!r}; allowed keys: {list(TOP_KEYS)}")
    mode = _check("mode", "mode", d.get("mode", "grid"))
    ps = d.get("params")
    if not isinstance(ps, dict) or not ps:
        _err("[params] must be a table with at least one parameter")
    params = tuple(_param(n, s, mode) for n, s in ps.items())
    samples = 0
    if mode == "random":
        if "samples" not in d:
            _err("random mode needs samples (number of points)")
        samples = _check("samples", "samples", d["samples"])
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
            kw["plant_variation"] = plant_draws.check_variation(_check("value", "plant_variation", d["plant_variation"]))
    except ValueError as exc:
        _err(str(exc))
    for key in ("seed", "n_refs"):
        if key in d:
            kw[key] = _check(key, key, d[key])
    for key in ("horizon", "transient"):
        if key in d:
            kw[key] = _check("value", key, d[key])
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
    text = files.read_text(path, "sweep config")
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

def _value(par: Param, v):
    """The point's value for ``par`` as the schema takes it at ``par.name``: a number sets
    every entry below the index (``anfc.lam[1]`` = one row, ``anfc.k`` = every stage)."""
    shape = schema.field(par.section, par.field).shape()[len(par.index):]
    return np.full(shape, float(v)).tolist() if shape else float(v)


def values_for(p, sw: Sweep, values, ctl: str) -> dict:
    """{schema path: value} of one point for controller ``ctl``'s preset ``p``: the swept
    parameters it reads, and plant.r rescaled with a swept plant.alpha (r·α, the backlash
    shape, is kept; α = 0: no gap, r unused) unless r is swept too."""
    out = {par.name: _value(par, v) for par, v in zip(sw.params, values) if ctl in AFFECTS[par.section]}
    alpha = out.get("plant.alpha")
    if alpha is not None and not any(par.section == "plant" and par.field == "r" for par in sw.params) \
            and p.plant.alpha > 0 and alpha > 0:
        out["plant.r"] = p.plant.r * p.plant.alpha / alpha
    return out


def apply(base: dict, sw: Sweep, values) -> dict:
    """{controller: Preset} of one point, validated by the schema (``schema.with_values``;
    ValueError names the point)."""
    out = {}
    for ctl, p in base.items():
        try:
            out[ctl] = schema.with_values(p, values_for(p, sw, values, ctl))
        except ValueError as exc:
            what = ", ".join(f"{par.name}={v:g}" for par, v in zip(sw.params, values))
            raise ValueError(f"sweep point ({what}) for {ctl}: {exc}") from None
    return out
