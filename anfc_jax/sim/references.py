"""Reference signals x_d(t) as JAX functions of t with exact derivatives.

One fixed-shape pytree ``RefParams`` covers every family, so references of different
families batch in one ``vmap``:

    x_d(t) = offset + w(t)·[Σ_k A_k sin(2π f_k t + φ_k) + A_c sin(2π(f0 t + (f1 − f0) t²/(2 T_c)))]
             + Σ_j Δ_j·s((t − t_j)/D_j)

w(t) = 35σ⁴ − 84σ⁵ + 70σ⁶ − 20σ⁷ with σ = t/T_r for t < T_r, else 1, is the ramp-in of SPEC §7
(T_r = 0: raw form): the 7th-order smoothstep, whose first three derivatives vanish at both ends,
so ẍ_d (which the DSC law and the feed-forwards use) and its derivative are continuous at T_r
(the cosine blend (1 − cos(πt/T_r))/2 first used is only C¹: ẍ_d jumped at T_r and every controller
kicked the torque there); s is the quintic smoothstep (zero speed and acceleration at both ends).
"""
from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np

from . import trees
from .ref_table import TableRef
from .ref_table import value_and_derivative as _table_value_and_derivative

N_SINES = 8
N_MOVES = 8
DEFAULT_RAMP = 1.0  # s


class RefParams(NamedTuple):
    amp: np.ndarray  # (N_SINES,) rad
    freq: np.ndarray  # (N_SINES,) Hz
    phase: np.ndarray  # (N_SINES,) rad
    chirp_amp: float  # rad
    chirp_f0: float  # Hz
    chirp_f1: float  # Hz
    chirp_T: float  # s, time at which the chirp reaches f1
    move_t0: np.ndarray  # (N_MOVES,) s, start of each move
    move_dur: np.ndarray  # (N_MOVES,) s, duration of each move (> 0)
    move_dx: np.ndarray  # (N_MOVES,) rad, displacement of each move
    offset: float  # rad
    ramp: float  # s, ramp-in time T_r (0 = raw)


def _pad(values, n, fill, name):
    values = np.asarray(values, dtype=float).reshape(-1)
    if values.size > n:
        raise ValueError(f"{name}: at most {n} components, got {values.size}")
    return np.concatenate([values, np.full(n - values.size, fill)])


def make_ref(amps=(), periods=(), phases=None, chirp=(0.0, 0.0, 0.0, 1.0), moves=(),
             offset=0.0, ramp=DEFAULT_RAMP) -> RefParams:
    """General constructor. moves: sequence of (t0, duration, dx)."""
    amps = np.asarray(amps, dtype=float).reshape(-1)
    periods = np.asarray(periods, dtype=float).reshape(-1)
    if amps.shape != periods.shape:
        raise ValueError(f"reference: amps and periods must have the same length, got {amps.size} and {periods.size}")
    if np.any(periods <= 0) or not np.all(np.isfinite(periods)):
        raise ValueError(f"reference.period must be > 0, got {periods.tolist()}")
    phases = np.zeros_like(amps) if phases is None else np.asarray(phases, dtype=float).reshape(-1)
    moves = np.asarray(moves, dtype=float).reshape(-1, 3) if len(moves) else np.zeros((0, 3))
    if np.any(moves[:, 1] <= 0):
        raise ValueError(f"reference.move duration must be > 0, got {moves[:, 1].tolist()}")
    if not ramp >= 0:
        raise ValueError(f"reference.ramp must be >= 0 (0 = raw), got {ramp!r}")
    ca, f0, f1, cT = (float(v) for v in chirp)
    if not cT > 0:
        raise ValueError(f"reference.chirp_T must be > 0, got {cT!r}")
    ref = RefParams(
        amp=_pad(amps, N_SINES, 0.0, "reference.amp"),
        freq=_pad(1.0 / periods if periods.size else [], N_SINES, 0.0, "reference.freq"),
        phase=_pad(phases, N_SINES, 0.0, "reference.phase"),
        chirp_amp=ca, chirp_f0=f0, chirp_f1=f1, chirp_T=cT,
        move_t0=_pad(moves[:, 0], N_MOVES, 0.0, "reference.moves"),
        move_dur=_pad(moves[:, 1], N_MOVES, 1.0, "reference.moves"),
        move_dx=_pad(moves[:, 2], N_MOVES, 0.0, "reference.moves"),
        offset=float(offset), ramp=float(ramp))
    for name, v in ref._asdict().items():
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise ValueError(f"reference.{name} must be finite, got {np.asarray(v).tolist()}")
    return ref


def sine(amplitude: float, period: float, phase: float = 0.0, ramp: float = DEFAULT_RAMP) -> RefParams:
    return make_ref([amplitude], [period], [phase], ramp=ramp)


def multisine(amps: Sequence[float], periods: Sequence[float], phases=None, ramp: float = DEFAULT_RAMP):
    return make_ref(amps, periods, phases, ramp=ramp)


def chirp(amplitude: float, f0: float, f1: float, T: float, ramp: float = DEFAULT_RAMP) -> RefParams:
    return make_ref(chirp=(amplitude, f0, f1, T), ramp=ramp)


def point_to_point(moves: Sequence[tuple], offset: float = 0.0) -> RefParams:
    """Smooth moves (t0, duration, dx), each a quintic smoothstep; starts at rest."""
    return make_ref(moves=moves, offset=offset, ramp=0.0)


def paper_case(case: str, ramp: float = DEFAULT_RAMP) -> RefParams:
    """Case 1: 7·sin(2πt/4); case 2: 9·sin(2πt/6) (figure captions; the text has typos)."""
    if case == "case1":
        return sine(7.0, 4.0, ramp=ramp)
    if case == "case2":
        return sine(9.0, 6.0, ramp=ramp)
    raise ValueError(f"case must be 'case1' or 'case2', got {case!r}")


