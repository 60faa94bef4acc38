"""The tuning objective: the loss of a parameter vector u over a batch of cases (``data.Cases``).

One ``Objective`` per (start point, static structure): its compiled programs take the cases as
an argument, so a fresh minibatch per step (``data.Stream.batch``) reuses them, and the same
objective scores the validation set. Four programs, each compiled once per ``Static``:

* ``value_and_grad(u, cases)``: Adam's step;
* ``value(u, cases)``: the loss alone;
* ``population_value(U, cases)``: the loss of each row of U in one vmapped call (CMA-ES, the
  start candidates);
* ``evaluate(u, cases)``: the loss and the per-run figures the selection's constraints need
  (``select.summarize``), in one forward pass.

loss = aggregate_b(ordered per-run loss, ``loss.run_loss``) + width·Σ_tuned max(log(φ∞_i/φ∞_i,start), 0)²
       + budget·max(ΣTV/Σbudget − 1, 0)² (``loss.budget_penalty``).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.experiments.engine import place
from anfc_jax.sim import controllers
from anfc_jax.sim.params import FunnelParams, SimConfig

from . import loss as loss_mod
from . import loss_scan
from .space import ParamSpace


@dataclasses.dataclass(frozen=True)
class Static:
    """Everything of an objective that fixes the compiled program (hashable)."""

    space: ParamSpace
    cfg: SimConfig
    lc: loss_mod.LossConfig
    segment: int
    truncate: bool


def width_mask(space: ParamSpace) -> np.ndarray:
    m = np.zeros(4)
    for e in space.entries:
        if e.family == "phiinf":
            m[e.index[0]] = 1.0
    return m


def _runs(st: Static, u, base, cases, spec, phiinf_start):
    """(per-run loss (B,), per-run parts, per-run lost share, loss sums, params)."""
    space = st.space
    p = space.apply(u, base)
    dtype = jnp.result_type(u)
    x0 = jnp.zeros((4,), dtype)
    own = controllers.get(space.controller).own_funnel
    f = functools.partial(loss_scan.loss_rollout, space.controller, st.cfg, st.lc, own, st.segment, st.truncate)
    axes = (None, 0, 0, None, None, None, None if cases.sensors is None else 0)  # sensors: per-run noise seeds
    acc = jax.vmap(f, in_axes=axes)(p, cases.plants, cases.refs, spec, phiinf_start[0], x0, cases.sensors)
    per_run, parts, lost = jax.vmap(lambda a: loss_mod.run_loss(a, st.lc))(acc)
    return per_run, parts, lost, acc, p


def _width(st: Static, p, phiinf_start, dtype):
    mask = width_mask(st.space)
    if not mask.any() or st.lc.width <= 0:
        return jnp.zeros((), dtype)
    widen = jnp.maximum(jnp.log(jnp.asarray(p.phiinf) / phiinf_start), 0.0)
    return st.lc.width * jnp.sum(mask * widen ** 2)


def objective_loss(st: Static, u, base, cases, spec, phiinf_start):
    """(loss, parts) of u over a batch of cases; parts are batch means (for display)."""
    per_run, parts, lost, acc, p = _runs(st, u, base, cases, spec, phiinf_start)
    dtype = jnp.result_type(u)
    width = _width(st, p, phiinf_start, dtype)
    budget = loss_mod.budget_penalty(acc.tv, cases.tv_budget, st.lc)
    out = {k: jnp.mean(v) for k, v in parts.items()}
    out["width"] = width
    out["budget"] = budget
    out["diverged_runs"] = jnp.sum(lost > 0).astype(dtype)
    return loss_mod.aggregate(per_run, st.lc) + width + budget, out


def evaluate(st: Static, u, base, cases, spec, phiinf_start):
    """(loss, per-run figures): what validation records and the constraints read.

    Per run: ``loss`` (the ordered run loss), ``diverged`` (0/1), ``viol`` (4,) share of
    samples outside each funnel, ``saturated_share`` (applied torque at the limit), ``tv_u``
    (N·m, smoothed total variation), ``tv_ref``, ``max_abs_e1_after`` (rad; over live samples).
    """
    per_run, parts, lost, acc, p = _runs(st, u, base, cases, spec, phiinf_start)
    width = _width(st, p, phiinf_start, jnp.result_type(u)) + loss_mod.budget_penalty(acc.tv, cases.tv_budget, st.lc)
    n_live = jnp.maximum(acc.n_live, 1.0)
    runs = {"loss": per_run, "diverged": (lost > 0).astype(per_run.dtype),
            "viol": acc.viol / jnp.maximum(acc.n, 1.0)[:, None], "saturated_share": acc.n_sat / n_live,
            "tv_u": acc.tv, "tv_ref": jnp.asarray(cases.tv_ref, per_run.dtype),
            "max_abs_e1_after": acc.max_e1_after if st.cfg.n_steps * st.cfg.h > st.cfg.transient
            else jnp.full_like(per_run, jnp.nan)}  # no sample after the transient
    return loss_mod.aggregate(per_run, st.lc) + width, runs


_value_and_grad = jax.jit(jax.value_and_grad(objective_loss, argnums=1, has_aux=True), static_argnums=0)
_value = jax.jit(objective_loss, static_argnums=0)
_evaluate = jax.jit(evaluate, static_argnums=0)


def _population(st: Static, U, *args):
    return jax.vmap(lambda u: objective_loss(st, u, *args)[0])(U)


_population_value = jax.jit(_population, static_argnums=0)


@dataclasses.dataclass(frozen=True, eq=False)
class Objective:
    """The loss of u (unconstrained parameter vector) around one start; compiled once per Static."""

    static: Static
    base: Any  # controller params pytree (frozen entries)
    spec: FunnelParams
    phiinf_start: np.ndarray  # (4,) φ∞ of the start point (normalisation, width penalty)

    def _args(self, cases):
        return (self.base, shard_batch(cases), self.spec, jnp.asarray(self.phiinf_start))

    def value_and_grad(self, u, cases):
        return _value_and_grad(self.static, u, *self._args(cases))

    def value(self, u, cases):
        return _value(self.static, u, *self._args(cases))

    def population_value(self, U, cases):
        """Loss of each row of U (P, n), all in one vmapped rollout (CMA-ES)."""
        return _population_value(self.static, U, *self._args(cases))

    def evaluate(self, u, cases):
        """(loss, per-run figures as NumPy arrays)."""
        val, runs = _evaluate(self.static, u, *self._args(cases))
        return float(val), {k: np.asarray(v) for k, v in runs.items()}

    def params(self, u):
        return self.static.space.apply(jnp.asarray(u), self.base)


def start_phiinf(params, spec: FunnelParams) -> np.ndarray:
    """φ∞ of a start point: the spec's φ∞1, then the controller's own inner widths (if any)."""
    p = np.asarray(getattr(params, "phiinf", spec.phiinf), float).copy()
    p[0] = float(np.asarray(spec.phiinf)[0])
    return p


def make_objective(space: ParamSpace, cfg: SimConfig, lc: loss_mod.LossConfig, base, spec: FunnelParams,
                   segment: int = 0, truncate: bool = False) -> Objective:
    """The objective around the start ``base``; ``cfg`` carries the static structure (horizon, gain
    form, plant terms: ``data.structure``)."""
    cfg = cfg.replace(record=False, remat=False)
    return Objective(Static(space, cfg, lc, int(segment), bool(truncate)), base, spec, start_phiinf(base, spec))


def shard_batch(tree):
    """``tree`` (leading batch axis B) laid out over all devices when B divides evenly, else as
    it is (one device computes the whole batch; results are the same either way)."""
    n = jax.device_count()
    leaves = jax.tree_util.tree_leaves(tree)
    if n == 1 or not leaves or np.shape(leaves[0])[0] % n:
        return tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    return place(tree, NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), PartitionSpec("batch")))
