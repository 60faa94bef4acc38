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
import numpy as np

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
    D, seg, S = padded(setup, D, seg)
    res, plant = _program(setup, "res"), _plant_fn(setup.space)
    r = res(*plant(g, sc.offset), D, seg, sc, sp)
    _, L, C = r.shape
    cols = []
    for i in range(g.shape[0]):
        e = jnp.zeros_like(g).at[i].set(fd_step)
        cols.append((res(*plant(g + e, sc.offset), D, seg, sc, sp) - res(*plant(g - e, sc.offset), D, seg, sc, sp))
                    / (2 * fd_step))
    A = _unpad(jnp.stack(cols, axis=-1), S).reshape(S, L * C, -1)
    jvp = _program(setup, "jvp")(*plant(g, sc.offset), D, seg, sc, sp)
    B = jnp.moveaxis(_unpad(jvp, S, axis=1), 0, -1).reshape(S, L * C, 4)
    return _assemble(A, B, _unpad(r, S).reshape(S, L * C))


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


def program_key(setup) -> "model.Setup":
    """What the compiled residual programs depend on: the time step, substeps, plant structure and
    speed estimator. Not the numbers of the parameter space (start values, the preset's fixed
    fields, the backlash and friction shapes), which enter through the traced plant, nor the
    segment count to pad to: fits of the same structure and segment shapes share one program."""
    return setup._replace(space=None, n_seg=None)


def _program(setup, kind: str):
    """The jitted residuals ("res", (S, L, C)) or their state JVP ("jvp", (4, S, L, C)) of a given
    plant and encoder offset: f(pl, off, D, seg, sc, sp)."""
    key = (kind, program_key(setup))
    if key not in _CACHE:
        st = key[1]
        if kind == "res":
            f = lambda pl, off, D, seg, sc, sp: model.residuals_of(st, pl, off, D, seg, sc, sp)[0]
        else:
            f = lambda pl, off, D, seg, sc, sp: jvp_states(
                lambda d: model.residuals_of(st, pl, off, d, seg, sc, sp)[0], D)
        _CACHE[key] = jax.jit(f)
    return _CACHE[key]


def as_plant(pl):
    """Every field of a PlantParams as a float64 array (so a given plant and one of θ hit one program)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.float64), pl)


def _plant_fn(space):
    """(plant of θ, offset in rad) of the global vector g: a small program per space."""
    key = ("plant", space)
    if key not in _CACHE:
        _CACHE[key] = jax.jit(lambda g, unit: (as_plant(space.plant(g[:-1])),
                                               jnp.asarray(g[-1] * unit, dtype=jnp.float64)))
    return _CACHE[key]


def padded(setup, D, seg):
    """(D, seg, S): a set of S < ``setup.n_seg`` segments padded to n_seg (copies of its first
    segment, whose results ``_unpad`` drops), so that the held-out segments run the training
    segments' program; segments are independent, so the first S results are those of the set."""
    S = int(D.shape[0])
    n = getattr(setup, "n_seg", None)
    if n is None or S >= n:
        return D, seg, S
    pad = lambda a: np.concatenate([np.asarray(a), np.repeat(np.asarray(a)[:1], n - S, axis=0)])
    D = jnp.concatenate([jnp.asarray(D), jnp.broadcast_to(jnp.asarray(D)[:1], (n - S,) + tuple(D.shape[1:]))])
    return D, jax.tree_util.tree_map(pad, seg), S


def _unpad(a, S: int, axis: int = 0):
    return a if a.shape[axis] == S else jax.lax.slice_in_dim(a, 0, S, axis=axis)


def residuals_pl(setup, pl, off, D, seg, sc, sp=None):
    """(S, L, C) residuals of plant ``pl`` with encoder offset ``off`` (rad)."""
    Dp, segp, S = padded(setup, D, seg)
    return _unpad(_program(setup, "res")(pl, off, Dp, segp, sc, sp), S)


def jvp_pl(setup, pl, off, D, seg, sc, sp=None):
    """(4, S, L, C): ``jvp_states`` of ``residuals_pl``."""
    Dp, segp, S = padded(setup, D, seg)
    return _unpad(_program(setup, "jvp")(pl, off, Dp, segp, sc, sp), S, axis=1)


def _residual_fn(setup):
    """f(g, D, seg, sc, sp): the residuals (S, L, C) at the global vector g."""
    return lambda g, D, seg, sc, sp=None: residuals_pl(setup, *_plant_fn(setup.space)(g, sc.offset), D, seg, sc, sp)


def jvp_states(fr, D):
    """(4, S, L, C): the residuals' derivative in each state component j of every segment at once
    (segments are independent, so one tangent e_j on all of them gives each its own column)."""
    T = jnp.broadcast_to(jnp.eye(4, dtype=D.dtype)[:, None, :], (4,) + D.shape)
    return jax.vmap(lambda t: jax.jvp(fr, (D,), (t,))[1])(T)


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
