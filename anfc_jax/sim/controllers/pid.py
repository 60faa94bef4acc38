"""PID on the load angle with clamping anti-windup (the paper's baseline)."""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from ..params import PIDParams, SimConfig
from .base import Controller, Info, Measurement


class PIDState(NamedTuple):
    integ: Any  # rad·s, ∫e dt


def _pid_law(p: PIDParams, s: PIDState, meas: Measurement):
    e = meas.xd - meas.x[0]
    edot = meas.xd_dot - meas.x[1]
    return e, edot, p.kp * e + p.ki * s.integ + p.kd * edot


def _pid_init(p: PIDParams, meas: Measurement, cfg: SimConfig) -> PIDState:
    return PIDState(jnp.zeros((), jnp.result_type(meas.x)))


def _pid_step(p: PIDParams, s: PIDState, meas: Measurement, cfg: SimConfig):
    e, edot, u = _pid_law(p, s, meas)
    # clamping anti-windup: freeze the integrator while saturated and pushing further out
    windup = (jnp.abs(u) > meas.u_max) & (e * u > 0)
    integ = jnp.where(windup, s.integ, s.integ + cfg.h * e)
    zero = jnp.zeros_like(e)
    return PIDState(integ), u, Info(jnp.stack([-e, -edot, zero, zero]), jnp.stack([zero, zero]))


PID = Controller("pid", _pid_init, _pid_step)
