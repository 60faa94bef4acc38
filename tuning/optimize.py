"""Optimisers: optax Adam on the gradient, and CMA-ES on values, both on fresh minibatches.

Adam: ``zero_nans`` → ``clip_by_global_norm`` → ``adam(schedule)``; the schedule is cosine
decay to 10 % of the rate over the planned steps (or constant). Step s sees minibatch s of
the training stream (``value_and_grad(u, s)``). Every ``val_every`` steps (and after the last)
the current point goes to ``validate(where, u)``, which scores it on the validation set and
says whether it is the best validated point so far, and whether to back off: when a validated
iterate breaks a constraint the best point meets (it crossed into divergence, saturation or
chatter beyond the effort budget), Adam restarts from the best validated point with half the
step size (at most ``max_backoffs`` times; its moments start again). Adam stops early after
``patience`` validations without a new best. The state (step, u, optimiser state, history) is a plain
dict of arrays so that a checkpoint restores it exactly and a resumed run is bit-identical.

CMA-ES (``cmaes`` package, ask/tell, NumPy): generation g scores its whole population in one
vmapped rollout on minibatch g (common random numbers: every candidate sees the same cases).
Every ``val_every`` generations (and after the last) its mean and the generation's best go to
``validate``. Its budget is counted in rollouts: a generation of P candidates on a batch of B
costs P·B forward rollouts, one Adam step costs B forward and backward.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax


@dataclasses.dataclass(frozen=True)
class AdamConfig:
    steps: int = 100
    lr: float = 0.02  # in u units: log-units for positive parameters (≈ 2 % per step)
    schedule: str = "cosine"  # "cosine" | "constant"
    clip: float = 1.0  # global gradient-norm clip
    patience: int = 5  # early stop after this many validations without a new best (0 = never)
    val_every: int = 10  # steps between validations
    max_backoffs: int = 4  # restarts from the best validated point with half the step (0 = never)


def make_optimizer(c: AdamConfig) -> optax.GradientTransformation:
    if c.schedule == "cosine":
        lr = optax.cosine_decay_schedule(c.lr, max(c.steps, 1), alpha=0.1)
    elif c.schedule == "constant":
        lr = c.lr
    else:
        raise ValueError(f"--schedule must be cosine or constant, got {c.schedule!r}")
    return optax.chain(optax.zero_nans(), optax.clip_by_global_norm(c.clip), optax.adam(lr))


def init_state(u0, c: AdamConfig) -> dict:
    opt = make_optimizer(c)
    u0 = jnp.asarray(u0)
    return {"step": 0, "u": u0, "opt": opt.init(u0), "since_best": 0, "history": [], "elapsed": 0.0,
            "stopped": "", "lr_scale": 1.0}


META = ("step", "since_best", "history", "elapsed", "stopped", "lr_scale")  # the JSON part of an Adam state


def state_to_arrays(s: dict) -> dict:
    leaves = jax.tree_util.tree_leaves(s["opt"])
    out = {"u": np.asarray(s["u"])}
    out.update({f"opt_{i}": np.asarray(l) for i, l in enumerate(leaves)})
    return out


def state_from_arrays(arrays: dict, meta: dict, c: AdamConfig) -> dict:
    u = jnp.asarray(arrays["u"])
    template = make_optimizer(c).init(u)
    leaves, treedef = jax.tree_util.tree_flatten(template)
    new = [jnp.asarray(arrays[f"opt_{i}"], dtype=jnp.asarray(l).dtype) for i, l in enumerate(leaves)]
    return {"step": int(meta["step"]), "u": u, "opt": jax.tree_util.tree_unflatten(treedef, new),
            "since_best": int(meta["since_best"]), "history": list(meta["history"]),
            "elapsed": float(meta["elapsed"]), "stopped": str(meta.get("stopped", "")),
            "lr_scale": float(meta.get("lr_scale", 1.0))}


@functools.lru_cache(maxsize=16)
def _update_fn(c: AdamConfig):
    """The jitted Adam update of a configuration (one compile per configuration, not per call)."""
    opt = make_optimizer(c)

    @jax.jit
    def update(u, opt_state, g, scale):
        upd, opt_state = opt.update(g, opt_state, u)
        return optax.apply_updates(u, jax.tree_util.tree_map(lambda x: scale * x, upd)), opt_state

    return update


def run_adam(value_and_grad: Callable, s: dict, c: AdamConfig, validate: Optional[Callable] = None,
             stop_after: Optional[int] = None, on_step: Optional[Callable] = None,
             checkpoint: Optional[Callable] = None, checkpoint_every: int = 10) -> dict:
    """Adam from state s until c.steps, early stop, or ``stop_after`` steps in this call.

    value_and_grad(u, step) -> ((loss, parts), grad) on that step's minibatch. The loss
    recorded at step i is that of the point *before* update i. ``validate(where, u)`` runs after
    every ``c.val_every`` updates and after the last one and returns {"improved": a new best
    validated point, "backoff": the best point's u to restart from, or None}; a checkpoint is
    written after each validation (and every ``checkpoint_every``)."""
    update = _update_fn(c)
    done_here = 0
    t_start = time.perf_counter() - s["elapsed"]
    while s["step"] < c.steps and not s["stopped"]:
        if stop_after is not None and done_here >= stop_after:
            break
        (loss, parts), g = value_and_grad(s["u"], s["step"])
        loss = float(loss)
        gnorm = float(jnp.sqrt(jnp.sum(jnp.where(jnp.isfinite(g), g, 0.0) ** 2)))
        finite = bool(jnp.all(jnp.isfinite(g))) and math.isfinite(loss)
        rec = {"step": s["step"], "loss": loss, **{k: float(v) for k, v in parts.items()},
               "grad_norm": gnorm, "grad_finite": finite}
        s["u"], s["opt"] = update(s["u"], s["opt"], g, s["lr_scale"])
        s["step"] += 1
        done_here += 1
        validated = False
        if validate is not None and (s["step"] % c.val_every == 0 or s["step"] >= c.steps):
            validated = True
            v = validate(f"adam:{s['step']}", np.asarray(s["u"]))
            if v["improved"]:
                s["since_best"] = 0
            else:
                s["since_best"] += 1
            if v.get("backoff") is not None and s["lr_scale"] > 0.5 ** c.max_backoffs and s["step"] < c.steps:
                s["u"] = jnp.asarray(v["backoff"], jnp.result_type(s["u"]))
                s["opt"] = make_optimizer(c).init(s["u"])
                s["lr_scale"] *= 0.5
                rec["backoff"] = s["lr_scale"]
            if c.patience and s["since_best"] >= c.patience:
                s["stopped"] = f"early stop: no better validated point in {c.patience} validations"
        s["elapsed"] = time.perf_counter() - t_start
        rec["wall_s"] = s["elapsed"]
        s["history"].append(rec)
        if on_step:
            on_step(rec)
        if checkpoint and (validated or s["step"] % checkpoint_every == 0 or s["step"] >= c.steps or s["stopped"]):
            checkpoint(s)
    return s


def cmaes_generations(adam_steps: int, popsize: int) -> int:
    """CMA-ES generations at the rollouts of ``adam_steps`` Adam steps: ⌊steps/P⌋, at least 1."""
    return max(1, adam_steps // popsize)


def run_cmaes(population_value: Callable, u0: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              sigma: float, popsize: int, generations: int, seed: int, validate: Optional[Callable] = None,
              val_every: int = 10, on_gen: Optional[Callable] = None, prefix: str = "cmaes") -> dict:
    """CMA-ES over u within [lower, upper]; generation g scored by ``population_value(U, g)``.

    Non-finite scores count as +inf-like (1e30): a NaN never looks good (SPEC §8). Returns
    the history and the best candidate by training value (for reports); the selection is
    ``validate``'s (its mean and generation-best every ``val_every`` generations)."""
    from cmaes import CMA

    lo = np.asarray(lower, float)
    hi = np.asarray(upper, float)
    mean = np.clip(np.asarray(u0, float), lo + 1e-9, hi - 1e-9)
    es = CMA(mean=mean, sigma=float(sigma), bounds=np.stack([lo, hi], axis=1), seed=int(seed),
             population_size=int(popsize))
    best_u, best = mean.copy(), math.inf
    hist = []
    t0 = time.perf_counter()
    for g in range(generations):
        X = np.stack([es.ask() for _ in range(es.population_size)])
        vals = np.asarray(population_value(jnp.asarray(X), g), float)
        vals = np.where(np.isfinite(vals), vals, 1e30)
        es.tell(list(zip(X, vals)))
        i = int(np.argmin(vals))
        if vals[i] < best:
            best, best_u = float(vals[i]), X[i].copy()
        rec = {"generation": g, "gen_best": float(vals[i]), "gen_median": float(np.median(vals)),
               "wall_s": time.perf_counter() - t0}
        if validate is not None and ((g + 1) % val_every == 0 or g + 1 == generations):
            validate(f"{prefix}:{g + 1}:mean", np.asarray(es.mean, float))
            validate(f"{prefix}:{g + 1}:best", X[i].copy())
        hist.append(rec)
        if on_gen:
            on_gen(rec)
    return {"u": best_u, "loss": best, "history": hist, "mean": np.asarray(es.mean, float).tolist()}
