"""Parameter pytrees (everything tunable) and the frozen static configuration.

Every float a user might tune or batch over lives in a NamedTuple, so ``jax.grad`` and
``jax.vmap`` reach it. Structure that changes the compiled program (sample time, number of
steps, substeps, gain form, reservoir size) lives in the frozen, hashable ``SimConfig``.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from .sensor import SensorConfig


class PlantParams(NamedTuple):
    """Two-inertia servo with backlash, friction, disturbances and a torque limit (SPEC §1)."""

    J_m: float = 0.01  # kg·m², motor inertia
    J_l: float = 0.2  # kg·m², load inertia
    b_m: float = 0.8  # N·m·s/rad, motor-side viscous friction (effective drive damping)
    b_l: float = 0.2  # N·m·s/rad, load-side viscous friction
    k: float = 1000.0  # N·m/rad, shaft stiffness
    alpha: float = 0.01  # rad, backlash half-width
    r: float = 200.0  # 1/rad, backlash smoothness (r <= 2/alpha)
    deadzone: float = 0.0  # 0 = smooth backlash Eq. (2), 1 = hard dead zone (blend in between)
    Fc_m: float = 0.2  # N·m, motor Coulomb friction
    Fc_l: float = 0.5  # N·m, load Coulomb friction
    Fs_m: float = 0.2  # N·m, motor static (Stribeck) friction; = Fc_m disables Stribeck
    Fs_l: float = 0.5  # N·m, load static (Stribeck) friction; = Fc_l disables Stribeck
    omega_s: float = 0.1  # rad/s, Stribeck velocity
    omega_c: float = 0.01  # rad/s, Coulomb smoothing velocity (tanh(ω/ω_c))
    u_max: float = 30.0  # N·m, torque limit
    # disturbance torques d(t) = const + amp·sin(2π·freq·t) + step·[t >= t_step]
    dl_const: float = 0.0  # N·m
    dl_amp: float = 0.0  # N·m
    dl_freq: float = 0.0  # Hz
    dl_step: float = 0.0  # N·m
    dl_t_step: float = 0.0  # s
    dm_const: float = 0.0  # N·m
    dm_amp: float = 0.0  # N·m
    dm_freq: float = 0.0  # Hz
    dm_step: float = 0.0  # N·m
    dm_t_step: float = 0.0  # s


class ModelParams(NamedTuple):
    """The nominal plant model the DSC law is built on (the controller's belief)."""

    J_m: float = 0.01  # kg·m²
    J_l: float = 0.2  # kg·m²
    b_m: float = 0.8  # N·m·s/rad
    b_l: float = 0.2  # N·m·s/rad
    k: float = 1000.0  # N·m/rad


class ESNParams(NamedTuple):
    """Echo state network Ẋ = C·(−leak·X + tanh(W_in·s(x) + W·X)), Φ = X (Eq. 4)."""

    W_unit: np.ndarray  # (N, N) reservoir weights scaled to spectral radius 1 (fixed)
    W_in_unit: np.ndarray  # (N, 4) input weights, uniform in [-1, 1] (fixed)
    rho: float  # spectral radius of W (< 1)
    input_gain: float  # multiplies W_in
    input_scale: np.ndarray  # (4,) scales (x1, x2, x3 - x1, x4) before W_in
    C: float  # 1/s, time-scale
    leak: float  # leak rate a


class DSCParams(NamedTuple):
    """ANFC (funnel on) and ANC (funnel off) parameters; arrays are per stage i = 1..4."""

    k: np.ndarray  # (4,) gains k_i
    lam: np.ndarray  # (4, 4) CTD λ_{1..4} for each stage (row i = stage i)
    m: np.ndarray  # (4,) CTD exponent m_i in (0, 1)
    phi0: np.ndarray  # (4,) funnel φ0_i (units of e_i)
    phiinf: np.ndarray  # (4,) funnel φ∞_i (units of e_i)
    a: np.ndarray  # (4,) 1/s, funnel decay a_i
    gamma: np.ndarray  # (2,) adaptation gains Γ1, Γ2
    sigma: np.ndarray  # (2,) σ-modification σ1, σ2
    rec_eps: float  # funnel recovery margin ε (widen-and-relax)
    rec_tau: float  # s, funnel recovery relaxation time τ
    esn: ESNParams
    model: ModelParams


class PIDParams(NamedTuple):
    """u = kp·e + ki·∫e + kd·ė, e = x_d − x1, with clamping anti-windup."""

    kp: float = 100.0  # N·m/rad
    ki: float = 2.0  # N·m/(rad·s)
    kd: float = 10.0  # N·m·s/rad


class FunnelParams(NamedTuple):
    """F_i(t) = φ0_i·exp(−a_i·t) + φ∞_i (Eq. 11), one per error surface."""

    phi0: np.ndarray  # (4,)
    phiinf: np.ndarray  # (4,)
    a: np.ndarray  # (4,)


GAIN_FORMS = ("paper", "derived")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static structure of a run: changing any field recompiles."""

    h: float = 1e-3  # s, control sample time
    substeps: int = 2  # RK4 substeps of the plant per control sample
    ctd_substeps: int = 1  # RK4 substeps of the CTDs per control sample
    horizon: float = 20.0  # s
    transient: float = 2.0  # s, metrics "after transient" start here
    gain_form: str = "derived"  # "paper": w = -k·ξ·z ; "derived": w = -k·z
    recovery: bool = True  # widen-and-relax funnel recovery (SPEC §3); False = capped ξ only
    div_bound: float = 1e3  # |state| above this (rad, rad/s) counts as divergence
    div_error: float = 1.0  # rad, |e1| above this counts as divergence (the loop lost the reference)
    record: bool = True  # return the per-step trajectory (False: metrics only)
    remat: bool = False  # jax.checkpoint the scan body (reverse mode stores only the carry per step)
    unroll: int = 1  # lax.scan unroll factor
    sensor: SensorConfig = SensorConfig()  # measurement/actuation structure (default: ideal, no extra work)

    @property
    def n_steps(self) -> int:
        return int(round(self.horizon / self.h))

    def replace(self, **kw) -> "SimConfig":
        return dataclasses.replace(self, **kw)


# ----------------------------------------------------------------------------- validation

def _finite(name: str, value) -> None:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _positive(name: str, value) -> None:
    _finite(name, value)
    arr = np.asarray(value, dtype=float)
    if np.any(arr <= 0):
        raise ValueError(f"{name} must be > 0, got {_fmt(value)}")


def _nonneg(name: str, value) -> None:
    _finite(name, value)
    if np.any(np.asarray(value, dtype=float) < 0):
        raise ValueError(f"{name} must be >= 0, got {_fmt(value)}")


def _fmt(value) -> str:
    arr = np.asarray(value)
    return repr(float(arr)) if arr.ndim == 0 else str(arr.tolist())


def validate_plant(p: PlantParams, where: str = "plant") -> None:
    for f in p._fields:
        _finite(f"{where}.{f}", getattr(p, f))
    for f in ("J_m", "J_l", "k", "u_max", "omega_c", "omega_s"):
        _positive(f"{where}.{f}", getattr(p, f))
    for f in ("b_m", "b_l", "alpha", "r", "Fc_m", "Fc_l", "Fs_m", "Fs_l"):
        _nonneg(f"{where}.{f}", getattr(p, f))
    if not 0.0 <= p.deadzone <= 1.0:
        raise ValueError(f"{where}.deadzone must be in [0, 1], got {p.deadzone!r}")
    if p.alpha > 0 and p.r > 2.0 / p.alpha * (1 + 1e-12):
        raise ValueError(
            f"{where}.r must be <= 2/alpha = {2.0 / p.alpha:g} (negative stiffness inside the "
            f"backlash gap otherwise), got {p.r!r}")


def validate_model(p: ModelParams, where: str) -> None:
    for f in p._fields:
        _positive(f"{where}.{f}", getattr(p, f))


def validate_esn(p: ESNParams, where: str = "esn") -> None:
    _finite(f"{where}.W_unit", p.W_unit)
    _finite(f"{where}.W_in_unit", p.W_in_unit)
    _finite(f"{where}.input_scale", p.input_scale)
    _finite(f"{where}.input_gain", p.input_gain)
    if not 0.0 <= float(p.rho) < 1.0:
        raise ValueError(f"{where}.rho must be in [0, 1) for the echo-state property, got {p.rho!r}")
    _positive(f"{where}.C", p.C)
    _positive(f"{where}.leak", p.leak)


def validate_dsc(p: DSCParams, where: str) -> None:
    _positive(f"{where}.k", p.k)
    _positive(f"{where}.lam", p.lam)
    _finite(f"{where}.m", p.m)
    m = np.asarray(p.m, dtype=float)
    if np.any((m <= 0) | (m >= 1)):
        raise ValueError(f"{where}.m must be in (0, 1), got {_fmt(p.m)}")
    _nonneg(f"{where}.phi0", p.phi0)
    _positive(f"{where}.phiinf", p.phiinf)
    _nonneg(f"{where}.a", p.a)
    _nonneg(f"{where}.gamma", p.gamma)
    _nonneg(f"{where}.sigma", p.sigma)
    if not 0.0 < float(p.rec_eps) < 1.0:
        raise ValueError(f"{where}.rec_eps must be in (0, 1), got {p.rec_eps!r}")
    _positive(f"{where}.rec_tau", p.rec_tau)
    for name, n in (("k", (4,)), ("lam", (4, 4)), ("m", (4,)), ("phi0", (4,)), ("phiinf", (4,)),
                    ("a", (4,)), ("gamma", (2,)), ("sigma", (2,))):
        if np.shape(getattr(p, name)) != n:
            raise ValueError(f"{where}.{name} must have shape {n}, got {np.shape(getattr(p, name))}")
    validate_esn(p.esn, f"{where}.esn")
    validate_model(p.model, f"{where}.model")


def validate_pid(p: PIDParams, where: str = "pid") -> None:
    for f in p._fields:
        _nonneg(f"{where}.{f}", getattr(p, f))


def validate_sim(c: SimConfig, where: str = "sim") -> None:
    for f in ("h", "horizon", "div_bound", "div_error"):
        v = getattr(c, f)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{where}.{f} must be a finite number > 0, got {v!r}")
    for f in ("substeps", "ctd_substeps"):
        v = getattr(c, f)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"{where}.{f} must be an integer >= 1, got {v!r}")
    if not (isinstance(c.transient, (int, float)) and 0 <= c.transient < c.horizon):
        raise ValueError(f"{where}.transient must be in [0, horizon={c.horizon}), got {c.transient!r}")
    if c.gain_form not in GAIN_FORMS:
        raise ValueError(f"{where}.gain_form must be one of {GAIN_FORMS}, got {c.gain_form!r}")
    if c.n_steps < 1:
        raise ValueError(f"{where}.horizon must be at least one sample h={c.h}, got {c.horizon!r}")
