"""PID on the load angle with clamping anti-windup (the paper's baseline), plus optional
reference feed-forward and a derivative filter (docs/derivation.md §4).

    u = kp·e + ki·∫e + kd·ė_f + kv·ẋ_d + ka·ẍ_d,   e = x_d − x1,  ė = ẋ_d − x2

The controller sees only the measurement (x_d and the exact ẋ_d at t_k), so ẍ_d is the
backward difference (ẋ_d(t_k) − ẋ_d(t_k−1))/h of the exact ẋ_d kept in the state (0 at the
first sample; it lags by h/2, an error of h/2·|x_d'''| ≈ 0.014 rad/s² on paper case 1).
ė_f is the backward-Euler first-order filter ė_f ← ė_f + h/(tau_d + h)·(ė − ė_f), started
at ė(0); tau_d = 0 uses ė itself. With kv = ka = tau_d = 0 the torque is bitwise the printed PID's.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from ..params import PIDParams, SimConfig
from .base import Controller, Info, Measurement


class PIDState(NamedTuple):
    integ: Any  # rad·s, ∫e dt
    edot_f: Any  # rad/s, filtered ė at the previous sample
    xd_dot: Any  # rad/s, exact ẋ_d at the previous sample


def _pid_law(p: PIDParams, s: PIDState, meas: Measurement, h):
    """(e, ė, ė_f, u) at sample t_k."""
    e = meas.xd - meas.x[0]
    edot = meas.xd_dot - meas.x[1]
    edot_f = jnp.where(p.tau_d > 0, s.edot_f + h / (p.tau_d + h) * (edot - s.edot_f), edot)
    xd_ddot = (meas.xd_dot - s.xd_dot) / h
    u = p.kp * e + p.ki * s.integ + p.kd * edot_f
    u = u + (p.kv * meas.xd_dot + p.ka * xd_ddot)
    return e, edot, edot_f, u


def _pid_init(p: PIDParams, meas: Measurement, cfg: SimConfig) -> PIDState:
    dtype = jnp.result_type(meas.x)
    edot0 = jnp.asarray(meas.xd_dot - meas.x[1], dtype)
    return PIDState(jnp.zeros((), dtype), edot0, jnp.asarray(meas.xd_dot, dtype))


def _pid_step(p: PIDParams, s: PIDState, meas: Measurement, cfg: SimConfig):
    e, edot, edot_f, u = _pid_law(p, s, meas, cfg.h)
    # clamping anti-windup on the total command (feed-forward included): freeze the integrator
    # while saturated and pushing further out
    windup = (jnp.abs(u) > meas.u_max) & (e * u > 0)
    integ = jnp.where(windup, s.integ, s.integ + cfg.h * e)
    zero = jnp.zeros_like(e)
    state = PIDState(integ, edot_f, jnp.asarray(meas.xd_dot, jnp.result_type(e)))
    return state, u, Info(jnp.stack([-e, -edot, zero, zero]), jnp.stack([zero, zero]))


PID = Controller("pid", _pid_init, _pid_step)
