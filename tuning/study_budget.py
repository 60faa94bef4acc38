"""The tuning budget of ``anfc study``, counted the same way for every controller.

Two units:

* ``rollouts``: forward-equivalent closed-loop rollouts of one case over the training horizon.
  A forward evaluation of B cases costs B; one Adam step (``value_and_grad`` on a minibatch)
  costs B·ρ, where ρ = t(value_and_grad) / t(value) is *measured* once per controller on its
  own training minibatch after compilation (shortest of a few calls); a CMA-ES generation of
  P candidates costs P·B; one validation of N_val cases over T_val costs N_val·T_val/T_train.
* ``seconds``: wall-clock seconds of optimisation on this machine, turned into steps and
  generations from the measured time of one step, one generation and one validation (so the
  run itself is deterministic and resumable; compilation excluded,
  it is paid once and does not grow with the budget; it is reported apart).

Every controller gets the same budget. The start phase (the validations of the preset and of
the model-based starts, and the global CMA-ES stage when the start diverges or saturates) is
charged first; the rest is split in two equal halves, one for Adam and one for CMA-ES (each
with its validations), and the controller keeps the best validated point of all of them. So
a controller never spends more than the budget in total, and both optimisers see the same
share of it for every controller.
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


def measure(obj, u0, cases, popsize: int, repeats: int = 3) -> dict:
    """Measured costs of one controller's objective on one training minibatch (after compiling):
    t_value (forward), t_grad (value_and_grad), t_pop (one CMA-ES population), ratio ρ."""
    import jax.numpy as jnp

    u0 = jnp.asarray(u0)
    t0 = time.perf_counter()
    obj.value(u0, cases)[0].block_until_ready()
    obj.value_and_grad(u0, cases)[1].block_until_ready()
    U = jnp.tile(u0[None, :], (popsize, 1))
    obj.population_value(U, cases).block_until_ready()
    compile_s = time.perf_counter() - t0
    t_value = timed(lambda u: obj.value(u, cases)[0], u0, repeats=repeats)
    t_grad = timed(lambda u: obj.value_and_grad(u, cases)[1], u0, repeats=repeats)
    t_pop = timed(lambda U: obj.population_value(U, cases), U, repeats=repeats)
    return {"t_value_s": t_value, "t_grad_s": t_grad, "t_pop_s": t_pop, "ratio": t_grad / t_value,
            "compile_s": compile_s}


def _fit(half: float, unit_cost: float, val_cost: float, val_every: int, per_validation: int) -> int:
    """The most steps n with n·unit_cost + ceil(n/val_every)·per_validation·val_cost <= half."""
    if half <= 0:
        return 0
    n = int(math.floor(half / (unit_cost + per_validation * val_cost / val_every)))
    while n > 0 and n * unit_cost + math.ceil(n / val_every) * per_validation * val_cost > half:
        n -= 1
    return max(n, 0)


def plan(budget: Budget, batch: int, popsize: int, ratio: float, cost: dict, spent: dict, val_cost: float,
         val_every: int) -> dict:
    """Adam steps and CMA-ES generations that fit each half of what is left after the start phase.

    Every unit is a forward training rollout (one case over the training horizon): an Adam step
    costs batch·ρ, a CMA-ES generation popsize·batch, a validation ``val_cost`` (one after every
    ``val_every`` steps; CMA-ES validates its mean and its generation best). ``spent``: rollouts
    ("start_and_global") and seconds ("seconds") already used. In seconds mode the costs are the
    measured times (``cost``: measure's). ValueError when a half cannot pay for one step."""
    if budget.unit == "rollouts":
        left = budget.amount - spent["start_and_global"]
        step, gen, val = batch * ratio, popsize * batch, val_cost
    else:
        left = budget.amount - spent["seconds"]
        per_rollout = cost["t_value_s"] / max(batch, 1)
        step, gen, val = cost["t_grad_s"], cost["t_pop_s"], val_cost * per_rollout
    half = left / 2.0
    steps, gens = _fit(half, step, val, val_every, 1), _fit(half, gen, val, val_every, 2)
    if steps < 1 or gens < 1:
        flag = "--budget-rollouts" if budget.unit == "rollouts" else "--budget-seconds"
        spent_here = spent["start_and_global"] if budget.unit == "rollouts" else spent["seconds"]
        need = spent_here + 2 * (max(step, gen) + 2 * val)
        raise ValueError(f"{flag} {budget.amount:g} is too small: the start phase cost {spent_here:.4g} and one "
                         f"Adam step {step:.4g}, one CMA-ES generation {gen:.4g}, one validation {val:.4g} "
                         f"{budget.unit}; give at least {math.ceil(need)}")
    return {"half": half, "adam_steps": steps, "cmaes_generations": gens, "adam_step_cost": step,
            "cmaes_generation_cost": gen, "validation_cost": val}


def adam_rollouts(steps: int, batch: int, ratio: float) -> float:
    """Forward-equivalent rollouts charged for ``steps`` Adam steps."""
    return steps * batch * ratio


def cmaes_rollouts(generations: int, popsize: int, batch: int) -> int:
    """Rollouts of ``generations`` CMA-ES generations (each candidate is one forward batch)."""
    return generations * popsize * batch
