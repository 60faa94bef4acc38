"""Gauss-Newton on the multiple-shooting problem, exploiting its block-arrow structure.

Each segment's residuals depend on the n_g global parameters g and on its own four state
corrections D_s only, so the Gauss-Newton matrix JᵀWJ is block-arrow: a dense n_g×n_g block, S
blocks of 4×4 on the diagonal and their couplings to g. Eliminating the D_s (the Schur complement)
leaves an n_g×n_g system per step, so a step costs one forward-mode pass with n_g + 4 tangents
through the segments, whatever the number of segments.

Used for (a) the Levenberg-Marquardt polish of the fit (``lm_step``) and (b) the covariance of the
parameters, the reduced (Schur) matrix being the Gauss-Newton Hessian of the profile loss in g.
Weights: IRLS weights of the Huber loss (``model.huber_weights``).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import model


class Normal(NamedTuple):
    """The normal equations JᵀWJ·Δ = −JᵀWr split by blocks (``Hgd`` couples g to each D_s)."""

    Hgg: jnp.ndarray  # (n_g, n_g)
    Hgd: jnp.ndarray  # (S, n_g, 4)
    Hdd: jnp.ndarray  # (S, 4, 4)
    bg: jnp.ndarray  # (n_g,)
    bd: jnp.ndarray  # (S, 4)
    cost: jnp.ndarray  # sum of Huber losses
    wr2: jnp.ndarray  # Σ w·r²
    n_res: Any


def normal_equations(setup, g, D, seg, sc, sp=None, fd_step: float = 1e-6) -> Normal:
    """JᵀWJ and JᵀWr by blocks at (g, D), with W the Huber IRLS weights of the current residuals.

    Columns of D: forward mode (one JVP per state component, all segments at once, since each
    segment depends on its own D_s only). Columns of g: central differences of the same compiled
    residual function, step ``fd_step`` in θ (log parameters) and in offset units (measured on
    ``light`` at the optimum: JᵀWr within 1e-4 of the reverse-mode gradient, where forward differences
    were 1–2 % off in J_m and α, enough to stall the last iterations). Forward mode in g would be exact, but XLA:CPU compiles a
    JVP whose tangent enters through the scalar plant parameters into one fused loop body that runs
    ≈ 30× slower than the primal (measured: 0.15 s against 5 ms for 64 segments of 250 samples,
    9 parameters, and 10 s for the 10 tangents of jacfwd); 2·n_g primal runs cost ≈ 20×.
    """
    res = _residual_fn(setup)
    r = res(g, D, seg, sc, sp)
    S, L, C = r.shape
    cols = []
    for i in range(g.shape[0]):
        e = jnp.zeros_like(g).at[i].set(fd_step)
        cols.append((res(g + e, D, seg, sc, sp) - res(g - e, D, seg, sc, sp)) / (2 * fd_step))
    A = jnp.stack(cols, axis=-1).reshape(S, L * C, -1)
    B = jnp.moveaxis(_jvp_d(setup)(g, D, seg, sc, sp), 0, -1).reshape(S, L * C, 4)
    return _assemble(A, B, r.reshape(S, L * C))


@jax.jit
def _assemble(A, B, r):
    w = model.huber_weights(r)
    Aw, Bw = A * w[..., None], B * w[..., None]
    Hgg = jnp.einsum("sri,srj->ij", A, Aw)
    Hgd = jnp.einsum("sri,srj->sij", Aw, B)
    Hdd = jnp.einsum("sri,srj->sij", B, Bw)
    return Normal(Hgg, Hgd, Hdd, jnp.einsum("sri,sr->i", Aw, r), jnp.einsum("sri,sr->si", Bw, r),
                  jnp.sum(model.huber(r)), jnp.sum(w * r * r), r.size)


_CACHE: dict = {}


def _residual_fn(setup):
    key = ("res", setup)
    if key not in _CACHE:
        _CACHE[key] = jax.jit(lambda g, D, seg, sc, sp: model.residuals(setup, g, D, seg, sc, sp)[0])
    return _CACHE[key]


def jvp_states(fr, D):
    """(4, S, L, C): the residuals' derivative in each state component j of every segment at once
    (segments are independent, so one tangent e_j on all of them gives each its own column)."""
    T = jnp.broadcast_to(jnp.eye(4, dtype=D.dtype)[:, None, :], (4,) + D.shape)
    return jax.vmap(lambda t: jax.jvp(fr, (D,), (t,))[1])(T)


def _jvp_d(setup):
    key = ("jvp_d", setup)
    if key not in _CACHE:
        _CACHE[key] = jax.jit(lambda g, D, seg, sc, sp: jvp_states(
            lambda d: model.residuals(setup, g, d, seg, sc, sp)[0], D))
    return _CACHE[key]


def reduced(ne: Normal, lam=0.0):
    """(H_red, b_red, solve_d): the Schur complement in g of the (damped) system, and a function
    giving the D step from a g step. Damping: Marquardt, λ·diag of each diagonal block."""
    Hgg = ne.Hgg + lam * jnp.diag(jnp.diag(ne.Hgg))
    Hdd = ne.Hdd + lam * jax.vmap(lambda m: jnp.diag(jnp.diag(m)))(ne.Hdd)
    # a segment whose states barely move the residuals (all-zero block) gets a tiny ridge
    eye = jnp.eye(4) * (1e-12 * jnp.maximum(jnp.max(jnp.abs(ne.Hdd)), 1e-300))
    Minv = jnp.linalg.inv(Hdd + eye)
    HgdM = jnp.einsum("sgi,sij->sgj", ne.Hgd, Minv)
    H = Hgg - jnp.einsum("sgj,shj->gh", HgdM, ne.Hgd)
    b = ne.bg - jnp.einsum("sgj,sj->g", HgdM, ne.bd)

    def solve_d(dg):
        return -jnp.einsum("sij,sj->si", Minv, ne.bd + jnp.einsum("sgi,g->si", ne.Hgd, dg))

    return H, b, solve_d


def lm_step(ne: Normal, lam):
    """(Δg, ΔD) of the Levenberg-Marquardt step with damping λ."""
    H, b, solve_d = reduced(ne, lam)
    H = 0.5 * (H + H.T)
    dg = -jnp.linalg.solve(H + 1e-14 * jnp.trace(H) / H.shape[0] * jnp.eye(H.shape[0]), b)
    return dg, solve_d(dg)
