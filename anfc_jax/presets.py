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

from . import io
from .esn import make_esn
from .params import (DSCParams, FunnelParams, ModelParams, PIDParams, PlantParams, SimConfig,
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
    def dsc_params(self, which: str = "anfc") -> DSCParams:
        s = self.anfc if which == "anfc" else self.anc
        e = self.esn
        esn = make_esn(e.n, e.seed, e.rho, e.input_gain, e.input_scale, e.C, e.leak)
        # ANC has no funnel; it carries the ANFC funnel only so both share one pytree type
        f = self.anfc
        return DSCParams(
            k=np.array(s.k, float), lam=np.array(s.lam, float), m=np.array(s.m, float),
            phi0=np.array(f.phi0, float), phiinf=np.array(f.phiinf, float), a=np.array(f.a, float),
            gamma=np.array(s.gamma, float), sigma=np.array(s.sigma, float),
            rec_eps=float(f.rec_eps), rec_tau=float(f.rec_tau), esn=esn, model=self.model)

    def params(self, controller: str):
        if controller == "pid":
            return self.pid
        if controller in ("anfc", "anc"):
            return self.dsc_params(controller)
        raise ValueError(f"controller must be one of ['anc', 'anfc', 'pid'], got {controller!r}")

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
        validate_dsc(self.dsc_params("anfc"), "anfc")
        validate_dsc(self.dsc_params("anc"), "anc")
        validate_pid(self.pid)
        if not (math.isfinite(self.ramp) and self.ramp >= 0):
            raise ValueError(f"sim.ramp must be >= 0 (0 = raw references), got {self.ramp!r}")
        return self


# ------------------------------------------------------------------------------ built-ins

_PAPER_LAM = ((1.5, 12.0, 15.0, 8.0),) * 4
_PHI_INF = (0.028, 2.0, 0.2, 20.0)
_OMEGA = (20.0, 60.0, 150.0, 400.0)
_WORK_LAM = ((15.0, 120.0, 1500.0, 800.0),) * 4


def _paper() -> Preset:
    return Preset(
        name="paper",
        description="The paper's printed values (Section IV.B); diverges on a faithful 1 kHz simulation",
        sim=SimConfig(gain_form="paper"),
        plant=PlantParams(),
        anfc=DSCSpec(k=(2.0, 4.0, 8.0, 3.0), lam=_PAPER_LAM),
        anc=DSCSpec(k=(2.0, 4.0, 8.0, 3.0), lam=_PAPER_LAM),
        pid=PIDParams(100.0, 2.0, 10.0),
        esn=ESNSpec(),
        model=ModelParams(),
    )


def _default() -> Preset:
    # F1 is the paper's tracking funnel; the inner funnels F2..F4 are constant (φ0 = 0). SPEC §7
    # widened them like F1 (φ0 = 4.3·φ∞), which divides the derived-form gain k/F by ~5 just when
    # the plant breaks away from stiction and crosses the backlash gap: the load is then kicked
    # (max|e1| ≈ 0.095 rad at t ≈ 0.1 s, torque saturated). Constant inner funnels remove that
    # (≈ 0.024 rad, no saturation) and leave the steady state unchanged (docs/derivation.md §8).
    phi0 = (0.12, 0.0, 0.0, 0.0)
    return Preset(
        name="default",
        description="A working set (SPEC §7, constant inner funnels): derived gain form, fast CTDs",
        sim=SimConfig(gain_form="derived"),
        plant=PlantParams(),
        anfc=DSCSpec(k=tuple(3.0 * w * p for w, p in zip(_OMEGA, _PHI_INF)), lam=_WORK_LAM,
                     phi0=phi0, phiinf=_PHI_INF),
        anc=DSCSpec(k=_OMEGA, lam=_WORK_LAM, phi0=phi0, phiinf=_PHI_INF),
        pid=PIDParams(100.0, 2.0, 10.0),
        esn=ESNSpec(),
        model=ModelParams(),
    )


BUILTIN = {"default": _default, "paper": _paper}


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
