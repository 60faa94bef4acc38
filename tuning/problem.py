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

from anfc_jax.experiments.engine import _as_host, place
from anfc_jax.sim import controllers
from anfc_jax.sim.params import FunnelParams, SimConfig

from . import loss as loss_mod
from . import loss_scan, shards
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
    per_run, parts, lost, acc, _ = _runs(st, u, base, cases, spec, phiinf_start)
    L, width, budget = _batch_terms(st, u, base, phiinf_start, per_run, acc.tv, cases.tv_budget)
    out = {k: jnp.mean(v) for k, v in parts.items()}
    out["width"] = width
    out["budget"] = budget
    out["diverged_runs"] = jnp.sum(lost > 0).astype(jnp.result_type(u))
    return L, out


def _run_figures(st: Static, per_run, lost, acc, cases) -> dict:
    """The per-run figures of ``Objective.evaluate``: ``loss`` (the ordered run loss), ``diverged`` (0/1),
    ``viol`` (4,) share of samples outside each funnel, ``saturated_share`` (applied torque at the limit),
    ``tv_u`` (N·m, smoothed total variation), ``tv_ref``, ``max_abs_e1_after`` (rad; over live samples)."""
    n_live = jnp.maximum(acc.n_live, 1.0)
    return {"loss": per_run, "diverged": (lost > 0).astype(per_run.dtype),
            "viol": acc.viol / jnp.maximum(acc.n, 1.0)[:, None], "saturated_share": acc.n_sat / n_live,
            "tv_u": acc.tv, "tv_ref": jnp.asarray(cases.tv_ref, per_run.dtype),
            "max_abs_e1_after": acc.max_e1_after if st.cfg.n_steps * st.cfg.h > st.cfg.transient
            else jnp.full_like(per_run, jnp.nan)}  # no sample after the transient


# The plain forms: the whole batch in one program (an SPMD program over the devices when the
# batch is laid out by ``shard_batch``). The reference for the shard form below (tests) and
# what benchmarks/workers_tuning.py times; ``Objective`` runs the shard form.
_value_and_grad = jax.jit(jax.value_and_grad(objective_loss, argnums=1, has_aux=True), static_argnums=0)
_value = jax.jit(objective_loss, static_argnums=0)


# ------------------------------------------------------------------ the shard form
# One shard (S cases) in one one-device program: the per-run quantities the batch's loss is
# made of, the per-run loss ℓ_b and TV_b (the budget penalty's input), then the host combines
# all shards (``_combine``). The gradient: dL/du = Σ_b w_b ∂ℓ_b/∂u + v_b ∂TV_b/∂u + ∂width/∂u,
# w = ∂aggregate/∂ℓ and v = ∂budget/∂TV at the batch's values, computed once on the whole
# batch; the shard's part Σ_b w_b ∂ℓ_b/∂u + v_b ∂TV_b/∂u is the pull-back of its forward pass
# (``_shard_vjp``: the forward with its residuals kept on the device, ``_pull``: the backward
# pass, after the weights are known), so each case's rollout is run forward once.

def _per_run(st: Static) -> Static:
    """``st`` with the batch-only loss settings (aggregate, CVaR α, budget and width weights) at
    their defaults: a shard's program computes per-run quantities only, so objectives that
    differ in those alone share it."""
    d = loss_mod.LossConfig()
    return dataclasses.replace(st, lc=st.lc.replace(aggregate=d.aggregate, cvar_alpha=d.cvar_alpha, budget=d.budget,
                                                    width=d.width))


def _shard_loss(st: Static, u, base, cases, spec, phiinf_start):
    per_run, parts, lost, acc, _ = _runs(st, u, base, cases, spec, phiinf_start)
    return (per_run, acc.tv), (parts, lost)


def _shard_loss_flat(st: Static, u, *args):
    (per_run, tv), (parts, lost) = _shard_loss(st, u, *args)
    return per_run, tv, parts, lost