PAPER_CASES = ("case1", "case2")


class SplitRef(NamedTuple):
    """A reference split into per-component scalars, with its loop-invariant factors."""

    amp: tuple  # N_SINES × rad
    w: tuple  # N_SINES × rad/s, 2π·f
    phase: tuple  # N_SINES × rad
    chirp_amp: Any
    chirp_f0: Any
    chirp_k: Any  # Hz/s, (f1 − f0)/(2 T_c)
    move_t0: tuple
    move_dur: tuple
    move_dx: tuple
    offset: Any
    ramp: Any


def split(ref: RefParams) -> "SplitRef":
    """Per-component view of a reference with its loop-invariant factors (2π·f, chirp rate)."""
    if isinstance(ref, TableRef):  # a reference from a file (sim/ref_table.py)
        return ref
    split = lambda a: tuple(a[..., j] for j in range(a.shape[-1]))
    return SplitRef(split(ref.amp), split(2.0 * jnp.pi * ref.freq), split(ref.phase), ref.chirp_amp,
                 ref.chirp_f0, (ref.chirp_f1 - ref.chirp_f0) / (2.0 * ref.chirp_T),
                 split(ref.move_t0), split(ref.move_dur), split(ref.move_dx), ref.offset, ref.ramp)


def split_value_and_derivative(r: SplitRef, t, chirp: bool = True, order: int = 1):
    """(x_d(t), ẋ_d(t)), or with ``order=2`` (x_d(t), ẋ_d(t), ẍ_d(t)), the derivatives written out
    by hand (checked against jax.jvp in the tests), term by term: a sum over the padded sine/move
    axis is a reduction the CPU backend does not vectorise over a batch (≈ 3× slower in the
    scanned loop). ``order`` is static; the first two values do not depend on it.

    ``chirp=False`` (static) leaves the chirp term out: only for references whose chirp
    amplitude is 0 in every run, where the term adds exactly 0 (``rollout.narrow`` decides)."""
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    if isinstance(r, TableRef):
        return _table_value_and_derivative(r, t, order)
    second = order == 2
    osc = dosc = ddosc = moves = dmoves = ddmoves = 0.0
    for amp, w, ph in zip(r.amp, r.w, r.phase):
        arg = w * t + ph
        s_arg = jnp.sin(arg)
        osc = osc + amp * s_arg
        dosc = dosc + amp * (jnp.cos(arg) * w)
        if second:
            ddosc = ddosc - amp * (s_arg * (w * w))
    if chirp:
        two_pi = 2.0 * jnp.pi
        kt = r.chirp_k * t
        arg = two_pi * (r.chirp_f0 * t + kt * t)
        s_arg, c_arg = jnp.sin(arg), jnp.cos(arg)
        darg = two_pi * (r.chirp_f0 + (kt + kt))
        osc = osc + r.chirp_amp * s_arg
        dosc = dosc + r.chirp_amp * (c_arg * darg)
        if second:
            ddosc = ddosc + r.chirp_amp * (c_arg * (2.0 * two_pi * r.chirp_k) - s_arg * (darg * darg))
    for t0, dur, dx in zip(r.move_t0, r.move_dur, r.move_dx):
        u = (t - t0) / dur
        sm = jnp.clip(u, 0.0, 1.0)
        inside = (u > 0.0) & (u < 1.0)
        moves = moves + dx * (sm * sm * sm * (10.0 + sm * (-15.0 + 6.0 * sm)))
        dmoves = dmoves + dx * jnp.where(inside, 30.0 * (sm * sm) * ((1.0 - sm) * (1.0 - sm)) / dur, 0.0)
        if second:
            ddmoves = ddmoves + dx * jnp.where(inside, 60.0 * sm * (1.0 - sm) * (1.0 - 2.0 * sm) / (dur * dur), 0.0)
    T_r = r.ramp
    safe = jnp.where(T_r > 0, T_r, 1.0)
    on = t < T_r
    s = t / safe
    s2 = s * s
    q = s * (1.0 - s)  # σ(1 − σ)
    # w = 35σ⁴ − 84σ⁵ + 70σ⁶ − 20σ⁷, w' = 140σ³(1 − σ)³/T_r, w'' = 420σ²(1 − σ)²(1 − 2σ)/T_r²  (σ = t/T_r)
    ramp = jnp.where(on, s2 * s2 * (35.0 + s * (-84.0 + s * (70.0 - 20.0 * s))), 1.0)
    dramp = jnp.where(on, 140.0 * (q * q * q) / safe, 0.0)
    x = r.offset + ramp * osc + moves
    xdot = dramp * osc + ramp * dosc + dmoves
    if not second:
        return x, xdot
    ddramp = jnp.where(on, 420.0 * (q * q) * (1.0 - 2.0 * s) / (safe * safe), 0.0)
    return x, xdot, ddramp * osc + 2.0 * (dramp * dosc) + ramp * ddosc + ddmoves


def value_and_derivative(ref: RefParams, t):
    """(x_d(t), ẋ_d(t)), both exact."""
    return split_value_and_derivative(split(ref), t)


def value_and_derivatives(ref: RefParams, t):
    """(x_d(t), ẋ_d(t), ẍ_d(t)), all exact."""
    return split_value_and_derivative(split(ref), t, order=2)


def value(ref: RefParams, t):
    return value_and_derivative(ref, t)[0]


def stack(refs: Sequence[RefParams]) -> RefParams:
    """Stack references along a leading batch axis for vmap."""
    return trees.stack(refs)
