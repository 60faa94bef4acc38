"""Feasibility of a reference on a plant: the peak torque the rigid-body model needs.

With the two shafts taken as one rigid body (backlash closed, shaft stiff),

    u_req = max_t |(J_m + J_l)·ẍ_d(t) + (b_m + b_l)·ẋ_d(t)| + F_c,m + F_c,l     (N·m)

is the torque a perfect tracker would have to apply at the worst instant, before any error
correction; u_req / u_max > 1 means no controller can track the reference exactly within the
torque limit. Derivatives are exact (forward-mode AD of ``references.value``), the maximum is
taken on a grid of ``families.GRID_DT`` over [0, horizon].
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..sim import references
from .families import GRID_DT, PEAK_BLOCK


def _peak_torque(ref, J, b, ts):
    d1 = lambda t: jax.jvp(lambda tt: references.value(ref, tt), (t,), (jnp.ones_like(t),))[1]
    d2 = lambda t: jax.jvp(d1, (t,), (jnp.ones_like(t),))[1]
    return jnp.max(jnp.abs(J * jax.vmap(d2)(ts) + b * jax.vmap(d1)(ts)))


@jax.jit
def _batched(refs, J, b, ts):
    return jax.lax.map(lambda a: _peak_torque(a[0], a[1], a[2], ts), (refs, J, b), batch_size=PEAK_BLOCK)


def required_torque(refs, plants, horizon: float) -> np.ndarray:
    """u_req (N·m) of each stacked reference on the matching stacked truth plant."""
    ts = jnp.linspace(0.0, horizon, int(np.ceil(horizon / GRID_DT)) + 1)
    f = lambda name: jnp.asarray(np.asarray(getattr(plants, name), float))
    peak = _batched(refs, f("J_m") + f("J_l"), f("b_m") + f("b_l"), ts)
    return np.asarray(peak) + np.asarray(plants.Fc_m, float) + np.asarray(plants.Fc_l, float)
