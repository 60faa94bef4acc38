"""What every controller shares: the measurement it sees, the diagnostics it returns, and the
pair of pure functions ``init`` / ``step`` it is made of (SPEC §4).

Every gain is in the explicit ``params`` pytree argument; the static ``SimConfig`` holds
only structure (sample time, gain form, recovery on/off). A controller step sees the
measurement at sample t_k, returns the torque command for [t_k, t_k+1) and its new state
(CTDs, reservoir and adaptive weights already advanced to t_k+1).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple


class Measurement(NamedTuple):
    t: Any  # s
    x: Any  # (4,) [θl, θ̇l, θm, θ̇m]
    xd: Any  # rad, reference
    xd_dot: Any  # rad/s, exact reference derivative
    u_max: Any  # N·m, actuator limit (for anti-windup)
    xd_ddot: Any = None  # rad/s², exact second reference derivative (None: not computed by the loop)
    ahead: Any = None  # (ẋ_d, ẍ_d) at t + params.brake_ahead (DSC braking budget, §4f; None: not computed)


class Info(NamedTuple):
    e: Any  # (4,) error surfaces e1..e4 (e1 = x1 − x_d for every controller)
    wnorm: Any  # (2,) ‖Ŵ1‖, ‖Ŵ2‖


class Controller(NamedTuple):
    name: str
    init: Callable  # (params, meas, cfg) -> state
    step: Callable  # (params, state, meas, cfg) -> (state, u_cmd, Info)
