"""The closed loop of ``anfc_jax.rollout`` with the loss accumulated online, for reverse mode.

Same per-sample step as ``anfc_jax.rollout._scan_rollout`` (controller step, torque limit,
plant RK4, divergence freeze; ``tests/test_tuning.py`` checks the two agree), written here
because tuning needs three things the plain scan does not expose:

* the loss parts are summed inside the scan from the per-sample record quantities (e, F,
  u, diverged), so no T-long trajectory is kept for the backward pass;
* checkpointing: each sample body is ``jax.checkpoint``-ed, so reverse mode keeps one
  small carry per sample (plant, CTD, reservoir, weights, loss sums: ~70 numbers) and
  recomputes the RK4 stages, not the ~thousands of intermediates of a step. With
  ``segment`` = S > 0 a second level is added: segments of S samples are checkpointed
  too, so only one carry per segment plus the S of the segment being replayed are kept
  (memory ∝ T/S + S, ≈ 2√T at S = √T) at the price of one more forward pass and a
  longer compile;
* truncated backpropagation: with ``truncate`` the dynamic state (plant, CTDs, reservoir,
  weights) is cut from the gradient at each segment start, the loss sums are not.

Gradient guard: a cotangent that is not finite (0·∞ from a frozen diverged branch, an
overflow) is replaced by 0 where it enters the sample step, so one bad sample cannot turn
the whole gradient into NaN.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from anfc_jax import funnel, plant as plant_mod, references
from anfc_jax.controllers import Measurement, get_controller
from anfc_jax.params import SimConfig

from . import loss as loss_mod



def _finite_tree(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(l)) for l in leaves])


@jax.custom_vjp
def guard(tree):
    """Identity whose backward pass replaces non-finite cotangents by 0."""
    return tree


def _guard_fwd(tree):
    return tree, None


def _guard_bwd(_, ct):
    return (jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, jnp.zeros_like(g)), ct),)


guard.defvjp(_guard_fwd, _guard_bwd)


def sqrt_segment(n: int) -> int:
    """The segment length that minimises T/S + S (two-level checkpointing)."""
    return max(1, int(round(math.sqrt(n))))


def loss_rollout(controller: str, cfg: SimConfig, lc: loss_mod.LossConfig, own_funnel: bool,
                 segment: int, truncate: bool, params, plant, ref, spec, phiinf1, x0) -> loss_mod.Acc:
    """Loss sums of one closed-loop run (vmap over plant/ref for a batch).

    own_funnel: the barrier of surfaces 2..4 uses the controller's own (tuned) funnel
    (ANFC); otherwise the spec funnel. Surface 1 always uses the spec funnel.
    """
    ctrl = get_controller(controller)
    dtype = jnp.result_type(x0)
    h = cfg.h
    n = cfg.n_steps
    t0 = jnp.zeros((), dtype)
    xd0, xdd0 = references.value_and_derivative(ref, t0)
    cs0 = ctrl.init(params, Measurement(t0, x0, xd0, xdd0, plant.u_max), cfg)
    carry0 = (x0, cs0, loss_mod.acc_init(dtype), jnp.zeros((), bool))

    def body(carry, k):
        x, cs, acc, div = carry
        x, cs, p = guard((x, cs, params))
        t = k.astype(dtype) * h
        xd, xd_dot = references.value_and_derivative(ref, t)
        meas = Measurement(t, x, xd, xd_dot, plant.u_max)
        cs_new, u_cmd, info = ctrl.step(p, cs, meas, cfg)
        u = plant_mod.saturate(u_cmd, plant)
        x_new = plant_mod.step(x, u, t, h, cfg.substeps, plant)
        ok = (_finite_tree((x_new, cs_new, u_cmd)) & jnp.all(jnp.abs(x_new) < cfg.div_bound)
              & (jnp.abs(x[0] - xd) < cfg.div_error))
        div_new = div | ~ok
        x_next = jnp.where(div_new, x, x_new)
        cs_next = jax.tree_util.tree_map(lambda a, b: jnp.where(div_new, a, b), cs, cs_new)
        e = jnp.where(jnp.isfinite(info.e), info.e, 0.0)
        u_rec = jnp.where(jnp.isfinite(u), u, 0.0)
        F_spec = funnel.boundary(t, spec.phi0, spec.phiinf, spec.a).F
        F = funnel.boundary(t, p.phi0, p.phiinf, p.a).F if own_funnel else F_spec
        acc = loss_mod.acc_update(acc, e, F, F_spec[0], u_rec, div, plant.u_max, phiinf1,
                                  cfg.div_error, h, lc)
        return (x_next, cs_next, acc, div_new), None

    body_c = jax.checkpoint(body)

    def seg_fn(carry, ks):
        if truncate:
            x, cs, acc, div = carry
            carry = (jax.lax.stop_gradient(x), jax.lax.stop_gradient(cs), acc, div)
        carry, _ = jax.lax.scan(body_c, carry, ks)
        return carry, None

    if segment <= 0 or segment >= n:  # one level: a checkpoint per sample
        if truncate:
            raise ValueError("truncated backpropagation needs a segment length (--truncate)")
        carry, _ = jax.lax.scan(body_c, carry0, jnp.arange(n))
        return carry[2]
    S = segment
    n_seg, tail = divmod(n, S)
    ks = jnp.arange(n)
    carry = carry0
    if n_seg:
        carry, _ = jax.lax.scan(jax.checkpoint(seg_fn), carry, ks[: n_seg * S].reshape(n_seg, S))
    if tail:
        carry, _ = seg_fn(carry, ks[n_seg * S:])
    return carry[2]


