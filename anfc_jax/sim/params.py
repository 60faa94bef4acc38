"""Parameter pytrees (everything tunable) and the frozen static configuration.

Every float a user might tune or batch over lives in a NamedTuple, so ``jax.grad`` and
``jax.vmap`` reach it. Structure that changes the compiled program (sample time, number of
steps, substeps, gain form, reservoir size) lives in the frozen, hashable ``SimConfig``.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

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
    c_s: float = 0.0  # N·m·s/rad, shaft damping: T_s = k·f(Δ) + c_s·(θ̇m − θ̇l)


class ModelParams(NamedTuple):
    """The nominal plant model the DSC law is built on (the controller's belief)."""

    J_m: float = 0.01  # kg·m²
    J_l: float = 0.2  # kg·m²
    b_m: float = 0.8  # N·m·s/rad
    b_l: float = 0.2  # N·m·s/rad
    k: float = 1000.0  # N·m/rad
    c_s: float = 0.0  # N·m·s/rad, shaft damping (0: the paper's model)
    alpha: float = 0.0  # rad, the backlash half-gap the law inverts (derivation §4g; 0: none, the paper's model)
    r: float = 200.0  # 1/rad, the shape of that smooth backlash f(Δ) = Δ − α·tanh(rΔ/2), as in [plant]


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
    aw: float = 1.0  # saturation compensation (docs/derivation.md §4b): 1 = on, 0 = off (the print)
    adapt_gate: float = 0.0  # adaptation only inside (1 − ε)·F_i (§4d): 1 = on, 0 = off (the print)
    brake: float = 0.0  # share of u_max/(J_m + J_l) of the braking curve beyond the funnel (§4f); 0 = off (the print)
    brake_gate: float = 0.0  # no adaptation while the braking curve sets v1 (§4f): 1 = on, 0 = off (the print); ANFC only
    adapt_leak: float = 0.0  # Ŵ_j relaxes with 1/rec_tau where the §4d gate closes (§4f): 1 = on, 0 = off (the print); ANFC and ANC
    inner_floor: float = 0.0  # beyond (1 − ε)·F_i, i = 2..4, at least the linear law c_i·|e_i| (§4f): 1 = on, 0 = off (the print); ANFC only
    brake_ahead: float = 0.0  # s: the braking budget looks this far ahead where the reference comes to rest (§4f); 0 = off; ANFC only
    ff: float = 0.0  # reference feed-forward (§4e): 0 = through the CTDs ("ctd", the print), 1 = exact ("exact")


class PIDParams(NamedTuple):
    """u = kp·e + ki·∫e + kd·ė_f + kv·ẋ_d + ka·ẍ_d, e = x_d − x1, with clamping anti-windup.

    ė_f is ė filtered with time constant tau_d (0 = unfiltered); kv, ka feed the reference
    speed and acceleration forward. kv = ka = tau_d = 0 is the paper's PID.
    """

    kp: float = 100.0  # N·m/rad
    ki: float = 2.0  # N·m/(rad·s)
    kd: float = 10.0  # N·m·s/rad
    kv: float = 0.0  # N·m·s/rad, velocity feed-forward (rigid body: b_m + b_l)
    ka: float = 0.0  # N·m·s²/rad, acceleration feed-forward (rigid body: J_m + J_l)
    tau_d: float = 0.0  # s, derivative filter time constant (0 = off)


class FunnelParams(NamedTuple):
    """F_i(t) = φ0_i·exp(−a_i·t) + φ∞_i (Eq. 11), one per error surface."""

    phi0: np.ndarray  # (4,)
    phiinf: np.ndarray  # (4,)
    a: np.ndarray  # (4,)


GAIN_FORMS = ("paper", "derived")
REF_FF = ("ctd", "exact")  # the DSC law's reference feed-forward (params.ff = 0 or 1)


class PlantStructure(NamedTuple):
    """Which plant terms can be non-zero: static structure, so XLA never sees dead work.

    ``GENERIC`` (everything on) is always correct; ``plant.structure_of(plant)`` narrows it from
    the concrete values of a plant or a stacked batch; dropping a term that is exactly zero in
    every run leaves the results bitwise unchanged (x + 0·y = x, 1·y = y).
    """

    stribeck: bool = True  # some Fs != Fc: the e^(−(ω/ωs)²) hump
    backlash: str = "blend"  # "smooth" (deadzone = 0 everywhere), "hard" (= 1 everywhere) or "blend"
    disturbance: bool = True  # some disturbance coefficient != 0
    shaft_damping: bool = True  # some c_s != 0: the c_s·(θ̇m − θ̇l) term of the shaft torque


GENERIC = PlantStructure()


# The DSC laws' switches that have a static SimConfig flag of the same name: a param of that name that is 0
# in every run leaves their terms out of the program (rollout.narrow; the flags' defaults keep them)
SWITCHES = ("aw", "adapt_gate", "brake", "inner_floor", "brake_ahead")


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
    plant_structure: PlantStructure = GENERIC  # plant terms present (rollout() narrows it from the plant)
    chirp: bool = True  # the reference may have a chirp term (rollout() narrows it from the reference)
    ctd_m: Optional[float] = None  # CTD exponent m known to be this value in every CTD and run (rollout()
    # narrows it from concrete DSC params); None: m is read from the params (traced, differentiable)
    model_damping: bool = True  # the DSC law has the [model] c_s terms (rollout() drops them when every
    # concrete model c_s is 0; traced values keep them, and c_s = 0 then adds an exact 0)
    model_backlash: bool = True  # the DSC law has the [model] backlash terms (§4g; rollout() drops them when
    # every concrete model alpha is 0: the program before the field existed)
    ref_ff: Optional[str] = None  # "ctd" or "exact": the DSC law's reference feed-forward known in every run
    # (rollout() narrows it from concrete params.ff); None: read from params.ff (traced, both terms compiled)
    inner_floor: bool = True  # the DSC law has the inner_floor terms (§4f; rollout() drops them when every
    # concrete params.inner_floor is 0, the tuner when its preset's is: the program before the switch existed)
    brake_ahead: bool = True  # the loop evaluates ẋ_d, ẍ_d at t + params.brake_ahead for the DSC law's braking budget
    # (§4f; rollout() drops it where every concrete params.brake_ahead is 0, the tuner where its preset's is)
    adapt_gate: bool = True  # the DSC laws have the adaptation gate's terms (§4d, with adapt_leak's relaxation:
    # rollout() drops them where every concrete params.adapt_gate is 0, the tuner where its preset's are)
    brake: bool = True  # the ANFC law has the braking curve (§4f, with brake_gate's and brake_ahead's terms;
    # rollout() drops it where every concrete params.brake is 0, the tuner where its preset's is)
    aw: bool = True  # the DSC laws have the saturation compensation (§4b: the χ system and the adaptation drives
    # at ē = e − χ; without it χ stays 0, ē = e; rollout() drops it where every concrete params.aw is 0)
    ctd_grad: str = "stable"  # the CTDs' derivative in δ (reverse and forward mode; values are the same bits):
    # "stable" smooths it over ctd.grad_radius near δ = 0, where the exact slope of |δ|^m makes a CTD at rest
    # multiply a cotangent by ~1e2 per sample (docs/derivation.md §2); "exact": the derivative of the values
    demand: bool = False  # the loop evaluates the rigid-body torque demand of the reference at every sample
    # and adds the over-limit metrics (metrics.demand_*; `anfc compare --demand`)

    @property
    def n_steps(self) -> int:
        return int(round(self.horizon / self.h))

    def replace(self, **kw) -> "SimConfig":
        return dataclasses.replace(self, **kw)
