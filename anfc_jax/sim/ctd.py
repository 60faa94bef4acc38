"""Continuous tracking differentiator (SPEC §2, paper Eq. 14 with the exponent m restored).

    δ = ϑ − x_r
    ϑ̇ = υ − λ1·|δ|^((m+1)/2)·sgn(δ) − λ2·δ
    υ̇ = −λ3·|δ|^m·sgn(δ) − λ4·δ

ϑ ≈ x_r and υ ≈ ẋ_r. The input x_r is held over a control sample and the CTD is integrated
by RK4. State layout: (..., 2) = [ϑ, υ]; λ has shape (..., 4).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .plant import rk4, store

SPOW_EPS = 1e-9  # smoothing radius of |δ|^p·sgn(δ) at the origin (units of δ)


def spow(d, p, eps=SPOW_EPS):
    """|d|^p·sgn(d), written as d·(d² + ε²)^((p−1)/2).

    Equal to the exact power up to a relative 1e-6 for |d| > 1e3·ε; value 0 and slope
    ε^(p−1) (finite) at d = 0, and a finite derivative in p, so jax.grad never sees NaN.
    """
    return d * jnp.power(d * d + eps * eps, 0.5 * (p - 1.0))


SQRT_CHAIN_M = 0.5  # the exponent of every built-in preset: r = q^(−1/8) = rsqrt(√√q)


def spow_pair(d, m, eps=SPOW_EPS):
    """(spow(d, (m+1)/2), spow(d, m)) from one log and one exp.

    With q = d² + ε² and r = q^((m−1)/4): spow(d, (m+1)/2) = d·r and spow(d, m) = d·r².
    Two general powers cost ≈ 4× as much on the CPU (pow is the dearest op in the loop).
    ``m`` given as the Python number 0.5 (static, ``SimConfig.ctd_m``): r = rsqrt(√√q), two
    square roots and a reciprocal one instead of a log and an exp (≈ 2× cheaper in float32,
    ≈ 4× in float64 on XLA:CPU), equal to the general form to a few ulp.
    """
    q = d * d + eps * eps
    if isinstance(m, float) and m == SQRT_CHAIN_M:
        r = jax.lax.rsqrt(jnp.sqrt(jnp.sqrt(q)))
    else:
        r = jnp.exp((0.25 * (m - 1.0)) * jnp.log(q))
    dr = d * r
    return dr, dr * r


def ctd_rhs_pair(s, x_r, lam, m):
    """(ϑ̇, υ̇) for a state given as a pair (ϑ, υ) (component-wise, see plant.dynamics_components)."""
    th, up = s
    delta = th - x_r
    l1, l2, l3, l4 = lam[..., 0], lam[..., 1], lam[..., 2], lam[..., 3]
    p_half, p_m = spow_pair(delta, m)
    return up - l1 * p_half - l2 * delta, -l3 * p_m - l4 * delta


def ctd_rhs(s, x_r, lam, m):
    return jnp.stack(ctd_rhs_pair((s[..., 0], s[..., 1]), x_r, lam, m), axis=-1)


def ctd_step(s, x_r, lam, m, h, substeps=1):
    """Advance CTD state(s) s = [ϑ, υ] over h with x_r held. Each stage's (ϑ̇, υ̇) is stored once
    (``plant.store``): read by the next stage and the RK4 sum, XLA:CPU copied the stage chains into both."""
    rhs = lambda ss, _t: tuple(store(v) for v in ctd_rhs_pair(ss, x_r, lam, m))
    th, up = rk4(rhs, (s[..., 0], s[..., 1]), 0.0,
                 h / substeps, substeps)
    return jnp.stack([th, up], axis=-1)


def ctd_init(x_r0, xdot_r0=0.0):
    """Start at the input (ϑ(0) = x_r(0)) so no fake derivative spike is injected."""
    return jnp.stack([jnp.asarray(x_r0), jnp.broadcast_to(jnp.asarray(xdot_r0), jnp.shape(x_r0))], axis=-1)
