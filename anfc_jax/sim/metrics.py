"""Run metrics, accumulated online inside the scan (so batch runs need not store trajectories)."""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class Acc(NamedTuple):
    n: jnp.ndarray  # samples seen
    n_live: jnp.ndarray  # samples before divergence
    n_after: jnp.ndarray  # samples before divergence at t >= transient
    sum_e1sq: jnp.ndarray
    sum_e1sq_after: jnp.ndarray
    sum_abs_e1: jnp.ndarray
    sum_abs_e1_after: jnp.ndarray
    max_abs_e1: jnp.ndarray
    max_abs_e1_after: jnp.ndarray
    viol: jnp.ndarray  # (4,) samples with |e_i| >= F_i
    max_depth: jnp.ndarray  # (4,) max(|e_i| − F_i, 0)
    peak_u: jnp.ndarray  # max |u| applied
    tv_u: jnp.ndarray  # Σ |u_k − u_{k−1}|
    u_prev: jnp.ndarray
    t_div: jnp.ndarray  # first time flagged divergent (inf = never)


def acc_init(dtype) -> Acc:
    z = jnp.zeros((), dtype)
    return Acc(z, z, z, z, z, z, z, z, z, jnp.zeros((4,), dtype), jnp.zeros((4,), dtype), z, z, z,
               jnp.array(jnp.inf, dtype))


def acc_update(a: Acc, t, after, e, viol, depth, u, diverged, h) -> Acc:
    """Add sample t. Once ``diverged``, the e- and u-statistics stop (the frozen plant against a
    moving reference says nothing more) and every later sample counts as a violation."""
    e1 = e[0]
    ae = jnp.abs(e1)
    live = ~diverged
    lf = live.astype(e1.dtype)
    af = after.astype(e1.dtype) * lf
    first = a.n == 0
    return Acc(
        n=a.n + 1,
        n_live=a.n_live + lf,
        n_after=a.n_after + af,
        sum_e1sq=a.sum_e1sq + lf * e1 * e1,
        sum_e1sq_after=a.sum_e1sq_after + af * e1 * e1,
        sum_abs_e1=a.sum_abs_e1 + h * lf * ae,
        sum_abs_e1_after=a.sum_abs_e1_after + h * af * ae,
        max_abs_e1=jnp.maximum(a.max_abs_e1, lf * ae),
        max_abs_e1_after=jnp.maximum(a.max_abs_e1_after, af * ae),
        viol=a.viol + jnp.where(live, viol.astype(e1.dtype), 1.0),
        max_depth=jnp.maximum(a.max_depth, lf * depth),
        peak_u=jnp.maximum(a.peak_u, lf * jnp.abs(u)),
        tv_u=a.tv_u + jnp.where(first | diverged, 0.0, jnp.abs(u - a.u_prev)),
        u_prev=u,
        t_div=jnp.where(diverged & ~jnp.isfinite(a.t_div), t, a.t_div),
    )


def acc_finish(a: Acc, diverged) -> dict:
    """Metric dict (JAX arrays; batch dims are carried through)."""
    n_after = jnp.maximum(a.n_after, 1.0)
    return {
        "max_abs_e1": a.max_abs_e1,
        "max_abs_e1_after": a.max_abs_e1_after,
        "rms_e1": jnp.sqrt(a.sum_e1sq / jnp.maximum(a.n_live, 1.0)),
        "rms_e1_after": jnp.sqrt(a.sum_e1sq_after / n_after),
        "iae_e1": a.sum_abs_e1,
        "iae_e1_after": a.sum_abs_e1_after,
        "violation_fraction": a.viol[..., 0] / a.n,
        "violation_fraction_per_surface": a.viol / a.n[..., None],
        "max_violation_depth": a.max_depth[..., 0],
        "max_violation_depth_per_surface": a.max_depth,
        "peak_abs_u": a.peak_u,
        "tv_u": a.tv_u,
        "diverged": diverged,
        "t_diverged": a.t_div,
    }


def to_python(metrics: dict) -> dict:
    """Metric dict of one run as JSON-ready Python values (inf -> None)."""
    out = {}
    for k, v in metrics.items():
        arr = np.asarray(v)
        if arr.dtype == bool:
            out[k] = bool(arr) if arr.ndim == 0 else arr.tolist()
        else:
            vals = [None if not np.isfinite(x) else float(x) for x in arr.reshape(-1)]
            out[k] = vals[0] if arr.ndim == 0 else vals
    return out
