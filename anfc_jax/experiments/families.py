"""Seeded reference families for batch comparisons, built on ``references.RefParams``.

Families (``FAMILIES``):

- ``sine``: one sine, period log-uniform in [2, 8] s, random phase;
- ``multisine``: 2–4 sines, periods log-uniform in [1.5, 10] s, random amplitudes and phases;
- ``p2p``: 2–6 smooth point-to-point moves (quintic, zero speed and acceleration at both
  ends) with dwells between them;
- ``chirp``: a linear chirp from f0 in [0.05, 0.2] Hz to f1 in [0.3, 1] Hz over the horizon;
- ``bandlimited``: a band-limited random signal, the sum of 8 sines with frequencies uniform
  below a cutoff in [0.2, 0.8] Hz, Gaussian amplitudes and uniform phases.

Every reference starts from rest, x_d(0) = ẋ_d(0) = 0: the oscillating part is multiplied by
the ramp-in of ``references`` (T_r = ``ramp`` > 0; 0 gives the raw form, for which only p2p
starts from rest) and moves start at t0 > 0. Derivatives stay exact (``references.value``
is a JAX function of t). Each reference is then scaled down, if needed, so that its peak
speed and acceleration over the horizon stay below ``V_MAX`` and ``A_MAX``: the default
plant then needs at most ≈ (b_m + b_l)·V_MAX + (J_m + J_l)·A_MAX + friction ≈ 19 N·m of the
30 N·m limit (the paper's 7·sin(2πt/4) needs 11 rad/s and 17 rad/s²).

Case i of a seed draws from ``numpy.random.default_rng([seed, 0, i])``, so a reference does
not depend on how a batch is chunked, and the same (seed, i) always gives the same signal.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..sim import references
from ..sim.references import RefParams
from .names import check_names

FAMILIES = ("sine", "multisine", "p2p", "chirp", "bandlimited")
V_MAX = 12.0  # rad/s, peak reference speed
A_MAX = 30.0  # rad/s², peak reference acceleration
X_MAX = 10.0  # rad, nominal peak amplitude before the feasibility scaling
GRID_DT = 2e-3  # s, grid on which peak speed and acceleration are measured


def check_families(names: Sequence[str]) -> tuple:
    return check_names("families", "reference family", names, FAMILIES)


def _loguniform(rng, lo, hi, size=None):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def _draw(family: str, rng: np.random.Generator, horizon: float, ramp: float) -> RefParams:
    """One unscaled reference of a family (amplitudes sized to X_MAX, scaled later)."""
    if family == "sine":
        P = _loguniform(rng, 2.0, 8.0)
        A = rng.uniform(0.3, 1.0) * X_MAX
        return references.make_ref([A], [P], [rng.uniform(0, 2 * np.pi)], ramp=ramp)
    if family == "multisine":
        n = int(rng.integers(2, 5))
        P = _loguniform(rng, 1.5, 10.0, n)
        A = rng.uniform(0.2, 1.0, n)
        A = A / A.sum() * rng.uniform(0.3, 1.0) * X_MAX
        return references.make_ref(A, P, rng.uniform(0, 2 * np.pi, n), ramp=ramp)
    if family == "p2p":
        n = int(rng.integers(2, 7))
        dur = rng.uniform(0.5, 2.0, n)
        dwell = rng.uniform(0.2, 1.5, n)
        span = dur.sum() + dwell.sum()
        fit = min(1.0, 0.9 * horizon / span)  # all moves end inside the horizon
        dur, dwell = dur * fit, dwell * fit
        t0 = 0.1 * horizon * fit + np.concatenate([[0.0], np.cumsum(dur + dwell)[:-1]])
        dx = rng.choice([-1.0, 1.0], n) * rng.uniform(0.1, 0.6, n) * X_MAX
        return references.make_ref(moves=np.stack([t0, dur, dx], axis=1), ramp=ramp)
    if family == "chirp":
        f0 = rng.uniform(0.05, 0.2)
        f1 = rng.uniform(0.3, 1.0)
        A = rng.uniform(0.3, 1.0) * X_MAX
        return references.make_ref(chirp=(A, f0, f1, horizon), ramp=ramp)
    if family == "bandlimited":
        fc = rng.uniform(0.2, 0.8)
        f = rng.uniform(0.02, fc, references.N_SINES)
        A = rng.standard_normal(references.N_SINES)
        A = A / np.sqrt(np.sum(A * A)) * rng.uniform(0.3, 1.0) * X_MAX
        return references.make_ref(A, 1.0 / f, rng.uniform(0, 2 * np.pi, references.N_SINES), ramp=ramp)
    raise ValueError(f"unknown reference family {family!r}; choose from {list(FAMILIES)}")


def _peaks(ref: RefParams, ts):
    """(max|ẋ_d|, max|ẍ_d|) on the grid ts, by nested forward-mode AD."""
    d1 = lambda t: jax.jvp(lambda tt: references.value(ref, tt), (t,), (jnp.ones_like(t),))[1]
    d2 = lambda t: jax.jvp(d1, (t,), (jnp.ones_like(t),))[1]
    return jnp.max(jnp.abs(jax.vmap(d1)(ts))), jnp.max(jnp.abs(jax.vmap(d2)(ts)))


PEAK_BLOCK = 16  # references per vectorised block of the peak search (bounds its memory)


@jax.jit
def _batched_peaks(refs, ts):
    # lax.map over blocks: memory ~ PEAK_BLOCK × len(ts) instead of the whole batch × len(ts)
    return jax.lax.map(lambda r: _peaks(r, ts), refs, batch_size=PEAK_BLOCK)


def peaks(refs: RefParams, horizon: float):
    """Peak speed and acceleration of a stacked batch of references over [0, horizon]."""
    ts = jnp.linspace(0.0, horizon, int(np.ceil(horizon / GRID_DT)) + 1)
    v, a = _batched_peaks(refs, ts)
    return np.asarray(v), np.asarray(a)


def family_of(i: int, families: Sequence[str]) -> str:
    """Case i cycles through the families (balanced counts)."""
    return families[i % len(families)]


def generate(indices, families: Sequence[str] = FAMILIES, seed: int = 0, horizon: float = 20.0,
             ramp: float = references.DEFAULT_RAMP) -> tuple[RefParams, list]:
    """Stacked references for case indices (and their family names), feasibility-scaled.

    Deterministic in (seed, i, families, horizon, ramp); independent of which other indices
    are generated with it.
    """
    families = check_families(families)
    if not horizon > 0:
        raise ValueError(f"horizon must be > 0, got {horizon!r}")
    if not ramp >= 0:
        raise ValueError(f"ramp must be >= 0 (0 = raw), got {ramp!r}")
    idx = [int(i) for i in indices]
    fams = [family_of(i, families) for i in idx]
    raw = [_draw(f, np.random.default_rng([int(seed), 0, i]), float(horizon), float(ramp))
           for i, f in zip(idx, fams)]
    refs = references.stack(raw)
    v, a = peaks(refs, float(horizon))
    s = np.minimum(1.0, np.minimum(V_MAX / np.maximum(v, 1e-300), A_MAX / np.maximum(a, 1e-300)))
    # round the scale so that tiny float differences in the peak search cannot leak into results
    s = np.floor(s * 1e6) / 1e6
    bs = s.reshape(-1)
    scaled = refs._replace(
        amp=refs.amp * bs[:, None], chirp_amp=refs.chirp_amp * bs,
        move_dx=refs.move_dx * bs[:, None], offset=refs.offset * bs)
    return scaled, fams


def generate_family(family: str, n: int, seed: int = 0, horizon: float = 20.0,
                    ramp: float = references.DEFAULT_RAMP) -> RefParams:
    """n references of one family (the cases of a single-family batch)."""
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    refs, _ = generate(range(n), (family,), seed, horizon, ramp)
    return refs
