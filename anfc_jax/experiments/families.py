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
speed and acceleration over the horizon stay below the servo's ``Limits``. For the paper's
servo (``PAPER_LIMITS``: 12 rad/s, 30 rad/s²) the default plant then needs at most
≈ (b_m + b_l)·12 + (J_m + J_l)·30 + friction ≈ 19 N·m of the 30 N·m limit (the paper's
7·sin(2πt/4) needs 11 rad/s and 17 rad/s²). ``servo_limits`` scales both limits to another
servo so that a reference asks the same share of its torque limit of the rigid-body model.

Case i of a seed draws from ``numpy.random.default_rng([seed, 0, i])``, so a reference does
not depend on how a batch is chunked, and the same (seed, i) always gives the same signal.
"""
from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..sim import references
from ..sim.params import ModelParams, PlantParams
from ..sim.references import RefParams
from ..sim.trees import batch_size, pad_rows
from .names import check_names

FAMILIES = ("sine", "multisine", "p2p", "chirp", "bandlimited")


class Limits(NamedTuple):
    """Peak reference speed and acceleration of a servo's cases."""

    v_max: float  # rad/s (inf: no limit)
    a_max: float  # rad/s²


PAPER_LIMITS = Limits(12.0, 30.0)  # the paper's servo (ModelParams(), u_max = 30 N·m)
V_MAX, A_MAX = PAPER_LIMITS  # rad/s, rad/s²: the paper servo's limits (kept for existing callers)
_PAPER_MODEL, _PAPER_U_MAX = ModelParams(), PlantParams().u_max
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


PEAK_BLOCK = 16  # references per call of the peak programs
PEAK_CHUNK = 2048  # grid points per call: one compiled shape for every batch size and horizon


def derivatives(ref: RefParams, ts):
    """(ẋ_d, ẍ_d) of one reference on the points ts, by nested forward-mode AD."""
    d1 = lambda t: jax.jvp(lambda tt: references.value(ref, tt), (t,), (jnp.ones_like(t),))[1]
    d2 = lambda t: jax.jvp(d1, (t,), (jnp.ones_like(t),))[1]
    return jax.vmap(d1)(ts), jax.vmap(d2)(ts)


@jax.jit
def _peak_block(refs, J, b, ts):
    """(PEAK_BLOCK, 3): max over ts of |ẋ_d|, |ẍ_d| and |J·ẍ_d + b·ẋ_d| of each reference."""
    def one(ref, J, b):
        v, a = derivatives(ref, ts)
        return jnp.max(jnp.abs(v)), jnp.max(jnp.abs(a)), jnp.max(jnp.abs(J * a + b * v))
    return jnp.stack(jax.vmap(one)(refs, J, b), axis=-1)


