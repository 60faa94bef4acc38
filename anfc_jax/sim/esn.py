"""Echo state network compensator (SPEC §5, paper Eq. 4).

    Ẋ = C·(−leak·X + tanh(gain·W_in·s(x) + ρ·W·X)),   Φ = X

W is a seeded random N×N matrix normalised to spectral radius 1 (so ρ is the spectral
radius actually used); W_in is uniform in [−1, 1]. s(x) = input_scale ⊙ (x1, x2, x3 − x1, x4):
raw angles of ±9 rad would saturate tanh. X is integrated by explicit Euler at the
control sample (h·C·leak ≪ 1 for the defaults).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .params import ESNParams


def make_esn(n: int = 6, seed: int = 0, rho: float = 0.9, input_gain: float = 1.0,
             input_scale=(0.1, 0.1, 10.0, 0.1), C: float = 50.0, leak: float = 1.0) -> ESNParams:
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"esn.n must be an integer >= 1, got {n!r}")
    rng = np.random.default_rng(seed)
    W = rng.standard_normal((n, n))
    radius = np.max(np.abs(np.linalg.eigvals(W)))
    W_unit = W / radius if radius > 0 else W
    W_in = rng.uniform(-1.0, 1.0, (n, 4))
    return ESNParams(W_unit=W_unit, W_in_unit=W_in, rho=float(rho), input_gain=float(input_gain),
                     input_scale=np.asarray(input_scale, dtype=float), C=float(C), leak=float(leak))


UNROLL_MAX_N = 8  # products with at most this many terms are written out (see matvec; measured
# crossover on XLA:CPU at batch 4096: N = 4, 6 written out 1.6×, 1.3× faster than matmul, N = 8 even,
# N = 16 matmul 1.5× faster)


def matvec(A, v):
    """A @ v for A (n, m), v (m,). For m <= UNROLL_MAX_N the value is a written-out sum of m
    terms: under vmap a tiny batched matrix product is a library call that costs more than
    the arithmetic, whereas the written-out sum fuses with its neighbours (≈ 10 % of the
    forward loop at batch 4096). Derivatives go through ``@``: the transpose of the
    written-out form is a pad per term, far slower in reverse mode."""
    return _matvec_small(A, v) if A.shape[-1] <= UNROLL_MAX_N else A @ v


def dot(a, b):
    """a · b over the last axis (written out for short vectors, as in matvec)."""
    return _dot_small(a, b) if a.shape[-1] <= UNROLL_MAX_N else jnp.sum(a * b, axis=-1)


@jax.custom_jvp
def _matvec_small(A, v):
    out = A[..., :, 0] * v[..., 0, None]
    for j in range(1, A.shape[-1]):
        out = out + A[..., :, j] * v[..., j, None]
    return out


@_matvec_small.defjvp
def _matvec_small_jvp(primals, tangents):
    (A, v), (dA, dv) = primals, tangents
    return _matvec_small(A, v), jnp.matmul(dA, v[..., None])[..., 0] + jnp.matmul(A, dv[..., None])[..., 0]


@jax.custom_jvp
def _dot_small(a, b):
    out = a[..., 0] * b[..., 0]
    for j in range(1, a.shape[-1]):
        out = out + a[..., j] * b[..., j]
    return out


@_dot_small.defjvp
def _dot_small_jvp(primals, tangents):
    (a, b), (da, db) = primals, tangents
    return _dot_small(a, b), jnp.sum(da * b, axis=-1) + jnp.sum(a * db, axis=-1)


def esn_input(x, p: ESNParams):
    s = jnp.stack([x[..., 0], x[..., 1], x[..., 2] - x[..., 0], x[..., 3]], axis=-1)
    return s * p.input_scale


def esn_step(X, x, h, p: ESNParams):
    """One Euler step of the reservoir state X (N,) driven by plant state x (4,)."""
    W = jax.lax.stop_gradient(p.W_unit)
    W_in = jax.lax.stop_gradient(p.W_in_unit)
    pre = p.input_gain * matvec(W_in, esn_input(x, p)) + p.rho * matvec(W, X)
    return X + h * p.C * (-p.leak * X + jnp.tanh(pre))