@functools.partial(jax.jit, static_argnums=0)
def _shard_vjp(st: Static, u, *args):
    """(per-run (ℓ, TV), per-run (parts, lost), the pull-back): the forward pass, its residuals
    kept (in the pull-back, a pytree of device arrays) for ``_pull``."""
    out, pull, aux = jax.vjp(lambda uu: _shard_loss(st, uu, *args), u, has_aux=True)
    return out, aux, pull


@jax.jit
def _pull(pull, w, v):
    return pull((w, v))[0]


@functools.partial(jax.jit, static_argnums=0)
def _shard_population(st: Static, U, *args):
    return jax.vmap(lambda u: _shard_loss(st, u, *args)[0])(U)


@functools.partial(jax.jit, static_argnums=0)
def _shard_forward(st: Static, u, base, cases, spec, phiinf_start):
    """The forward of one shard: per-run (ℓ, TV, parts, lost, evaluate's figures); ``value``
    and ``evaluate`` share it."""
    per_run, parts, lost, acc, _ = _runs(st, u, base, cases, spec, phiinf_start)
    return per_run, acc.tv, parts, lost, _run_figures(st, per_run, lost, acc, cases)


def _batch_terms(st: Static, u, base, phiinf_start, per_run, tv, tv_budget):
    """(loss, width, budget) of the whole batch from its per-run ℓ and TV."""
    width = _width(st, st.space.apply(u, base), phiinf_start, jnp.result_type(u))
    budget = loss_mod.budget_penalty(tv, tv_budget, st.lc)
    return loss_mod.aggregate(per_run, st.lc) + width + budget, width, budget


@functools.partial(jax.jit, static_argnums=0)
def _combine(st: Static, u, base, phiinf_start, per_run, tv, tv_budget, parts, lost):
    """The batch's (loss, parts) from its per-run quantities, and the weights of the gradient:
    (w = ∂L/∂ℓ, v = ∂L/∂TV, ∂L/∂u of the width term)."""
    def total(uu, ll, tt):
        L, width, budget = _batch_terms(st, uu, base, phiinf_start, ll, tt, tv_budget)
        return L, (width, budget)

    (L, (width, budget)), (g_u, w, v) = jax.value_and_grad(total, argnums=(0, 1, 2), has_aux=True)(u, per_run, tv)
    out = {k: jnp.mean(x) for k, x in parts.items()}
    out["width"] = width
    out["budget"] = budget
    out["diverged_runs"] = jnp.sum(lost > 0).astype(per_run.dtype)
    return (L, out), (w, v, g_u)


@functools.partial(jax.jit, static_argnums=0)
def _combine_population(st: Static, U, base, phiinf_start, per_run, tv, tv_budget):
    return jax.vmap(lambda u, ll, tt: _batch_terms(st, u, base, phiinf_start, ll, tt, tv_budget)[0])(U, per_run, tv)