def peak_table(refs: RefParams, horizon: float, J=0.0, b=0.0) -> np.ndarray:
    """(B, 3) max over the grid of ``GRID_DT`` on [0, horizon] of |ẋ_d|, |ẍ_d| and |J·ẍ_d + b·ẋ_d|
    (J, b: scalars or one per reference) of a stacked batch of references.

    The batch runs in blocks of ``PEAK_BLOCK`` references and the grid in chunks of ``PEAK_CHUNK``
    points (both padded by repeating their last entry, which leaves a maximum unchanged), so one
    compiled program serves every batch size and horizon; the maxima are exact, the same as one
    program over the whole batch and grid.
    """
    ts = np.asarray(jnp.linspace(0.0, horizon, int(np.ceil(horizon / GRID_DT)) + 1))
    B = batch_size(refs)
    nb, nc = -(-B // PEAK_BLOCK), -(-ts.size // PEAK_CHUNK)
    refs = pad_rows(refs, nb * PEAK_BLOCK)
    J, b = (pad_rows(np.broadcast_to(np.asarray(x, float), (B,)), nb * PEAK_BLOCK) for x in (J, b))
    ts = np.concatenate([ts, np.full(nc * PEAK_CHUNK - ts.size, ts[-1])])
    out = np.empty((nb * PEAK_BLOCK, 3))
    for i in range(0, nb * PEAK_BLOCK, PEAK_BLOCK):
        block = jax.tree_util.tree_map(lambda x: x[i:i + PEAK_BLOCK], refs)
        m = functools.reduce(jnp.maximum, (_peak_block(block, J[i:i + PEAK_BLOCK], b[i:i + PEAK_BLOCK],
                                                       ts[j:j + PEAK_CHUNK]) for j in range(0, ts.size, PEAK_CHUNK)))
        out[i:i + PEAK_BLOCK] = np.asarray(m)
    return out[:B]


def peaks(refs: RefParams, horizon: float):
    """Peak speed and acceleration of a stacked batch of references over [0, horizon]."""
    t = peak_table(refs, horizon)
    return t[:, 0], t[:, 1]


def servo_limits(model: ModelParams, u_max: float) -> Limits:
    """The paper servo's limits scaled to a servo, from its rigid-body model and torque limit.

    On the rigid body (J = J_m + J_l, b = b_m + b_l of ``model``) a reference at the limits asks
    b·v_max of damping torque and J·a_max of inertial torque; both are kept at the share of
    u_max that ``PAPER_LIMITS`` asks of the paper's servo (0.4 and 0.21), so

        v_max = 12·(u_max/30)·(b_paper/b),   a_max = 30·(u_max/30)·(J_paper/J)

    written as ratios to the paper servo, so that it gives exactly (12.0, 30.0) there. With
    b = 0 the damping asks nothing and the speed is not limited (v_max = inf).
    """
    J, b, u = float(model.J_m) + float(model.J_l), float(model.b_m) + float(model.b_l), float(u_max)
    if not (np.isfinite(J) and J > 0 and np.isfinite(b) and b >= 0):
        raise ValueError(f"model must have J_m + J_l > 0 and b_m + b_l >= 0, got J = {J!r}, b = {b!r}")
    if not (np.isfinite(u) and u > 0):
        raise ValueError(f"u_max must be > 0, got {u_max!r}")
    torque = u / _PAPER_U_MAX
    J0, b0 = _PAPER_MODEL.J_m + _PAPER_MODEL.J_l, _PAPER_MODEL.b_m + _PAPER_MODEL.b_l
    v = PAPER_LIMITS.v_max * (torque * (b0 / b)) if b > 0 else float("inf")
    return Limits(v, PAPER_LIMITS.a_max * (torque * (J0 / J)))


def limits_of(preset) -> Limits:
    """``servo_limits`` of a preset: its ``[model]`` and its plant's torque limit."""
    return servo_limits(preset.model, preset.plant.u_max)


def family_of(i: int, families: Sequence[str]) -> str:
    """Case i cycles through the families (balanced counts)."""
    return families[i % len(families)]


def generate(indices, families: Sequence[str] = FAMILIES, seed: int = 0, horizon: float = 20.0,
             ramp: float = references.DEFAULT_RAMP, limits: Limits = PAPER_LIMITS) -> tuple[RefParams, list]:
    """Stacked references for case indices (and their family names), scaled into ``limits``
    (those of the servo the cases are for: ``limits_of(preset)``).

    Deterministic in (seed, i, families, horizon, ramp, limits); independent of which other
    indices are generated with it.
    """
    families = check_families(families)
    if not horizon > 0:
        raise ValueError(f"horizon must be > 0, got {horizon!r}")
    if not ramp >= 0:
        raise ValueError(f"ramp must be >= 0 (0 = raw), got {ramp!r}")
    v_max, a_max = (float(x) for x in limits)
    if not (v_max > 0 and np.isfinite(a_max) and a_max > 0):  # v_max = inf: no speed limit
        raise ValueError(f"limits must have v_max > 0 and a finite a_max > 0, got {tuple(limits)!r}")
    idx = [int(i) for i in indices]
    fams = [family_of(i, families) for i in idx]
    raw = [_draw(f, np.random.default_rng([int(seed), 0, i]), float(horizon), float(ramp))
           for i, f in zip(idx, fams)]
    refs = references.stack(raw)
    v, a = peaks(refs, float(horizon))
    s = np.minimum(1.0, np.minimum(v_max / np.maximum(v, 1e-300), a_max / np.maximum(a, 1e-300)))
    # round the scale so that tiny float differences in the peak search cannot leak into results
    s = np.floor(s * 1e6) / 1e6
    bs = s.reshape(-1)
    scaled = refs._replace(
        amp=refs.amp * bs[:, None], chirp_amp=refs.chirp_amp * bs,
        move_dx=refs.move_dx * bs[:, None], offset=refs.offset * bs)
    return scaled, fams


def generate_family(family: str, n: int, seed: int = 0, horizon: float = 20.0,
                    ramp: float = references.DEFAULT_RAMP, limits: Limits = PAPER_LIMITS) -> RefParams:
    """n references of one family (the cases of a single-family batch)."""
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    refs, _ = generate(range(n), (family,), seed, horizon, ramp, limits)
    return refs
