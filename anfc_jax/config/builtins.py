"""The built-in presets: ``paper`` (the printed values) and ``default`` (a working set with matched
baselines: ANC = ANFC without the funnel, PID with rigid-body feed-forward)."""
from __future__ import annotations

import dataclasses
from decimal import Decimal

from ..sim.params import GAIN_FORMS, ModelParams, PIDParams, PlantParams, SimConfig
from .spec import DSCSpec, ESNSpec, Preset, SensorSpec

_PAPER_LAM = ((1.5, 12.0, 15.0, 8.0),) * 4
_PHI_INF = (0.028, 2.0, 0.2, 20.0)
_OMEGA = (20.0, 60.0, 150.0, 400.0)
_WORK_LAM = ((15.0, 120.0, 1500.0, 800.0),) * 4


def matched_anc(anfc: DSCSpec, gain_form: str) -> DSCSpec:
    """ANC with ANFC's small-signal behaviour at t → ∞ (docs/derivation.md §4c).

    Near e_i = 0 and with F_i → φ∞_i, ANFC's surface law is v_i = −(k_i/φ∞_i)·e_i ("derived",
    exact inside a constant funnel) or −(k_i/φ∞_i²)·e_i ("paper"), so ANC gets k_i/φ∞_i or
    k_i/φ∞_i². ANFC's adaptation drive ξ(1+|z|)z ≈ e/F², so Ŵ̇_j = (Γ_j/φ∞²)·[e·Φ − σ_j·φ∞²·Ŵ_j]
    with φ∞ of surface 2j: ANC gets Γ_j/φ∞² and σ_j·φ∞² (same drive and same leak rate Γσ).
    CTDs, m and the funnel fields are ANFC's: ANC has no funnel, but its adaptation gate (adapt_gate, its own
    field) acts on ANFC's funnel regions, and it leaks with ANFC's adapt_leak and rec_tau where that gate closes
    (§4f); brake and brake_gate act on the funnel law only.
    """
    if gain_form not in GAIN_FORMS:
        raise ValueError(f"sim.gain_form must be one of {GAIN_FORMS}, got {gain_form!r}")
    power = 2 if gain_form == "paper" else 1
    phi = anfc.phiinf
    k = tuple(float(ki) / float(p) ** power for ki, p in zip(anfc.k, phi))
    f2 = (float(phi[1]) ** 2, float(phi[3]) ** 2)
    gamma = tuple(float(g) / f for g, f in zip(anfc.gamma, f2))
    sigma = tuple(float(s) * f for s, f in zip(anfc.sigma, f2))
    return dataclasses.replace(anfc, k=k, gamma=gamma, sigma=sigma)


def rigid_feedforward(pid: PIDParams, model: ModelParams) -> PIDParams:
    """PID with the rigid-body feed-forward kv = b_m + b_l, ka = J_m + J_l of the nominal model.

    Below the anti-resonance the two-inertia plant moves as one body, (J_m + J_l)·ẍ + (b_m + b_l)·ẋ
    = u − friction, so this feed-forward makes the reference motion and leaves the PID only the
    friction, backlash and model error; the DSC laws get the same model (docs/derivation.md §4c).
    """
    return pid._replace(kv=_as_written_sum(model.b_m, model.b_l), ka=_as_written_sum(model.J_m, model.J_l))


def _as_written_sum(*xs) -> float:
    """The sum of numbers as written (their shortest decimal forms), rounded once to a float:
    0.01 + 0.2 gives 0.21, where float addition gives 0.21000000000000002 (which a preset file
    would then show); within half an ulp of the float sum."""
    return float(sum(Decimal(repr(float(x))) for x in xs))


