"""The tuning loss: per-sample terms of the closed-loop record, summed to a few parts.

Per sample (record fields e, F, u, diverged):

    barrier_i = s·softplus((|e_i|/F_i − onset)/s)      onset = 0.9, s = 0.05 (SPEC §8)
    track     = e1²  (RMS, normalised by φ∞1 of the *start*)  or |e1| (IAE)
    effort    = (u/u_max)²,  smooth = ((u_k − u_{k−1})/u_max)²·(1/h²)·h_ref²  (h_ref = 1 ms)
    chatter   = |u_k − u_{k−1}|/u_max per h_ref (a smoothed absolute value): the total variation
                of the torque, linear in |Δu|, so a loop that chatters between the limits under
                quantised speeds pays ≈ 0.06 per unit weight where a smooth one pays ≈ 0.001;
                the squared ``smooth`` term alone barely sees it (≈ 4e-6 at its weight)
    diverged  = 1 after the loop is flagged divergent

The barrier is ≈ 0 well inside the funnel, grows linearly (finite value and slope) after
a violation, and never sees a power at 0 or a clip. After divergence the state is frozen
(finite), the barrier and tracking terms take fixed values (1 per surface and
div_error/φ∞1) so a run that diverges earlier always costs more, but those samples carry
no gradient.

The tracking funnel F1 is the user's specification: surface 1's barrier and the tracking
normalisation use the spec funnel and the *start* φ∞1, never a tuned one, so widening the
funnel cannot lower the loss. Inner funnels F2..F4 are design parameters: when tuned,
their barrier uses the tuned funnel and ``width``·Σ max(log(φ∞_i/φ∞_i(start)), 0)² is
added: widening costs, narrowing is neither rewarded nor penalised (a symmetric log term
was tried first; its reward for narrowing drove inner funnels so tight that the tuned loop
chattered and left F2..F4, see docs/tuning.md).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

PARTS = ("barrier", "track", "effort", "smooth", "chatter", "diverged", "width")  # loss parts = weight names


@dataclasses.dataclass(frozen=True)
class LossConfig:
    barrier: float = 10.0  # weight of the mean funnel barrier
    track: float = 1.0  # weight of tracking / φ∞1
    effort: float = 1e-3  # weight of mean (u/u_max)²
    smooth: float = 1e-3  # weight of mean (Δu/u_max)² per ms
    chatter: float = 1.0  # weight of mean |Δu|/u_max per ms (total variation of u)
    diverged: float = 100.0  # weight of the diverged fraction of the horizon
    width: float = 1.0  # weight of Σ max(log(φ∞_i/φ∞_i,start), 0)² over tuned funnel widths
    tracking: str = "rms"  # "rms" | "iae"
    surfaces: tuple = (1.0, 1.0, 1.0, 1.0)  # barrier weight per error surface (0 = off)
    onset: float = 0.9  # barrier starts at |e|/F = onset
    softness: float = 0.05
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
    """Running sums of the per-sample terms (one run)."""

    n: jnp.ndarray
    barrier: jnp.ndarray  # (4,)
    track: jnp.ndarray
    effort: jnp.ndarray
    smooth: jnp.ndarray
    diverged: jnp.ndarray
    u_prev: jnp.ndarray
    chatter: jnp.ndarray


def acc_init(dtype) -> Acc:
    z = jnp.zeros((), dtype)
    return Acc(z, jnp.zeros((4,), dtype), z, z, z, z, z, z)


CHATTER_EPS = 1e-3  # × u_max: below this |Δu| the absolute value is rounded (finite gradient at 0)


def barrier(e, F, lc: LossConfig):
    return lc.softness * jax.nn.softplus((jnp.abs(e) / F - lc.onset) / lc.softness)


def acc_update(acc: Acc, e, F, F1_spec, u, div, u_max, phiinf1, div_error, h, lc: LossConfig) -> Acc:
    """Add one sample. e, F: (4,) error surfaces and their funnels (F[0] is ignored: the spec
    F1_spec is used for surface 1); div: diverged at or before this sample."""
    Fb = F.at[0].set(F1_spec)
    b = barrier(e, Fb, lc)
    if lc.tracking == "rms":
        tr = jnp.square(e[0] / phiinf1)
        tr_div = (div_error / phiinf1) ** 2
    else:
        tr = jnp.abs(e[0]) / phiinf1
        tr_div = div_error / phiinf1
    du = jnp.where(acc.n > 0, u - acc.u_prev, 0.0) * (1e-3 / h)
    d = div.astype(e.dtype)
    return Acc(
        n=acc.n + 1,
        barrier=acc.barrier + jnp.where(div, 1.0, b),
        track=acc.track + jnp.where(div, tr_div, tr),
        effort=acc.effort + jnp.square(u / u_max),
        smooth=acc.smooth + jnp.square(du / u_max),
        diverged=acc.diverged + d,
        u_prev=u,
        chatter=acc.chatter + (jnp.sqrt(jnp.square(du / u_max) + CHATTER_EPS ** 2) - CHATTER_EPS),
    )


def finish(acc: Acc, lc: LossConfig) -> dict:
    """Weighted parts of one run (the width part is added by the caller)."""
    n = jnp.maximum(acc.n, 1.0)
    sw = jnp.asarray(lc.surfaces, acc.barrier.dtype)
    track = acc.track / n
    if lc.tracking == "rms":
        track = jnp.sqrt(track + 1e-12)
    return {
        "barrier": lc.barrier * jnp.sum(sw * acc.barrier / n[..., None], axis=-1) / max(sum(lc.surfaces), 1e-12),
        "track": lc.track * track,
        "effort": lc.effort * acc.effort / n,
        "smooth": lc.smooth * acc.smooth / n,
        "chatter": lc.chatter * acc.chatter / n,
        "diverged": lc.diverged * acc.diverged / n,
    }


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
