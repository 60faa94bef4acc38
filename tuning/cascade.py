"""Model-based starting point: a bandwidth cascade derived from the nominal plant model.

The DSC law nests four loops (load angle → load speed → motor angle → motor speed); each
inner loop must be faster than the one it serves. The cascade sets the innermost bandwidth
from the two-inertia resonance of the model, ω_r = √(k·(1/J_l + 1/J_m)), limited by the
sample rate, and spaces the outer ones by fixed ratios:

    ω4 = min(1.234·ω_r, 0.4/h),   ω = ω4·(0.05, 0.15, 0.375, 1)

Funnel widths follow the error each loop hands inwards: a load-angle error φ∞1 at
bandwidth ω2 asks for a speed error ≈ ω2·φ∞1; correcting a speed error φ∞2 at ω3 needs a
shaft torque J_l·ω3·φ∞2, i.e. a deflection J_l·ω3·φ∞2/k; a motor-angle error φ∞3 at ω4
means a motor-speed error ω4·φ∞3:

    φ∞2 = 1.19·ω2·φ∞1,   φ∞3 = 3.33·J_l·ω3·φ∞2/k,   φ∞4 = 0.25·ω4·φ∞3

The constants are calibrated so that the default model (SPEC §1) gives exactly the
working set of SPEC §7: ω = (20, 60, 150, 400), φ∞ = (0.028, 2, 0.2, 20),
k_i = 3·ω_i·φ∞_i (derived gain form; ANC: k_i = ω_i), CTD λ = (15, 120, 1500, 800)
scaled with ω4/400 (λ1, λ2 ∝ s⁻¹; λ3, λ4 ∝ s⁻²), φ0_i = φ∞_i·0.12/0.028 (inner funnels
wide at start-up, like F1). The ``default`` preset now uses constant inner funnels
(φ0_i = 0) to soften the untuned start-up kick; as a *start for tuning* that was worse,
measured: after the same 150 Adam steps the loop left F2 on 13.7 % of the held-out
samples, against none from the widening funnels (docs/tuning.md).
The damping
terms b_m, b_l enter the law as model feed-forward and do not move the bandwidths.
F1 (φ0_1, φ∞1, a_1) stays the user's specification.
"""
from __future__ import annotations

import math

import numpy as np

from anfc_jax.sim import controllers

_OMEGA_R_DEFAULT = math.sqrt(1000.0 * (1 / 0.2 + 1 / 0.01))
C4 = 400.0 / _OMEGA_R_DEFAULT
RATIOS = (0.05, 0.15, 0.375, 1.0)
C_PHI = (2.0 / (60.0 * 0.028), 0.2 * 1000.0 / (0.2 * 150.0 * 2.0), 20.0 / (400.0 * 0.2))
LAM_REF = (15.0, 120.0, 1500.0, 800.0)


def bandwidths(model, h: float) -> np.ndarray:
    omega_r = math.sqrt(model.k * (1.0 / model.J_l + 1.0 / model.J_m))
    w4 = min(C4 * omega_r, 0.4 / h)
    return w4 * np.asarray(RATIOS)


def cascade_params(preset, controller: str):
    """The preset's DSC params with k, λ and the inner funnels replaced by the cascade.

    Returns params for the "derived" gain form (the caller switches ``sim.gain_form``).
    """
    if not controllers.get(controller).dsc:
        raise ValueError(f"the cascade initialisation is defined for the DSC controllers, not {controller!r}")
    base = preset.params(controller)
    mdl = preset.model
    w = bandwidths(mdl, preset.sim.h)
    phiinf = np.zeros(4)
    phiinf[0] = float(np.asarray(preset.spec.phiinf)[0])
    phiinf[1] = C_PHI[0] * w[1] * phiinf[0]
    phiinf[2] = C_PHI[1] * mdl.J_l * w[2] * phiinf[1] / mdl.k
    phiinf[3] = C_PHI[2] * w[3] * phiinf[2]
    phi0 = phiinf * 0.12 / 0.028  # widening inner funnels (see the module docstring)
    phi0[0] = float(np.asarray(preset.spec.phi0)[0])
    a = np.array(base.a, float)
    a[0] = float(np.asarray(preset.spec.a)[0])
    s = w[3] / 400.0
    lam_row = np.array([LAM_REF[0] * s, LAM_REF[1] * s, LAM_REF[2] * s * s, LAM_REF[3] * s * s])
    lam = np.tile(lam_row, (4, 1))
    k = 3.0 * w * phiinf if controllers.get(controller).own_funnel else w.copy()
    return base._replace(k=k, lam=lam, m=np.full(4, 0.5), phi0=phi0, phiinf=phiinf, a=a)
