"""The tuning loss: per-sample terms summed inside the scan, then one number per run that
orders outcomes, and the batch reduction.

Per live sample (before the run diverged; ``o`` = the closed loop's step output):

    barrier_i  = s·softplus((|e_i|/F_i − onset)/s)       onset = 0.9, s = 0.05 (SPEC §8)
    track      = (e1/φ∞1)²  (RMS)  or |e1|/φ∞1 (IAE);  φ∞1 of the *start*
    effort     = (u/u_max)²
    smooth     = (Δu/u_max)² per ms
    chatter    = |Δu|/u_max per ms (smoothed |·|): the torque's total variation
    saturation = s_u·softplus((|u_cmd|/u_max − 1)/s_u), s_u = 0.02: the command beyond the limit
    tv         = |Δu| in N·m (the exact value; the slope of the rounded |·|), for the effort budget

Per run, the bounded parts are means over the live samples, weighted and summed to ``raw``.
Then the run's loss orders outcomes (issue 15):

    bounded run:   S = raw/(1 + raw/cap)                       in [0, cap)
    diverged run:  cap + W·lost + (W/(2n))·S/cap               lost = share of the n samples
                                                               after the divergence, W = ``diverged``

The batch adds the effort budget, ``budget``·max(ΣTV/(0.9·Σbudget) − 1, 0)² over its runs
(``Cases.tv_budget``: ratio·tv_ref + floor per run, set from the effort constraint): a batch
penalty, like the constraint it mirrors (the mean TV(u) of the validation runs), so a run with
little reference activity and a sensor-noise floor of torque activity cannot dominate it.

So **any diverged run costs more than any bounded run**, and a run that diverges later always
costs less than one that diverges sooner (one sample more alive lowers the loss by W/n, the
pre-divergence part adds less than W/(2n)). Once a run has diverged nothing of it counts any
more (no effort or chatter of a frozen loop). The gradient of a diverged run is that of S
(its live part: how far the errors grew before it diverged); the value is the ordered one
(``S + stop_gradient(ordered − S)``), so value-based searches (CMA-ES, validation) see the
order and Adam still gets a slope out of divergence.

The tracking funnel F1 is the user's specification: surface 1's barrier and the tracking
normalisation use the spec funnel and the *start* φ∞1, never a tuned one, so widening the
funnel cannot lower the loss. Inner funnels F2..F4 are design parameters (ANFC): their
barrier uses the tuned funnel and ``width``·Σ max(log(φ∞_i/φ∞_i(start)), 0)² is added by the
objective. The scan also counts what the constraints of the selection need
(``select.py``): samples outside each funnel, saturated samples, the torque's total
variation and max|e1| after the transient.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

PARTS = ("barrier", "track", "effort", "smooth", "chatter", "saturation", "budget", "diverged",
         "width")  # loss parts = weight names


@dataclasses.dataclass(frozen=True)
class LossConfig:
    barrier: float = 10.0  # weight of the mean funnel barrier
    track: float = 1.0  # weight of tracking / φ∞1
    effort: float = 1e-3  # weight of mean (u/u_max)²
    smooth: float = 1e-3  # weight of mean (Δu/u_max)² per ms
    chatter: float = 1.0  # weight of mean |Δu|/u_max per ms (total variation of u)
    saturation: float = 10.0  # weight of the mean commanded torque beyond u_max (share of u_max)
    budget: float = 100.0  # weight of max(ΣTV(u)/(onset·Σbudget) − 1, 0)² over the batch
    diverged: float = 100.0  # W: a diverged run costs cap + W·(share of the horizon lost)
    width: float = 1.0  # weight of Σ max(log(φ∞_i/φ∞_i,start), 0)² over tuned funnel widths
    tracking: str = "rms"  # "rms" | "iae"
    surfaces: tuple = (1.0, 1.0, 1.0, 1.0)  # barrier weight per error surface (0 = off)
    onset: float = 0.9  # barrier starts at |e|/F = onset
    softness: float = 0.05
    cap: float = 100.0  # a bounded run's loss stays below cap; a diverged one costs at least cap
    aggregate: str = "mean"  # over the batch: "mean" | "cvar" | "worst"
    cvar_alpha: float = 0.25  # fraction of worst runs averaged by "cvar"

    def replace(self, **kw) -> "LossConfig":
        return dataclasses.replace(self, **kw)


def parse_weights(text: str | None, base: LossConfig) -> LossConfig:
    """'barrier=10,track=1' -> LossConfig with those weights."""
    if not text:
        return base
    kw = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"--weights: expected NAME=VALUE, got {item!r}")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in PARTS:
            raise ValueError(f"--weights: unknown weight {k!r}; allowed: {list(PARTS)}")
        try:
            f = float(v)
        except ValueError:
            raise ValueError(f"--weights: {k} must be a number, got {v!r}") from None
        if not (f >= 0 and f < float("inf")):
            raise ValueError(f"--weights: {k} must be a finite number >= 0, got {v!r}")
        kw[k] = f
    return base.replace(**kw)


class Acc(NamedTuple):
    """Running sums of one run (live samples only, except ``n``)."""

    n: jnp.ndarray  # samples
    n_live: jnp.ndarray  # samples before divergence
    barrier: jnp.ndarray  # (4,)
    track: jnp.ndarray
    effort: jnp.ndarray
    smooth: jnp.ndarray
    chatter: jnp.ndarray
    saturation: jnp.ndarray
    tv: jnp.ndarray  # N·m, Σ |Δu| (total variation of the applied torque)
    viol: jnp.ndarray  # (4,) samples with |e_i| >= F_i (F1 = the spec)
    n_sat: jnp.ndarray  # samples with |u| >= u_max (applied torque)
    max_e1_after: jnp.ndarray  # rad, max |e1| at t >= transient
    u_prev: jnp.ndarray


def acc_init(dtype) -> Acc:
    z = jnp.zeros((), dtype)
    z4 = jnp.zeros((4,), dtype)
    return Acc(z, z, z4, z, z, z, z, z, z, z4, z, z, z)


CHATTER_EPS = 1e-3  # × u_max: below this |Δu| the absolute value is rounded (finite gradient at 0)
SAT_SOFTNESS = 0.02  # share of u_max: width of the saturation penalty's knee


def barrier(e, F, lc: LossConfig):
    return lc.softness * jax.nn.softplus((jnp.abs(e) / F - lc.onset) / lc.softness)


def _sabs(x, eps):
    """|x| rounded below eps (finite slope at 0), 0 at 0."""
    return jnp.sqrt(jnp.square(x) + eps * eps) - eps


def _exact_abs(x, eps):
    """|x| in value, the slope of the rounded |x| (finite at 0) in the gradient."""
    r = _sabs(x, eps)
    return r + jax.lax.stop_gradient(jnp.abs(x) - r)


def acc_update(acc: Acc, e, F, F1_spec, u, u_cmd, div, after, u_max, phiinf1, h, lc: LossConfig) -> Acc:
    """Add one sample. e, F: (4,) error surfaces and their funnels (F[0] is replaced by the spec
    F1_spec); u: the applied torque, u_cmd: the command; div: diverged at or before this
    sample (then nothing is added); after: t >= transient."""
    Fb = F.at[0].set(F1_spec)
    live = ~div
    lf = live.astype(e.dtype)
    b = barrier(e, Fb, lc)
    tr = jnp.square(e[0] / phiinf1) if lc.tracking == "rms" else jnp.abs(e[0]) / phiinf1
    first = acc.n == 0
    du = jnp.where(first, 0.0, u - acc.u_prev)
    du_ms = du * (1e-3 / h)
    sat = SAT_SOFTNESS * jax.nn.softplus((jnp.abs(u_cmd) / u_max - 1.0) / SAT_SOFTNESS)
    keep = lambda total, x: total + jnp.where(live, x, 0.0)
    return Acc(
        n=acc.n + 1,
        n_live=acc.n_live + lf,
        barrier=keep(acc.barrier, b),
        track=keep(acc.track, tr),
        effort=keep(acc.effort, jnp.square(u / u_max)),
        smooth=keep(acc.smooth, jnp.square(du_ms / u_max)),
        chatter=keep(acc.chatter, _sabs(du_ms / u_max, CHATTER_EPS)),
        saturation=keep(acc.saturation, sat),
        tv=keep(acc.tv, _exact_abs(du, CHATTER_EPS * u_max)),
        viol=keep(acc.viol, (jnp.abs(e) >= Fb).astype(e.dtype)),
        n_sat=keep(acc.n_sat, (jnp.abs(u) >= u_max).astype(e.dtype)),
        max_e1_after=jnp.maximum(acc.max_e1_after, jnp.where(live & after, jnp.abs(e[0]), 0.0)),
        u_prev=u,
    )


def parts(acc: Acc, lc: LossConfig) -> dict:
    """Weighted bounded parts of one run (means over its live samples)."""
    n_live = jnp.maximum(acc.n_live, 1.0)
    mean = lambda x: x / n_live
    sw = jnp.asarray(lc.surfaces, acc.barrier.dtype)
    track = mean(acc.track)
    if lc.tracking == "rms":
        track = jnp.sqrt(track + 1e-12)
    return {
        "barrier": lc.barrier * jnp.sum(sw * mean(acc.barrier), axis=-1) / max(sum(lc.surfaces), 1e-12),
        "track": lc.track * track,
        "effort": lc.effort * mean(acc.effort),
        "smooth": lc.smooth * mean(acc.smooth),
        "chatter": lc.chatter * mean(acc.chatter),
        "saturation": lc.saturation * mean(acc.saturation),
    }


BOUNDED = ("barrier", "track", "effort", "smooth", "chatter", "saturation")


def budget_penalty(tv, tv_budget, lc: LossConfig):
    """``budget``·max(ΣTV/(onset·Σbudget) − 1, 0)² over a batch (inf budgets: 0). It starts at
    ``onset`` (0.9) of the budget, as the barrier starts at 0.9 of the funnel, so the loss's
    optimum lies inside the constraint the selection enforces."""
    total = lc.onset * jnp.sum(jnp.where(jnp.isfinite(tv_budget), tv_budget, 0.0))
    finite = jnp.all(jnp.isfinite(tv_budget))
    over = jnp.maximum(jnp.sum(tv) / jnp.where(finite & (total > 0), total, 1.0) - 1.0, 0.0)
    return jnp.where(finite & (total > 0), lc.budget * jnp.square(over), 0.0)


def run_loss(acc: Acc, lc: LossConfig):
    """(loss of one run, its parts, lost): the ordered loss of the module docstring."""
    p = parts(acc, lc)
    raw = sum(p[k] for k in BOUNDED)
    S = raw / (1.0 + raw / lc.cap)
    n = jnp.maximum(acc.n, 1.0)
    diverged = acc.n_live < acc.n  # counts of whole samples: exact (1 − n_live/n is not, once compiled)
    lost = jnp.where(diverged, (acc.n - acc.n_live) / n, 0.0)
    W = lc.diverged
    ordered = jnp.where(diverged, lc.cap + W * lost + (W / (2.0 * n)) * S / lc.cap, S)
    p["diverged"] = W * lost
    return S + jax.lax.stop_gradient(ordered - S), p, lost


def aggregate(values, lc: LossConfig):
    """Batch reduction of per-run losses: mean, CVaR_α (mean of the worst ⌈αB⌉) or worst."""
    if lc.aggregate == "mean":
        return jnp.mean(values)
    if lc.aggregate == "worst":
        return jnp.max(values)
    if lc.aggregate == "cvar":
        n = values.shape[0]
        k = max(1, int(-(-lc.cvar_alpha * n // 1)))
        return jnp.mean(jnp.sort(values)[n - k:])
    raise ValueError(f"--aggregate must be mean, cvar or worst, got {lc.aggregate!r}")
