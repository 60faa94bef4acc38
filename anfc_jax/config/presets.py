"""Named parameter sets (``paper``, ``default``) and their TOML form.

A preset holds everything a run needs: static config, plant, the three controllers, the
reservoir, and the reference ramp-in. TOML is read with the standard library (tomllib);
the writer below covers exactly the value types a preset has (numbers, booleans, strings,
lists of numbers, lists of such lists). Unknown keys are errors.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from typing import Any

import numpy as np

from .. import io
from ..sim import controllers
from ..sim.params import (FunnelParams, ModelParams, PIDParams, PlantParams, SimConfig,
                     validate_dsc, validate_pid, validate_plant, validate_sim)


@dataclasses.dataclass(frozen=True)
class ESNSpec:
    n: int = 6
    seed: int = 0
    rho: float = 0.9
    input_gain: float = 1.0
    input_scale: tuple = (0.1, 0.1, 10.0, 0.1)
    C: float = 50.0
    leak: float = 1.0


@dataclasses.dataclass(frozen=True)
class DSCSpec:
    k: tuple
    lam: tuple  # 4 rows of (λ1, λ2, λ3, λ4)
    m: tuple = (0.5, 0.5, 0.5, 0.5)
    phi0: tuple = (0.12,) * 4
    phiinf: tuple = (0.028,) * 4
    a: tuple = (1.5,) * 4
    gamma: tuple = (100.0, 100.0)
    sigma: tuple = (0.01, 0.01)
    rec_eps: float = 0.1
    rec_tau: float = 0.2


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    description: str
    sim: SimConfig
    plant: PlantParams
    anfc: DSCSpec
    anc: DSCSpec
    pid: PIDParams
    esn: ESNSpec
    model: ModelParams
    ramp: float = 1.0  # s, reference ramp-in (0 = raw references)

    # ---- objects the simulator takes
    def params(self, controller: str):
        """The parameter pytree of a registered controller."""
        return controllers.get(controller).from_preset(self)

    @property
    def spec(self) -> FunnelParams:
        """The tracking specification funnel (ANFC's), used for violations of every controller."""
        return FunnelParams(np.array(self.anfc.phi0, float), np.array(self.anfc.phiinf, float),
                            np.array(self.anfc.a, float))

    def replace(self, **kw) -> "Preset":
        return dataclasses.replace(self, **kw)

    def validate(self) -> "Preset":
        validate_sim(self.sim)
        validate_plant(self.plant)
        validate_dsc(self.params("anfc"), "anfc")
        validate_dsc(self.params("anc"), "anc")
        validate_pid(self.pid)
        if not (math.isfinite(self.ramp) and self.ramp >= 0):
            raise ValueError(f"sim.ramp must be >= 0 (0 = raw references), got {self.ramp!r}")
        return self


from .builtins import BUILTIN  # noqa: E402  (the built-in presets use the classes above)


def names() -> list[str]:
    return sorted(BUILTIN)


def get(name: str) -> Preset:
    try:
        return BUILTIN[name]()
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {names()} or give a .toml path") from None


def load(name_or_path: str) -> Preset:
    """A built-in preset by name, or a preset TOML file by path."""
    if name_or_path in BUILTIN:
        return get(name_or_path)
    if name_or_path.endswith(".toml") or os.path.sep in name_or_path or os.path.exists(name_or_path):
        return from_toml_file(name_or_path)
    return get(name_or_path)


# ------------------------------------------------------------------------------ TOML

_SECTIONS = ("sim", "plant", "anfc", "anc", "pid", "esn", "model")
_SIM_KEYS = tuple(f.name for f in dataclasses.fields(SimConfig)
                  if f.name not in ("record", "remat", "unroll")) + ("ramp",)


def to_dict(p: Preset) -> dict:
    sim = {k: getattr(p.sim, k) for k in _SIM_KEYS if k != "ramp"}
    sim["ramp"] = p.ramp
    d = {"name": p.name, "description": p.description, "sim": sim,
         "plant": dict(p.plant._asdict()),
         "anfc": dataclasses.asdict(p.anfc), "anc": dataclasses.asdict(p.anc),
         "pid": dict(p.pid._asdict()), "esn": dataclasses.asdict(p.esn),
         "model": dict(p.model._asdict())}
    for key in ("phi0", "phiinf", "a", "rec_eps", "rec_tau"):  # ANC uses ANFC's funnel fields
        d["anc"].pop(key)
    return d


def _check_keys(section: str, got: dict, allowed) -> None:
    unknown = sorted(set(got) - set(allowed))
    if unknown:
        raise ValueError(f"unknown key {section}.{unknown[0]} in preset; allowed keys of [{section}]: "
                         f"{sorted(allowed)}")


def _num(where, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{where} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"{where} must be finite, got {v!r}")
    return float(v)


def _vec(where, v, n):
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (_num(where, v),) * n
    if not isinstance(v, list) or len(v) != n:
        raise ValueError(f"{where} must be a number or a list of {n} numbers, got {v!r}")
    return tuple(_num(f"{where}[{i}]", x) for i, x in enumerate(v))


def _lam(where, v):
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        if len(v) != 4:
            raise ValueError(f"{where} must be 4 numbers (all stages) or 4 rows of 4, got {len(v)} rows")
        return tuple(_vec(f"{where}[{i}]", r, 4) for i, r in enumerate(v))
    return (_vec(where, v, 4),) * 4


def _dsc_from(where: str, d: dict, base: DSCSpec, funnel: bool) -> DSCSpec:
    allowed = [f.name for f in dataclasses.fields(DSCSpec)]
    if not funnel:
        allowed = [a for a in allowed if a not in ("phi0", "phiinf", "a", "rec_eps", "rec_tau")]
    _check_keys(where, d, allowed)
    kw = {}
    for key, v in d.items():
        if key == "lam":
            kw[key] = _lam(f"{where}.lam", v)
        elif key in ("gamma", "sigma"):
            kw[key] = _vec(f"{where}.{key}", v, 2)
        elif key in ("rec_eps", "rec_tau"):
            kw[key] = _num(f"{where}.{key}", v)
        else:
            kw[key] = _vec(f"{where}.{key}", v, 4)
    return dataclasses.replace(base, **kw)


def from_dict(d: dict, base: Preset | None = None) -> Preset:
    """Build and validate a preset; missing keys are taken from ``base`` (default: ``default``)."""
    base = base or get("default")
    _check_keys("preset", d, ("name", "description", "base") + _SECTIONS)
    if "base" in d:
        base = get(str(d["base"]))
    for s in _SECTIONS:
        if s in d and not isinstance(d[s], dict):
            raise ValueError(f"[{s}] must be a table, got {d[s]!r}")
    sim_d = dict(d.get("sim", {}))
    _check_keys("sim", sim_d, _SIM_KEYS)
    ramp = _num("sim.ramp", sim_d.pop("ramp")) if "ramp" in sim_d else base.ramp
    for key, v in sim_d.items():
        want = type(getattr(base.sim, key))
        if want is bool and not isinstance(v, bool):
            raise ValueError(f"sim.{key} must be true or false, got {v!r}")
        if want is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise ValueError(f"sim.{key} must be an integer, got {v!r}")
        if want is float:
            sim_d[key] = _num(f"sim.{key}", v)
        if want is str and not isinstance(v, str):
            raise ValueError(f"sim.{key} must be a string, got {v!r}")
    sim = dataclasses.replace(base.sim, **sim_d)

    def nt(section, cls, cur):
        sd = d.get(section, {})
        _check_keys(section, sd, cls._fields)
        return cur._replace(**{k: _num(f"{section}.{k}", v) for k, v in sd.items()})

    plant = nt("plant", PlantParams, base.plant)
    pid = nt("pid", PIDParams, base.pid)
    model = nt("model", ModelParams, base.model)
    esn_d = d.get("esn", {})
    _check_keys("esn", esn_d, [f.name for f in dataclasses.fields(ESNSpec)])
    ekw = {}
    for key, v in esn_d.items():
        if key in ("n", "seed"):
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "n" else 0):
                raise ValueError(f"esn.{key} must be an integer >= {1 if key == 'n' else 0}, got {v!r}")
            ekw[key] = v
        elif key == "input_scale":
            ekw[key] = _vec("esn.input_scale", v, 4)
        else:
            ekw[key] = _num(f"esn.{key}", v)
    esn = dataclasses.replace(base.esn, **ekw)
    anfc = _dsc_from("anfc", d.get("anfc", {}), base.anfc, True)
    anc = _dsc_from("anc", d.get("anc", {}), base.anc, False)
    p = Preset(name=str(d.get("name", base.name)), description=str(d.get("description", base.description)),
               sim=sim, plant=plant, anfc=anfc, anc=anc, pid=pid, esn=esn, model=model, ramp=ramp)
    return p.validate()


def from_toml(text: str, source: str = "<string>") -> Preset:
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{source}: not valid TOML: {exc}") from None
    return from_dict(d)


def from_toml_file(path: str) -> Preset:
    return from_toml(io.read_text(path, "preset file"), path)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        if v and all(isinstance(r, (list, tuple)) for r in v) and all(tuple(r) == tuple(v[0]) for r in v):
            return _toml_value(v[0])  # identical rows (e.g. λ for all stages) collapse to one
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, np.generic):
        return _toml_value(v.item())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(p: Preset) -> str:
    d = to_dict(p)
    lines = [f"name = {_toml_value(d['name'])}", f"description = {_toml_value(d['description'])}"]
    for s in _SECTIONS:
        lines.append("")
        lines.append(f"[{s}]")
        for k, v in d[s].items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def save(p: Preset, path: str) -> None:
    """Write atomically (temp file + rename)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(to_toml(p))
    os.replace(tmp, path)