@dataclasses.dataclass(frozen=True, eq=False)
class Objective:
    """The loss of u (unconstrained parameter vector) around one start; compiled once per Static
    (and shard width). Every method runs the batch as fixed-width shards on all devices
    (``tuning.shards``): the same bits on any device or process count."""

    static: Static
    base: Any  # controller params pytree (frozen entries)
    spec: FunnelParams
    phiinf_start: np.ndarray  # (4,) φ∞ of the start point (normalisation, width penalty)

    def _args(self, cases):
        """The arguments of the plain forms (``_value`` ...) after u."""
        return (self.base, shard_batch(cases), self.spec, jnp.asarray(self.phiinf_start))

    def _each(self, program, lead, cases, kind="forward", lanes=1):
        """(layout, {i: program(static, lead, base, shard i, spec, φ∞ start)} for this process's
        shards, each on its device, the first shard's host data); ``kind``, ``lanes``: the
        shard width's (``shards.width``)."""
        st = _per_run(self.static)
        lay = shards.layout(cases.size, kind=kind, lanes=lanes)
        parts = lay.split(cases._replace(tv_budget=None))  # the budgets enter the batch's terms only
        shared = (lead, self.base, self.spec, np.asarray(self.phiinf_start))

        def one(i, d, put):
            lead_d, base, spec, phi = put
            return program(st, lead_d, base, jax.device_put(parts[i], d), spec, phi)
        return lay, shards.run(lay, one, shared), parts[0]

    def _gather(self, lay, own: dict, program, lead, part, axis: int = 0):
        """Every shard's host result (all processes), joined along ``axis`` and cut to the batch."""
        def template():  # the other processes' shards' shapes (traced once per program and shape)
            key = (program, _per_run(self.static), np.shape(lead), jax.tree_util.tree_structure(part),
                   tuple(np.shape(x) for x in jax.tree_util.tree_leaves(part)))
            if key not in _TEMPLATES:
                _TEMPLATES[key] = jax.eval_shape(functools.partial(program, key[1]), lead, self.base, part,
                                                 self.spec, np.asarray(self.phiinf_start))
            return _TEMPLATES[key]
        outs = shards.concat(shards.exchange(lay, own, template), axis)
        return jax.tree_util.tree_map(lambda x: x[(slice(None),) * axis + (slice(0, lay.size),)], outs)

    def value_and_grad(self, u, cases):
        """((loss, parts), dL/du): every shard's forward pass (residuals kept), the weights from
        the whole batch (``_combine``), then every shard's pull-back, summed in shard order."""
        st, u, phi = self.static, np.asarray(u), np.asarray(self.phiinf_start)
        lay, fwd, part = self._each(_shard_vjp, u, cases, "grad")
        own = shards.to_host({i: (*out, *aux) for i, (out, aux, _) in fwd.items()})
        per_run, tv, parts, lost = self._gather(lay, own, _shard_loss_flat, u, part)
        (L, out), (w, v, g_u) = _combine(st, u, self.base, phi, per_run, tv, _budget(cases), parts, lost)
        w, v = np.asarray(w), np.asarray(v)

        def pull(i, d, _):
            return _pull(fwd[i][2], *jax.device_put((_rows(w, lay, i), _rows(v, lay, i)), d))
        grads = shards.to_host(shards.run(lay, pull))
        g_u = np.asarray(g_u)
        g = shards.exchange(lay, grads, jax.ShapeDtypeStruct(g_u.shape, g_u.dtype))
        return (L, out), jnp.asarray(shards.ordered_sum(g) + g_u)

    def value(self, u, cases):
        """(loss, parts)."""
        st, u, phi = self.static, np.asarray(u), np.asarray(self.phiinf_start)
        lay, own, part = self._each(_shard_forward, u, cases)
        per_run, tv, parts, lost, _ = self._gather(lay, shards.to_host(own), _shard_forward, u, part)
        return _combine(st, u, self.base, phi, per_run, tv, _budget(cases), parts, lost)[0]

    def population_value(self, U, cases):
        """Loss of each row of U (P, n), each shard's P rollouts in one vmapped call (CMA-ES)."""
        U = np.asarray(U)
        lay, own, part = self._each(_shard_population, U, cases, lanes=U.shape[0])
        per_run, tv = self._gather(lay, shards.to_host(own), _shard_population, U, part, axis=1)
        return _combine_population(self.static, U, self.base, np.asarray(self.phiinf_start), per_run, tv,
                                   _budget(cases))

    def evaluate(self, u, cases):
        """(loss, per-run figures as NumPy arrays)."""
        u = np.asarray(u)
        lay, own, part = self._each(_shard_forward, u, cases)
        *_, runs = self._gather(lay, shards.to_host(own), _shard_forward, u, part)
        none = np.zeros(lay.size, runs["loss"].dtype)
        (val, _), _ = _combine(self.static, u, self.base, np.asarray(self.phiinf_start), runs["loss"], runs["tv_u"],
                               _budget(cases), {}, none)
        return float(val), runs

    def params(self, u):
        return self.static.space.apply(jnp.asarray(u), self.base)


_TEMPLATES: dict = {}


def _budget(cases) -> np.ndarray:
    return np.asarray(_as_host(np.asarray(cases.tv_budget, float)))


def _rows(x, lay, i: int) -> np.ndarray:
    """Shard i's rows of the batch vector x, 0 on its padding."""
    S = lay.width
    out = np.zeros(S, x.dtype)
    part = x[i * S:min((i + 1) * S, lay.size)]
    out[:len(part)] = part
    return out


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
