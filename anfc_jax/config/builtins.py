"""The built-in presets: ``paper`` (the printed values) and ``default`` (a working set)."""
from __future__ import annotations

from ..sim.params import ModelParams, PIDParams, PlantParams, SimConfig
from .presets import DSCSpec, ESNSpec, Preset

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
