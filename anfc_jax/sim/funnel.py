"""Funnel boundaries and the error transform (SPEC §3, paper Eq. 11 and 13).

    F_i(t) = φ0_i·e^(−a_i t) + φ∞_i,    ξ_i = 1/(F_i − |e_i|),    z_i = e_i·ξ_i

Behaviour at and beyond the boundary ("widen and relax"): the controller uses F_i + β_i,
β_i >= 0 per surface, updated at every sample *before* the transform as

    β_i ← max(β_i·e^(−h/τ), |e_i|/(1 − ε) − F_i, 0)

so |e_i| <= (1 − ε)(F_i + β_i) always and ξ_i <= 1/(ε(F_i + β_i)) stays bounded; once the
error is back inside, β relaxes with time constant τ and the nominal funnel returns.
Violations are always counted against the nominal F_i. With recovery off, |e| is only
capped at (1 − ε)F inside the transform (the naive form, which diverges after an exit).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .plant import store


class FunnelEval(NamedTuple):
    F: jnp.ndarray  # nominal boundary F_i(t)
    Fdot: jnp.ndarray  # dF_i/dt


def boundary(t, phi0, phiinf, a) -> FunnelEval:
    decay = phi0 * jnp.exp(-a * t)
    return FunnelEval(decay + phiinf, -a * decay)


def widen(beta, e, F, eps, decay):
    """New widening β (see module docstring). decay = e^(−h/τ). Stored once per sample (``plant.store``):
    F + β enters both transforms, the gain and the carry, and XLA:CPU copied β's chain (the surface e_i
    and all it depends on) into ≈ 15 fusions. Not bitwise neutral everywhere: the copies differed in how
    LLVM contracted |e|/(1 − ε) − F (an FMA in some), and the one stored value now agrees with some of
    them: the default law's batched runs keep their bits, the printed law's move by ≤ 4.4e-11 (absolute, any
    recorded quantity) over 3 s and
    the single runs of `anfc reproduce` by an ulp (benchmarks/README.md, issue 17)."""
    return store(jnp.maximum(jnp.maximum(beta * decay, jnp.abs(e) / (1.0 - eps) - F), 0.0))


def transform(e, F_eff, eps):
    """(z, ξ) with |e| capped at (1 − ε)·F_eff so ξ <= 1/(ε·F_eff)."""
    abs_e = jnp.minimum(jnp.abs(e), (1.0 - eps) * F_eff)
    xi = 1.0 / (F_eff - abs_e)
    return e * xi, xi


def violation(e, F):
    """(flag, depth): |e| >= F, and max(|e| − F, 0) in the units of e."""
    over = jnp.abs(e) - F
    return over >= 0.0, jnp.maximum(over, 0.0)
