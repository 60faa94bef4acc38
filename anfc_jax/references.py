"""Reference signals x_d(t) as JAX functions of t with exact derivatives (by jax.jvp).

One fixed-shape pytree ``RefParams`` covers every family, so references of different
families batch in one ``vmap``:

    x_d(t) = offset + w(t)·[Σ_k A_k sin(2π f_k t + φ_k) + A_c sin(2π(f0 t + (f1 − f0) t²/(2 T_c)))]
             + Σ_j Δ_j·s((t − t_j)/D_j)

w(t) = (1 − cos(π t/T_r))/2 for t < T_r, else 1, is the smooth ramp-in of SPEC §7 (T_r = 0:
raw form); s is the quintic smoothstep (zero speed and acceleration at both ends).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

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


def _ramp(t, T_r):
    safe = jnp.where(T_r > 0, T_r, 1.0)
    return jnp.where(t < T_r, 0.5 * (1.0 - jnp.cos(jnp.pi * t / safe)), 1.0)


def _smoothstep(s):
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def value(ref: RefParams, t):
    osc = jnp.sum(ref.amp * jnp.sin(2.0 * jnp.pi * ref.freq * t + ref.phase))
    k = (ref.chirp_f1 - ref.chirp_f0) / (2.0 * ref.chirp_T)
    osc = osc + ref.chirp_amp * jnp.sin(2.0 * jnp.pi * (ref.chirp_f0 * t + k * t * t))
    moves = jnp.sum(ref.move_dx * _smoothstep((t - ref.move_t0) / ref.move_dur))
    return ref.offset + _ramp(t, ref.ramp) * osc + moves


def value_and_derivative(ref: RefParams, t):
    """(x_d(t), ẋ_d(t)), the derivative exact by forward-mode AD."""
    return jax.jvp(lambda tt: value(ref, tt), (t,), (jnp.ones_like(t),))


def stack(refs: Sequence[RefParams]) -> RefParams:
    """Stack references along a leading batch axis for vmap."""
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x, dtype=float) for x in xs]), *refs)
