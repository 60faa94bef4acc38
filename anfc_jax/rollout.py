"""The closed loop as one ``jax.lax.scan`` over control samples.

Per sample t_k = k·h: reference and its exact derivative, controller step (law, CTDs, ESN,
adaptive weights), torque limit, plant RK4 over [t_k, t_k+1] under zero-order hold,
divergence check, online metrics. The function is pure in (params, plant, ref, spec, x0),
so it can be jit-compiled, vmapped over any of them and differentiated.

Divergence: when the plant state leaves |x_j| < cfg.div_bound, the tracking error leaves
|e1| < cfg.div_error (the loop has lost the reference) or anything becomes non-finite, the
whole loop state is frozen at its last good value and ``diverged`` is set; every returned
number stays finite.
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import funnel, metrics, plant as plant_mod, references
from .controllers import Controller, Measurement, dsc_initial_errors, get_controller
from .params import FunnelParams, PlantParams, SimConfig


class Record(NamedTuple):
    """Per-sample trajectory, leading axis T (after any batch axes)."""

    t: Any  # (T,) s
    x: Any  # (T, 4) plant state at t_k
    x_d: Any  # (T,) reference
    xd_dot: Any  # (T,) reference derivative
    u: Any  # (T,) torque applied over [t_k, t_k+1) (after the limit)
    u_cmd: Any  # (T,) torque commanded (before the limit)
    e: Any  # (T, 4) error surfaces
    F: Any  # (T, 4) nominal funnel (the spec funnel) at t_k
    viol: Any  # (T, 4) |e_i| >= F_i
    wnorm: Any  # (T, 2) ‖Ŵ1‖, ‖Ŵ2‖
    diverged: Any  # (T,) flagged divergent at or before t_k


class Result(NamedTuple):
    record: Optional[Record]
    metrics: dict
    diverged: Any
    x_final: Any


def _finite_tree(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(l)) for l in leaves])


def _scan_rollout(controller: Controller, cfg: SimConfig, params, plant: PlantParams, ref,
                  spec: FunnelParams, x0):
    dtype = jnp.result_type(x0)
    h = cfg.h
    n = cfg.n_steps
    t0 = jnp.zeros((), dtype)
    xd0, xdd0 = references.value_and_derivative(ref, t0)
    cstate0 = controller.init(params, Measurement(t0, x0, xd0, xdd0, plant.u_max), cfg)
    carry0 = (x0, cstate0, metrics.acc_init(dtype), jnp.zeros((), bool))

    def body(carry, k):
        x, cs, acc, div = carry
        t = k.astype(dtype) * h
        xd, xd_dot = references.value_and_derivative(ref, t)
        meas = Measurement(t, x, xd, xd_dot, plant.u_max)
        cs_new, u_cmd, info = controller.step(params, cs, meas, cfg)
        u = plant_mod.saturate(u_cmd, plant)
        x_new = plant_mod.step(x, u, t, h, cfg.substeps, plant)
        ok = (_finite_tree((x_new, cs_new, u_cmd)) & jnp.all(jnp.abs(x_new) < cfg.div_bound)
              & (jnp.abs(x[0] - xd) < cfg.div_error))
        div_new = div | ~ok
        x_next = jnp.where(div_new, x, x_new)
        cs_next = jax.tree_util.tree_map(lambda a, b: jnp.where(div_new, a, b), cs, cs_new)
        # a frozen (diverged) loop reports its last good values, never NaN or inf
        e = jnp.where(jnp.isfinite(info.e), info.e, 0.0)
        u_rec = jnp.where(jnp.isfinite(u), u, 0.0)
        F = funnel.boundary(t, spec.phi0, spec.phiinf, spec.a).F
        viol, depth = funnel.violation(e, F)
        acc = metrics.acc_update(acc, t, t >= cfg.transient, e, viol, depth, u_rec, div_new, h)
        out = None
        if cfg.record:
            u_cmd_rec = jnp.where(jnp.isfinite(u_cmd), u_cmd, 0.0)
            out = Record(t, x, xd, xd_dot, u_rec, u_cmd_rec, e, F, viol, info.wnorm, div)
        return (x_next, cs_next, acc, div_new), out

    if cfg.remat:
        body = jax.checkpoint(body)
    (x_fin, _, acc, div), rec = jax.lax.scan(body, carry0, jnp.arange(n), unroll=cfg.unroll)
    return Result(rec, metrics.acc_finish(acc, div), div, x_fin)


@functools.lru_cache(maxsize=64)
def make_rollout(controller: str, cfg: SimConfig):
    """Jitted ``f(params, plant, ref, spec, x0) -> Result`` for a controller name and config."""
    ctrl = get_controller(controller)
    return jax.jit(functools.partial(_scan_rollout, ctrl, cfg))


def rollout(controller: str, params, plant: PlantParams, ref, spec: FunnelParams, cfg: SimConfig,
            x0=None, jit: bool = True) -> Result:
    """One closed-loop run (or a batch, if called inside vmap). x0 defaults to rest at 0."""
    if x0 is None:
        x0 = jnp.zeros((4,), jnp.result_type(float))
    if jit:
        return make_rollout(controller, cfg)(params, plant, ref, spec, x0)
    return _scan_rollout(get_controller(controller), cfg, params, plant, ref, spec, x0)


def batch_rollout(controller: str, cfg: SimConfig, params, plant, ref, spec, x0=None,
                  axes=(0, 0, 0, None)) -> Result:
    """vmap of ``rollout`` with ``axes`` = batch axis (0) or None for (params, plant, ref, spec)."""
    if x0 is None:
        x0 = jnp.zeros((4,), jnp.result_type(float))
    f = jax.vmap(functools.partial(_scan_rollout, get_controller(controller), cfg),
                 in_axes=(*axes, None))
    return jax.jit(f)(params, plant, ref, spec, x0)


def check_initial_errors(params, ref, cfg: SimConfig, x0=None, where: str = "anfc") -> np.ndarray:
    """Raise ValueError if some |e_i(0)| >= F_i(0) for the ANFC law (the funnel must contain e(0))."""
    x0 = np.zeros(4) if x0 is None else np.asarray(x0, dtype=float)
    t0 = jnp.zeros(())
    xd0, xdd0 = references.value_and_derivative(ref, t0)
    e0 = np.asarray(dsc_initial_errors(params, Measurement(t0, jnp.asarray(x0), xd0, xdd0, jnp.inf), cfg))
    F0 = np.asarray(params.phi0) + np.asarray(params.phiinf)
    for i in range(4):
        if not abs(e0[i]) < F0[i]:
            raise ValueError(
                f"initial error e{i + 1}(0) = {e0[i]:.6g} is outside the funnel: need |e{i + 1}(0)| < "
                f"{where}.phi0[{i}] + {where}.phiinf[{i}] = {F0[i]:.6g} (use a ramped reference or widen the funnel)")
    return e0
