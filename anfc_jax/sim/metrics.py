"""Run metrics, accumulated online inside the scan (so batch runs need not store trajectories).

A sample is *live* while the loop has not diverged. Every e- and u-statistic is taken over
live samples only; a statistic with no live sample to stand on (an after-transient figure of
a run that diverged before the transient, any figure of a run that diverged at once) is NaN,
never 0: ``to_python`` turns it into None (null in JSON) and the batch tables into an empty
cell. Funnel violations are the exception: a diverged run counts every sample from its
divergence on as a violation, so its violation fraction stays defined.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class Acc(NamedTuple):
    n: jnp.ndarray  # samples seen
    n_live: jnp.ndarray  # samples before divergence
    n_after: jnp.ndarray  # samples before divergence at t >= transient
    sum_e1sq: jnp.ndarray  # rad²
    sum_e1sq_after: jnp.ndarray  # rad²
    sum_abs_e1: jnp.ndarray  # rad·s
    sum_abs_e1_after: jnp.ndarray  # rad·s
    max_abs_e1: jnp.ndarray  # rad
    max_abs_e1_after: jnp.ndarray  # rad
    viol: jnp.ndarray  # (4,) samples with |e_i| >= F_i
    max_depth: jnp.ndarray  # (4,) max(|e_i| − F_i, 0)
    peak_u: jnp.ndarray  # N·m, max |u| applied
    tv_u: jnp.ndarray  # N·m, Σ |u_k − u_{k−1}|
    u_prev: jnp.ndarray  # N·m
    t_div: jnp.ndarray  # s, first time flagged divergent (inf = never)
    n_du: jnp.ndarray  # live samples with a predecessor (terms of rms_du)
    sum_du_sq: jnp.ndarray  # (N·m)², Σ (u_k − u_{k−1})² over those samples
    n_sat: jnp.ndarray  # live samples with |u| >= u_max (NaN when u_max is not given)


def acc_init(dtype) -> Acc:
    z = jnp.zeros((), dtype)
    return Acc(z, z, z, z, z, z, z, z, z, jnp.zeros((4,), dtype), jnp.zeros((4,), dtype), z, z, z,
               jnp.array(jnp.inf, dtype), z, z, z)


def acc_update(a: Acc, t, after, e, viol, depth, u, diverged, h, u_max=None) -> Acc:
    """Add sample t. Once ``diverged``, the e- and u-statistics stop (the frozen plant against a
    moving reference says nothing more) and every later sample counts as a violation.

    ``u`` is the applied (clipped) torque, so |u| >= ``u_max`` (N·m) marks a saturated sample;
    without ``u_max`` the saturated share is NaN.
    """
    e1 = e[0]
    ae = jnp.abs(e1)
    live = ~diverged
    lf = live.astype(e1.dtype)
    af = after.astype(e1.dtype) * lf
    first = a.n == 0
    du = u - a.u_prev
    df = (~first & live).astype(e1.dtype)
    sat = jnp.nan if u_max is None else lf * (jnp.abs(u) >= u_max).astype(e1.dtype)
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
        tv_u=a.tv_u + jnp.where(first | diverged, 0.0, jnp.abs(du)),
        u_prev=u,
        t_div=jnp.where(diverged & ~jnp.isfinite(a.t_div), t, a.t_div),
        n_du=a.n_du + df,
        sum_du_sq=a.sum_du_sq + df * du * du,
        n_sat=a.n_sat + sat,
    )


def _defined(n, value):
    """``value`` where at least one sample stands behind it, NaN elsewhere."""
    return jnp.where(n > 0, value, jnp.nan)


def acc_finish(a: Acc, diverged) -> dict:
    """Metric dict (JAX arrays; batch dims are carried through). Undefined statistics are NaN."""
    live = lambda v: _defined(a.n_live, v)
    after = lambda v: _defined(a.n_after, v)
    # denominators kept >= 1 so that the discarded branch of the where stays finite (no NaN
    # gradient leaks through it)
    return {
        "max_abs_e1": live(a.max_abs_e1),
        "max_abs_e1_after": after(a.max_abs_e1_after),
        "rms_e1": live(jnp.sqrt(a.sum_e1sq / jnp.maximum(a.n_live, 1.0))),
        "rms_e1_after": after(jnp.sqrt(a.sum_e1sq_after / jnp.maximum(a.n_after, 1.0))),
        "iae_e1": live(a.sum_abs_e1),
        "iae_e1_after": after(a.sum_abs_e1_after),
        "violation_fraction": a.viol[..., 0] / a.n,
        "violation_fraction_per_surface": a.viol / a.n[..., None],
        "max_violation_depth": live(a.max_depth[..., 0]),
        "max_violation_depth_per_surface": _defined(a.n_live[..., None], a.max_depth),
        "peak_abs_u": live(a.peak_u),
        "tv_u": a.tv_u,
        "rms_du": _defined(a.n_du, jnp.sqrt(a.sum_du_sq / jnp.maximum(a.n_du, 1.0))),
        "saturated_share": live(a.n_sat / jnp.maximum(a.n_live, 1.0)),
        "diverged": diverged,
        "t_diverged": a.t_div,
    }


class DemandAcc(NamedTuple):
    """Over-limit statistics (``SimConfig.demand``): samples whose rigid-body demand exceeds u_max."""

    n_over: jnp.ndarray  # samples with u_req(t) > u_max
    t_over_first: jnp.ndarray  # s, first such sample (inf: none)
    t_over_last: jnp.ndarray  # s, last such sample (−inf: none)
    max_during: jnp.ndarray  # rad, max|e1| over the live samples from the first to the latest over-limit sample
    max_since: jnp.ndarray  # rad, max|e1| over the live samples after the latest over-limit sample
    t_viol_last: jnp.ndarray  # s, last sample with |e1| >= F1 or diverged (−inf: none)
    t_last: jnp.ndarray  # s, the latest sample seen


def demand_init(dtype) -> DemandAcc:
    z = jnp.zeros((), dtype)
    inf = jnp.array(jnp.inf, dtype)
    return DemandAcc(z, inf, -inf, z, z, -inf, -inf)


def demand_of(xd_dot, xd_ddot, plant, dist=None):
    """u_req(t) = |(J_m + J_l)·ẍ_d + (b_m + b_l)·ẋ_d − d_l(t) − d_m(t)| + F_c,m + F_c,l (N·m), the rigid-body
    torque the reference asks of the truth plant at t, the draw's disturbance torques included (they add to
    J·θ̈ in the plant, so following x_d takes them away from u). ``dist``: (d_l, d_m) at t
    (``plant.disturbances_at``; the loop passes the first RK4 stage's, which it carries); None: the
    reference's own demand, d = 0 (``experiments.feasibility``'s peak is its maximum: the demand axis scales
    the reference). A draw without disturbances gives the same bits either way (d = 0 exactly)."""
    need = (plant.J_m + plant.J_l) * xd_ddot + (plant.b_m + plant.b_l) * xd_dot
    if dist is not None:
        need = need - (dist[0] + dist[1])
    return jnp.abs(need) + (plant.Fc_m + plant.Fc_l)


def demand_update(d: DemandAcc, t, e1, viol1, over, diverged) -> DemandAcc:
    """Add sample t: ``over`` = its demand exceeds u_max, ``viol1`` = |e1| >= F1 (a diverged sample is a
    violation, and its error is not live, as in ``acc_update``)."""
    ae = (~diverged).astype(e1.dtype) * jnp.abs(e1)
    started = d.n_over > 0
    during = jnp.where(over, jnp.maximum(jnp.maximum(d.max_during, jnp.where(started, d.max_since, 0.0)), ae),
                       d.max_during)
    return DemandAcc(
        n_over=d.n_over + over.astype(e1.dtype),
        t_over_first=jnp.where(over & ~started, t, d.t_over_first),
        t_over_last=jnp.where(over, t, d.t_over_last),
        max_during=during,
        max_since=jnp.where(over, 0.0, jnp.maximum(d.max_since, ae)),
        t_viol_last=jnp.where(viol1 | diverged, t, d.t_viol_last),
        t_last=t,
    )


def demand_finish(d: DemandAcc, h) -> dict:
    """The over-limit metrics (NaN where the run has no over-limit sample):

    - ``demand_share``: share of samples whose demand exceeds u_max;
    - ``t_over_first``, ``t_over_last`` (s): first and last such sample;
    - ``max_abs_e1_over`` (rad): max|e1| from the first to the last over-limit sample;
    - ``max_abs_e1_post`` (rad): max|e1| after the last one (NaN if it is the run's last sample);
    - ``t_reenter_f1`` (s): from the last over-limit sample to the first sample from which |e1| < F1
      holds to the end of the run: 0 if the error is inside F1 from there on, inf if the run ends
      outside F1 (or diverged).
    """
    some = d.n_over > 0
    n = jnp.round((d.t_last + h) / h)
    nan = jnp.nan
    back = jnp.maximum(d.t_viol_last + h - d.t_over_last, 0.0)
    never = d.t_viol_last >= d.t_last
    return {
        "demand_share": d.n_over / jnp.maximum(n, 1.0),
        "t_over_first": jnp.where(some, d.t_over_first, nan),
        "t_over_last": jnp.where(some, d.t_over_last, nan),
        "max_abs_e1_over": jnp.where(some, d.max_during, nan),
        "max_abs_e1_post": jnp.where(some & (d.t_over_last < d.t_last), d.max_since, nan),
        "t_reenter_f1": jnp.where(some, jnp.where(never, jnp.inf, back), nan),
    }


def to_python(metrics: dict) -> dict:
    """Metric dict of one run as JSON-ready Python values (NaN and inf -> None)."""
    out = {}
    for k, v in metrics.items():
        arr = np.asarray(v)
        if arr.dtype == bool:
            out[k] = bool(arr) if arr.ndim == 0 else arr.tolist()
        else:
            vals = [None if not np.isfinite(x) else float(x) for x in arr.reshape(-1)]
            out[k] = vals[0] if arr.ndim == 0 else vals
    return out
