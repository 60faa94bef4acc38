"""Tuning problems: a batch of (reference, plant draw) pairs, the objective, and held-out scoring.

Plant draws perturb J_m, J_l, b_m, b_l, k, α and the friction levels (motor and load,
Coulomb and static together) by independent uniform factors in [1 − p, 1 + p]. The
backlash smoothness is lowered to r = 2/α where a larger α would otherwise give negative
stiffness inside the gap (SPEC §1). The controller's model stays nominal.

References are ramped sines and two-tone multisines from rest (amplitudes 3..9 rad,
periods 3..8 s, the range of the paper's cases). The tuning batch starts with the paper's
two cases on the nominal plant; held-out sets use another seed and only random pairs.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.sim import references
from anfc_jax.sim.params import FunnelParams, PlantParams, SimConfig

from . import loss as loss_mod
from . import sim
from .space import ParamSpace


PERTURBED = ("J_m", "J_l", "b_m", "b_l", "k", "alpha")
HOLDOUT_SEED_OFFSET = 100_003


def stack_tree(items):
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x, dtype=float) for x in xs]), *items)


def plant_draws(plant: PlantParams, n: int, perturb: float, rng: np.random.Generator,
                n_nominal: int = 0) -> list:
    out = []
    for i in range(n):
        if i < n_nominal or perturb == 0:
            out.append(plant)
            continue
        f = rng.uniform(1.0 - perturb, 1.0 + perturb, size=len(PERTURBED) + 2)
        kw = {name: getattr(plant, name) * f[j] for j, name in enumerate(PERTURBED)}
        fm, fl = f[-2], f[-1]
        kw.update(Fc_m=plant.Fc_m * fm, Fs_m=plant.Fs_m * fm, Fc_l=plant.Fc_l * fl, Fs_l=plant.Fs_l * fl)
        if kw["alpha"] > 0:
            kw["r"] = min(plant.r, 2.0 / kw["alpha"])
        out.append(plant._replace(**kw))
    return out


def ref_draws(n: int, rng: np.random.Generator, ramp: float, paper_first: bool) -> list:
    out = []
    if paper_first:
        out += [references.paper_case(c, ramp=ramp) for c in references.PAPER_CASES][:n]
    while len(out) < n:
        if rng.uniform() < 0.5:
            out.append(references.sine(rng.uniform(3.0, 9.0), rng.uniform(3.0, 8.0), ramp=ramp))
        else:
            a = rng.uniform(3.0, 9.0)
            share = rng.uniform(0.5, 0.85)
            out.append(references.multisine([a * share, a * (1 - share)],
                                            [rng.uniform(4.0, 8.0), rng.uniform(1.5, 4.0)], ramp=ramp))
    return out


def training_set(preset, batch: int, perturb: float, seed: int):
    rng = np.random.default_rng(seed)
    refs = ref_draws(batch, rng, preset.ramp, paper_first=True)
    plants = plant_draws(preset.plant, batch, perturb, rng, n_nominal=min(batch, 2))
    return stack_tree(plants), references.stack(refs)


def holdout_set(preset, n: int, perturb: float, seed: int):
    rng = np.random.default_rng(seed + HOLDOUT_SEED_OFFSET)
    refs = ref_draws(n, rng, preset.ramp, paper_first=False)
    plants = plant_draws(preset.plant, n, perturb, rng)
    return stack_tree(plants), references.stack(refs)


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


def objective_loss(st: Static, u, base, plants, refs, spec, phiinf_start):
    """(loss, parts) of u over a batch of (plant, ref) pairs.

    loss = aggregate_b(Σ weighted parts of run b) + width·Σ_tuned max(log(φ∞_i/φ∞_i,start), 0)².
    Parts are batch means (for display); surface 1 uses the spec funnel and φ∞1(start).
    """
    space = st.space
    p = space.apply(u, base)
    dtype = jnp.result_type(u)
    x0 = jnp.zeros((4,), dtype)
    f = functools.partial(sim.loss_rollout, space.controller, st.cfg, st.lc, space.controller == "anfc",
                          st.segment, st.truncate)
    acc = jax.vmap(f, in_axes=(None, 0, 0, None, None, None))(p, plants, refs, spec, phiinf_start[0], x0)
    parts = loss_mod.finish(acc, st.lc)
    per_run = sum(parts.values())
    total = loss_mod.aggregate(per_run, st.lc)
    mask = width_mask(space)
    width = jnp.zeros((), dtype)
    if mask.any() and st.lc.width > 0:
        widen = jnp.maximum(jnp.log(jnp.asarray(p.phiinf) / phiinf_start), 0.0)
        width = st.lc.width * jnp.sum(mask * widen ** 2)
    out = {k: jnp.mean(v) for k, v in parts.items()}
    out["width"] = width
    out["diverged_runs"] = jnp.sum(acc.diverged > 0).astype(dtype)
    return total + width, out


_value_and_grad = jax.jit(jax.value_and_grad(objective_loss, argnums=1, has_aux=True), static_argnums=0)
_value = jax.jit(objective_loss, static_argnums=0)


def _population(st: "Static", U, *args):
    return jax.vmap(lambda u: objective_loss(st, u, *args)[0])(U)


_population_value = jax.jit(_population, static_argnums=0)


@dataclasses.dataclass(frozen=True, eq=False)
class Objective:
    """The loss of u (unconstrained parameter vector) over one batch; compiled once per Static."""

    static: Static
    base: Any  # controller params pytree (frozen entries)
    plants: Any
    refs: Any
    spec: FunnelParams
    phiinf_start: np.ndarray  # (4,) φ∞ of the start point (normalisation, width penalty)

    def _args(self):
        return (self.base, self.plants, self.refs, self.spec, jnp.asarray(self.phiinf_start))

    def value_and_grad(self, u):
        return _value_and_grad(self.static, u, *self._args())

    def value(self, u):
        return _value(self.static, u, *self._args())

    def population_value(self, U):
        """Loss of each row of U (P, n), all in one vmapped rollout (for CMA-ES)."""
        return _population_value(self.static, U, *self._args())


def summarise(metrics: dict, horizon: float) -> dict:
    """Held-out scores from a batch of ``anfc_jax.rollout`` metrics.

    A diverged run counts every sample from its divergence on as a violation.
    """
    res_metrics = metrics
    m = {k: np.asarray(v) for k, v in res_metrics.items()}
    div = m["diverged"].astype(bool)
    t_div = np.where(np.isfinite(m["t_diverged"]), m["t_diverged"], horizon)
    lost = np.clip(1.0 - t_div / horizon, 0.0, 1.0)
    per_surf = m["violation_fraction_per_surface"]  # (B, 4)
    per_surf = np.where(div[:, None], np.maximum(per_surf, lost[:, None]), per_surf)
    e1_after = np.where(div, np.inf, m["max_abs_e1_after"])

    def num(x):
        return float(x) if np.isfinite(x) else None

    return {
        "n_runs": int(div.size),
        "horizon_s": float(horizon),
        "violation_rate": float(np.mean(per_surf[:, 0])),
        "violation_rate_per_surface": [float(v) for v in np.mean(per_surf, axis=0)],
        "runs_with_violation": int(np.sum(per_surf[:, 0] > 0)),
        "runs_with_violation_any_surface": int(np.sum(np.any(per_surf > 0, axis=1))),
        "n_diverged": int(np.sum(div)),
        "max_abs_e1_after": num(np.max(e1_after)),  # None if any run diverged
        "median_max_abs_e1_after": num(np.median(e1_after)),
        "rms_e1_after_mean": num(np.mean(m["rms_e1_after"][~div])) if (~div).any() else None,
    }
