"""The closed loop of ``anfc_jax.sim.rollout`` with the loss accumulated online, for reverse mode.

The per-sample step is the rollout's own (``anfc_jax.sim.rollout.closed_loop``: controller step,
torque limit, plant RK4, divergence freeze; ``tests/test_tuning_objective.py`` checks the
two scans agree); this scan differs from ``anfc_jax.sim.rollout`` in three things tuning needs:

* the loss sums (``loss.Acc``) are accumulated inside the scan from the per-sample step
  output, so no T-long trajectory is kept for the backward pass;
* checkpointing: each sample body is ``jax.checkpoint``-ed, so reverse mode keeps one
  small carry per sample (plant, CTD, reservoir, weights, loss sums: ~80 numbers) and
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

import jax
import jax.numpy as jnp

from anfc_jax.sim import funnel
from anfc_jax.sim.params import SimConfig
from anfc_jax.sim.rollout import closed_loop

from . import loss as loss_mod


@jax.custom_vjp
def guard(tree):
    """Identity whose backward pass replaces non-finite cotangents by 0."""
    return tree


def _guard_fwd(tree):
    return tree, None


def _guard_bwd(_, ct):
    return (jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, jnp.zeros_like(g)), ct),)


guard.defvjp(_guard_fwd, _guard_bwd)


def loss_rollout(controller: str, cfg: SimConfig, lc: loss_mod.LossConfig, own_funnel: bool,
                 segment: int, truncate: bool, params, plant, ref, spec, phiinf1, x0, sensor=None) -> loss_mod.Acc:
    """Loss sums of one closed-loop run (vmap over plant/ref for a batch).

    own_funnel: the barrier and the violation count of surfaces 2..4 use the controller's own
    (tuned) funnel (ANFC); otherwise the spec funnel. Surface 1 always uses the spec funnel.
    """
    dtype = jnp.result_type(x0)
    h = cfg.h
    n = cfg.n_steps
    loop0, step = closed_loop(controller, cfg, params, plant, ref, x0, sensor)
    carry0 = (loop0, loss_mod.acc_init(dtype))

    def body(carry, k):
        st, acc = carry
        xs, cs, sens, p = guard((st.xs, st.cs, st.sens, params))
        st, o = step(p, st._replace(xs=xs, cs=cs, sens=sens), k)
        F_spec = funnel.boundary(o.t, spec.phi0, spec.phiinf, spec.a).F
        F = funnel.boundary(o.t, p.phi0, p.phiinf, p.a).F if own_funnel else F_spec
        acc = loss_mod.acc_update(acc, o.e, F, F_spec[0], o.u, o.u_cmd, o.div_new, o.t >= cfg.transient,
                                  plant.u_max, phiinf1, h, lc)
        return (st, acc), None

    body_c = jax.checkpoint(body)

    def seg_fn(carry, ks):
        if truncate:
            st, acc = carry
            carry = (st._replace(xs=jax.lax.stop_gradient(st.xs), cs=jax.lax.stop_gradient(st.cs),
                                 sens=jax.lax.stop_gradient(st.sens)), acc)
        carry, _ = jax.lax.scan(body_c, carry, ks)
        return carry, None

    if segment <= 0 or segment >= n:  # one level: a checkpoint per sample
        if truncate:
            raise ValueError("truncated backpropagation needs a segment length (--truncate)")
        carry, _ = jax.lax.scan(body_c, carry0, jnp.arange(n))
        return carry[1]
    S = segment
    n_seg, tail = divmod(n, S)
    ks = jnp.arange(n)
    carry = carry0
    if n_seg:
        carry, _ = jax.lax.scan(jax.checkpoint(seg_fn), carry, ks[: n_seg * S].reshape(n_seg, S))
    if tail:
        carry, _ = seg_fn(carry, ks[n_seg * S:])
    return carry[1]
