"""Feasibility of a reference on a plant: the peak torque the rigid-body model needs.

With the two shafts taken as one rigid body (backlash closed, shaft stiff),

    u_req = max_t |(J_m + J_l)·ẍ_d(t) + (b_m + b_l)·ẋ_d(t)| + F_c,m + F_c,l     (N·m)

is the torque a perfect tracker would have to apply at the worst instant, before any error
correction; u_req / u_max > 1 means no controller can track the reference exactly within the
torque limit. Derivatives are exact (forward-mode AD of ``references.value``), the maximum is
taken on a grid of ``families.GRID_DT`` over [0, horizon].

``scale_to_demand`` scales references so that u_req is a chosen multiple D of u_max (the torque
demand axis of ``anfc compare --demand``): the motion part scales with the amplitude, the friction
part does not, so the factor is (D·u_max − F_c,m − F_c,l) / peak of the unscaled motion torque.
"""
from __future__ import annotations

import numpy as np

from .families import peak_table


DEMAND_ROUND = 1e9  # the demand scale is floored to 1e-9: float noise of the peak search stays out of the runs


def _motion_peak(refs, plants, horizon: float) -> np.ndarray:
    """max_t |(J_m + J_l)·ẍ_d + (b_m + b_l)·ẋ_d| of each stacked reference on the matching stacked plant."""
    f = lambda name: np.asarray(getattr(plants, name), float)
    return peak_table(refs, horizon, f("J_m") + f("J_l"), f("b_m") + f("b_l"))[:, 2]


def required_torque(refs, plants, horizon: float) -> np.ndarray:
    """u_req (N·m) of each stacked reference on the matching stacked truth plant."""
    return _motion_peak(refs, plants, horizon) + np.asarray(plants.Fc_m, float) + np.asarray(plants.Fc_l, float)


def scale_to_demand(refs, plants, horizon: float, demand: float, where: str = "--demand"):
    """(refs scaled so that u_req = demand·u_max on each matching truth plant, the scale factors).

    Every moving part (sines, chirp, moves and the offset) is multiplied by one factor per reference,
    up or down. ValueError if the friction alone needs more than demand·u_max, or a reference does
    not move (no motion torque to scale)."""
    if not (isinstance(demand, (int, float)) and np.isfinite(demand) and demand > 0):
        raise ValueError(f"{where} must be a number > 0, got {demand!r}")
    peak = _motion_peak(refs, plants, horizon)
    friction = np.asarray(plants.Fc_m, float) + np.asarray(plants.Fc_l, float)
    u_max = np.broadcast_to(np.asarray(plants.u_max, float), friction.shape)
    target = float(demand) * u_max - friction
    if np.any(target <= 0):
        j = int(np.argmax(target <= 0))
        raise ValueError(f"{where} must exceed the friction share (F_c,m + F_c,l)/u_max = "
                         f"{friction[j] / u_max[j]:.4g} of the plant, got {demand!r}")
    if np.any(~(peak > 0)):
        raise ValueError(f"{where}: reference {int(np.argmax(~(peak > 0)))} does not move; nothing to scale")
    s = np.floor(target / peak * DEMAND_ROUND) / DEMAND_ROUND
    scaled = refs._replace(amp=refs.amp * s[:, None], chirp_amp=refs.chirp_amp * s,
                           move_dx=refs.move_dx * s[:, None], offset=refs.offset * s)
    return scaled, s
