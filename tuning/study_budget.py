"""The tuning budget of ``anfc study``, counted the same way for every controller.

Two units:

* ``rollouts``: forward-equivalent closed-loop rollouts on the training batch. A forward
  evaluation of B cases costs B; one Adam step (``value_and_grad`` on the batch) costs
  B·ρ, where ρ = t(value_and_grad) / t(value) is *measured* once per controller on its own
  training batch after compilation (shortest of a few calls); a CMA-ES generation of P
  candidates costs P·B.
* ``seconds``: wall-clock seconds of optimisation on this machine (compilation excluded,
  it is paid once and does not grow with the budget; it is reported apart).

Every controller gets the same budget. The start-point evaluations are charged first; the
rest is split in two equal halves, one for Adam and one for CMA-ES, and the controller keeps
the better of the two results on its training loss. So a controller never spends more than
the budget in total, and both optimisers see the same share of it for every controller.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import numpy as np

UNITS = ("rollouts", "seconds")


@dataclasses.dataclass(frozen=True)
class Budget:
    unit: str  # "rollouts" | "seconds"
    amount: float  # forward-equivalent rollouts or wall-clock seconds, per controller

    def validate(self) -> "Budget":
        if self.unit not in UNITS:
            raise ValueError(f"budget unit must be one of {list(UNITS)}, got {self.unit!r}")
        if not (isinstance(self.amount, (int, float)) and math.isfinite(self.amount) and self.amount > 0):
            flag = "--budget-rollouts" if self.unit == "rollouts" else "--budget-seconds"
            raise ValueError(f"{flag} must be a finite number > 0, got {self.amount!r}")
        return self


def timed(fn: Callable, *args, repeats: int = 3) -> float:
    """Shortest wall time (s) of ``repeats`` calls of fn(*args) after one untimed call
    (compilation): on a shared machine the least disturbed call is the best estimate of the cost."""
    import jax

    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.min(ts))


def measure(obj, u0, popsize: int, repeats: int = 3) -> dict:
    """Measured costs of one controller's objective on its training batch (after compiling):
    t_value (forward), t_grad (value_and_grad), t_pop (one CMA-ES population), ratio ρ."""
    import jax.numpy as jnp

    u0 = jnp.asarray(u0)
    t0 = time.perf_counter()
    obj.value(u0)[0].block_until_ready()
    obj.value_and_grad(u0)[1].block_until_ready()
    U = jnp.tile(u0[None, :], (popsize, 1))
    obj.population_value(U).block_until_ready()
    compile_s = time.perf_counter() - t0
    t_value = timed(lambda u: obj.value(u)[0], u0, repeats=repeats)
    t_grad = timed(lambda u: obj.value_and_grad(u)[1], u0, repeats=repeats)
    t_pop = timed(obj.population_value, U, repeats=repeats)
    return {"t_value_s": t_value, "t_grad_s": t_grad, "t_pop_s": t_pop, "ratio": t_grad / t_value,
            "compile_s": compile_s}


def plan(budget: Budget, batch: int, popsize: int, ratio: float, cost: dict, start_cost: float) -> dict:
    """Adam steps and CMA-ES generations that fit each half of what is left after the start.

    cost: ``measure``'s times (seconds mode); start_cost: rollouts or seconds already spent on
    the start-point evaluations. ValueError when a half cannot pay for one step or generation.
    """
    left = budget.amount - start_cost
    half = left / 2.0
    if budget.unit == "rollouts":
        step, gen = batch * ratio, popsize * batch
    else:
        step, gen = cost["t_grad_s"], cost["t_pop_s"]
    steps, gens = int(math.floor(half / step)) if half > 0 else 0, int(math.floor(half / gen)) if half > 0 else 0
    if steps < 1 or gens < 1:
        flag = "--budget-rollouts" if budget.unit == "rollouts" else "--budget-seconds"
        need = start_cost + 2 * max(step, gen)
        raise ValueError(f"{flag} {budget.amount:g} is too small: the start costs {start_cost:.4g} and one Adam "
                         f"step {step:.4g}, one CMA-ES generation {gen:.4g} {budget.unit}; give at least "
                         f"{math.ceil(need)}")
    return {"half": half, "adam_steps": steps, "cmaes_generations": gens, "adam_step_cost": step,
            "cmaes_generation_cost": gen}


def adam_rollouts(steps: int, batch: int, ratio: float) -> float:
    """Forward-equivalent rollouts charged for ``steps`` Adam steps."""
    return steps * batch * ratio


def cmaes_rollouts(generations: int, popsize: int, batch: int) -> int:
    """Rollouts of ``generations`` CMA-ES generations (each candidate is one forward batch)."""
    return generations * popsize * batch


class Deadline(Exception):
    """Raised by a metered population function once its wall-clock share is spent."""


class MeteredPopulation:
    """Wraps ``population_value``: counts generations and seconds, keeps the best candidate
    seen (so a generation cut by the deadline still leaves a measured best point), and
    raises ``Deadline`` once ``max_seconds`` (if given) has been used."""

    def __init__(self, fn: Callable, max_seconds: float | None = None):
        self.fn, self.max_seconds = fn, max_seconds
        self.generations, self.t_start = 0, None
        self.best_u, self.best = None, math.inf

    @property
    def seconds(self) -> float:
        """Wall time since the first population was scored (ask/tell included)."""
        return 0.0 if self.t_start is None else time.perf_counter() - self.t_start

    def __call__(self, U):
        if self.t_start is None:
            self.t_start = time.perf_counter()
        elif self.max_seconds is not None and self.seconds >= self.max_seconds:
            raise Deadline()
        vals = np.asarray(self.fn(U), float)
        self.generations += 1
        v = np.where(np.isfinite(vals), vals, 1e30)
        i = int(np.argmin(v))
        if v[i] < self.best:
            self.best, self.best_u = float(v[i]), np.asarray(U)[i].copy()
        return vals
