"""Constraints and the selection rule: which validated point a tuning job returns.

A validated point (the start, an Adam iterate, a CMA-ES candidate) has its validation loss and
a summary of its runs on the validation set (``summarize``). The constraints (``Constraints``)
are judged on that summary, each as a relative excess over its limit:

    diverged     runs that diverged                          <= max_diverged (0)
    f1           share of runs with a sample outside F1      <= max_f1_runs
    inner        (ANFC) share of runs outside one of F2..F4  <= max_inner_runs
    saturation   mean share of samples at the torque limit   <= max_saturated
    effort       mean TV(u) (N·m)                            <= the effort budget

The effort budget is ``effort_factor`` × the mean TV(u) of the preset as given on the validation
set when that preset is usable (no divergence, saturation within its limit), else
``ref_effort_factor`` × the mean torque activity the references need on the rigid-body model
(``data.tv_reference``). The same constraints enter the loss as penalties (barrier,
saturation, budget, diverged), so the optimiser is pulled toward them; here they decide.

Order (``key``): a feasible point beats every infeasible one; among feasible points the lower
validation loss wins; among infeasible ones the smaller total excess, then the loss. The start
is always a candidate, so the returned point is never worse than the start in this order.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Optional

import numpy as np

NAMES = ("diverged", "f1", "inner", "saturation", "effort")


@dataclasses.dataclass(frozen=True)
class Constraints:
    max_diverged: int = 0  # diverged validation runs
    max_f1_runs: float = 0.02  # share of runs with any sample outside F1
    max_inner_runs: float = 0.02  # share of runs outside one of F2..F4 (controllers with own funnels)
    max_saturated: float = 0.001  # mean share of samples at the torque limit
    effort_factor: float = 1.4  # effort budget: × the preset's mean TV(u) on the validation set (1.4: a
    # margin for new cases; measured held-out/validation TV ratios of the selected points 1.00-1.02)
    ref_effort_factor: float = 3.0  # ... or × the rigid-body reference's, when the preset is unusable

    def replace(self, **kw) -> "Constraints":
        return dataclasses.replace(self, **kw)


def _num(x) -> Optional[float]:
    x = float(x)
    return x if math.isfinite(x) else None


def summarize(loss: float, runs: dict, own_funnel: bool) -> dict:
    """The validation record of one point from ``Objective.evaluate``'s per-run figures."""
    div = np.asarray(runs["diverged"]) > 0
    viol = np.asarray(runs["viol"])
    ok = ~div
    mean_ok = lambda k: _num(np.mean(np.asarray(runs[k])[ok])) if ok.any() else None
    after = np.asarray(runs["max_abs_e1_after"])[ok]
    after = after[np.isfinite(after)]
    return {
        "loss": _num(loss),
        "n_runs": int(div.size),
        "diverged": int(div.sum()),
        "f1_runs": float(np.mean((viol[:, 0] > 0) | div)),
        "inner_runs": float(np.mean(np.any(viol[:, 1:] > 0, axis=1) | div)) if own_funnel else None,
        "saturated_share_mean": mean_ok("saturated_share"),
        "tv_u_mean": mean_ok("tv_u"),
        "tv_ref_mean": _num(np.mean(np.asarray(runs["tv_ref"]))),
        "max_abs_e1_after_p95": _num(np.percentile(after, 95)) if after.size else None,
        "max_abs_e1_after_p50": _num(np.percentile(after, 50)) if after.size else None,
    }


def effort_budget(preset_summary: dict, c: Constraints) -> tuple[float, str]:
    """(mean TV(u) budget in N·m, what it is relative to)."""
    usable = (preset_summary["diverged"] == 0 and preset_summary["tv_u_mean"] is not None
              and (preset_summary["saturated_share_mean"] or 0.0) <= c.max_saturated)
    if usable:
        return c.effort_factor * preset_summary["tv_u_mean"], f"{c.effort_factor:g} x the preset's TV(u)"
    return c.ref_effort_factor * preset_summary["tv_ref_mean"], \
        f"{c.ref_effort_factor:g} x the rigid-body reference's TV (the preset as given is not usable)"


def assess(summary: dict, c: Constraints, budget: float) -> dict:
    """{name: relative excess over the limit (0 = met)} and the names violated / active
    (within 10 % of the limit)."""
    n = max(summary["n_runs"], 1)
    values = {"diverged": (summary["diverged"], c.max_diverged, 1.0 / n),
              "f1": (summary["f1_runs"], c.max_f1_runs, 1.0 / n),
              "saturation": (summary["saturated_share_mean"] or 0.0, c.max_saturated, 1e-3),
              "effort": (summary["tv_u_mean"] if summary["tv_u_mean"] is not None else math.inf, budget, 0.0)}
    if summary.get("inner_runs") is not None:
        values["inner"] = (summary["inner_runs"], c.max_inner_runs, 1.0 / n)
    excess, active = {}, []
    for name, (v, lim, unit) in values.items():
        scale = max(abs(lim), unit, 1e-12)
        ex = max(0.0, (v - lim) / scale) if math.isfinite(v) else 1e6
        if name == "diverged" and summary["diverged"] > c.max_diverged:
            ex += 1e3  # divergence outranks every other excess
        excess[name] = ex
        if ex > 0 or (lim > 0 and v >= 0.9 * lim):
            active.append(name)
    return {"excess": excess, "violated": [k for k, v in excess.items() if v > 0], "active": active,
            "feasible": not any(v > 0 for v in excess.values()), "limits": {k: v[1] for k, v in values.items()}}


def key(summary: dict, verdict: dict) -> tuple:
    """Sort key: smaller is better (feasible first, then validation loss)."""
    loss = summary["loss"] if summary["loss"] is not None else math.inf
    if verdict["feasible"]:
        return (0, 0.0, loss)
    return (1, float(sum(verdict["excess"].values())), loss)


def better(a: dict, b: Optional[dict]) -> bool:
    """Whether validated record a (with 'key') is strictly better than b (None: nothing yet)."""
    return b is None or tuple(a["key"]) < tuple(b["key"])