def _paper() -> Preset:
    return Preset(
        name="paper",
        description="The paper's printed values (Section IV.B); diverges on a faithful 1 kHz simulation",
        sim=SimConfig(gain_form="paper"),
        plant=PlantParams(),
        # the print has no saturation handling (aw = 0)
        anfc=DSCSpec(k=(2.0, 4.0, 8.0, 3.0), lam=_PAPER_LAM, aw=0.0),
        anc=DSCSpec(k=(2.0, 4.0, 8.0, 3.0), lam=_PAPER_LAM, aw=0.0),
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
    # at the limits (docs/derivation.md §4d–4f, issue 19): the exact reference feed-forward, adaptation only
    # inside (1 − ε)·F_i, and beyond F1 the braking curve, which brakes on half of u_max less the reference's own demand; since the
    # realistic-sensor tail (§4f) no adaptation while the curve acts, and the weights forget
    # with τ = rec_tau where the adaptation gate is closed; beyond (1 − ε)·F_i of surfaces 2-4 at least the
    # linear law at the nominal gain (inner_floor, §4f: it needs the adaptation gate)
    anfc = DSCSpec(k=tuple(3.0 * w * p for w, p in zip(_OMEGA, _PHI_INF)), lam=_WORK_LAM, phi0=phi0,
                   phiinf=_PHI_INF, ref_ff="exact", adapt_gate=1.0, brake=0.5,
                   brake_gate=1.0, adapt_leak=1.0, inner_floor=1.0, brake_ahead=0.15)
    model = ModelParams()  # [model] alpha = 0: no model backlash (an opt-in switch, derivation §4g)
    return Preset(
        name="default",
        description="A working set (SPEC §7, constant inner funnels): derived gain form, fast CTDs",
        sim=SimConfig(gain_form="derived"),
        plant=PlantParams(),
        anfc=anfc,
        anc=matched_anc(anfc, "derived"),  # "the same design without the funnel" (derivation §4c)
        pid=rigid_feedforward(PIDParams(100.0, 2.0, 10.0), model),
        esn=ESNSpec(),
        model=model,
    )


# Gains found for the realistic sensor (benchmarks/realistic_search.py, docs/sensors.md): stage
# bandwidths ω = (16, 10, 135, 85) (k_i = 3·ω_i·φ∞_i) and stage 2's CTD 1.1× faster. With the
# default gains the backward-difference or 1 ms-filtered speeds make ANFC chatter between the
# torque limits (TV(u) ≈ 2e5 N·m over 20 s against ≈ 300 with exact states).
_REAL_OMEGA = (16.0, 10.0, 135.0, 85.0)
_REAL_LAM = ((15.0, 120.0, 1500.0, 800.0), (16.5, 132.0, 1815.0, 968.0), (15.0, 120.0, 1500.0, 800.0),
             (15.0, 120.0, 1500.0, 800.0))


def _realistic() -> Preset:
    base = _default()
    anfc = dataclasses.replace(base.anfc, k=tuple(3.0 * w * p for w, p in zip(_REAL_OMEGA, _PHI_INF)),
                               lam=_REAL_LAM)
    return base.replace(
        name="realistic",
        description="default with the sensors of a real servo: 64000-count encoders on both shafts, "
                    "alpha-beta speed observers (320 rad/s), one sample of computation delay; gains retuned",
        anfc=anfc, anc=matched_anc(anfc, "derived"),
        sensor=SensorSpec(encoder_counts_load=64000, encoder_counts_motor=64000, speed="observer",
                          observer_bw=320.0, delay=1))


# Three servos unlike the paper's (the tuning issue's test servos). Each is a user's preset as a
# new user writes it: `[plant]` and `[model]` (model = plant), a torque limit sized for it, exact
# sensors, and the controller tables of `default` (gains a tool must not rely on: the model-based
# starts of anfc-tune are what make them work). Resonance ω_r = √(k(1/J_l + 1/J_m)), anti-resonance
# ω_a = √(k/J_l). Each shaft has a small damping c_s = 2ζ·√(k·J_m·J_l/(J_m + J_l)) with ζ ≈ 0.02
# of its shaft mode (rounded to two digits), in [plant] and [model]. Substeps: RK4 driven at the
# resonance (friction off) stays within 1e-3 of each state's peak (benchmarks/servo_accuracy.py, docs/servos.md):
#   light: 13× less total inertia, 3× stiffer shaft: ω_r ≈ 1789 rad/s (285 Hz), ω_a ≈ 447 rad/s (71 Hz)
#   heavy: J_l/J_m = 100: ω_r ≈ 1005 rad/s (160 Hz), ω_a = 100 rad/s (15.9 Hz)
#   soft:  a soft shaft on a heavy motor: ω_r ≈ 110 rad/s (17.4 Hz), ω_a ≈ 63 rad/s (10.1 Hz)
_SERVOS = {
    "light": ("a light, stiff servo: 13x less inertia than the paper's, 3x stiffer shaft, 4 N.m limit",
              dict(J_m=1e-3, J_l=1.5e-2, b_m=0.05, b_l=0.01, k=3000.0, c_s=0.067, alpha=0.005, r=400.0, Fc_m=0.02,
                   Fc_l=0.04, Fs_m=0.02, Fs_l=0.04, u_max=4.0), 4),
    "heavy": ("a heavy load on a small motor: J_l/J_m = 100, anti-resonance 16 Hz, 40 N.m limit",
              dict(J_m=4e-3, J_l=0.4, b_m=0.3, b_l=0.5, k=4000.0, c_s=0.16, alpha=0.01, r=200.0, Fc_m=0.1,
                   Fc_l=1.0, Fs_m=0.1, Fs_l=1.0, u_max=40.0), 4),
    "soft": ("a soft shaft on a heavy motor: anti-resonance 10 Hz, resonance 17 Hz, 20 N.m limit",
             dict(J_m=0.05, J_l=0.1, b_m=0.5, b_l=0.1, k=400.0, c_s=0.15, alpha=0.02, r=100.0, Fc_m=0.3,
                  Fc_l=0.3, Fs_m=0.3, Fs_l=0.3, u_max=20.0), 2),
}


def _servo(name: str):
    desc, plant, substeps = _SERVOS[name]

    def build() -> Preset:
        base = _default()
        pl = PlantParams(**plant)
        # model = plant, but without the model's backlash (alpha = 0, an opt-in switch: derivation §4g); its r is
        # the plant's, the shape to use where a user sets [model] alpha
        model = ModelParams(**{f: plant[f] for f in ModelParams._fields if f != "alpha"})
        return base.replace(name=name, description=desc, plant=pl, model=model,
                            sim=base.sim.replace(substeps=substeps))
    return build


BUILTIN = {"default": _default, "paper": _paper, "realistic": _realistic,
           **{name: _servo(name) for name in _SERVOS}}
