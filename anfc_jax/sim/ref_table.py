"""References from files: ``reference = { kind = "file", path = "x_d.csv" }`` in ``[run]``.

The file (CSV with a header line, ``.csv.gz``, or NPZ) has columns ``t`` (s, increasing) and
``x_d`` (rad), optionally ``xd_dot`` (rad/s) and ``xd_ddot`` (rad/s², with ``xd_dot``). It becomes a ``TableRef``: x_d and ẋ_d on a
uniform grid (the file's median step), and between grid points the cubic Hermite interpolant of
those values and slopes, so that x_d and ẋ_d at any t (the sample grid t_k = k·h of any h) are
consistent to O(step⁴) and exact at the grid points.

ẋ_d: the file's ``xd_dot`` where it has one; otherwise the derivative of a **smoothing spline**
of x_d (``scipy.interpolate.make_smoothing_spline``, its smoothing chosen by generalised
cross-validation, so a clean table is followed to its own accuracy and encoder-like noise is not
differentiated into spikes; the ends extended by a cubic first, see ``_spline_derivative``). Not the CTD: the controllers' CTD on x_d still runs on top, started
at ẋ_d(0) as for the analytic references. A non-uniform file is resampled onto its median step
through the same spline (x_d) or a cubic spline (a given ẋ_d). Before the first and after the
last row the reference holds the end value with ẋ_d = 0; ``check_covers`` refuses a horizon that
the file does not cover. No ramp-in is applied: the file is the reference.

ẍ_d (the exact reference feed-forward of the ``default`` law reads it): the derivative of the
cubic Hermite interpolant of ẋ_d with nodal slopes ``xd_ddot`` from the file, or else central
differences of ẋ_d on the grid (O(step²)).

The rollout uses it through ``references.split``/``split_value_and_derivative`` (a two-line
dispatch there); ``chirp_amp`` = 0 tells ``rollout.narrow`` that it has no chirp term.

Batches (``anfc compare --reference-file``, ``anfc-tune --reference-file``): every case runs the
one table, stacked along a leading batch axis (``batch``: the table cut to the horizon by ``trim``,
then repeated), so it goes through the same ``vmap`` as a batch of analytic ``RefParams``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class TableRef(NamedTuple):
    t0: float  # s, first grid point
    dt: float  # s, grid step
    x: np.ndarray  # (N,) rad, x_d on the grid
    xdot: np.ndarray  # (N,) rad/s, ẋ_d on the grid
    xddot: np.ndarray  # (N,) rad/s², ẍ_d on the grid (the file's xd_ddot, or central differences of ẋ_d)

    @property
    def chirp_amp(self):  # read by rollout.narrow: a table has no chirp term
        return 0.0

    @property
    def t_end(self) -> float:
        return float(self.t0 + self.dt * (np.shape(self.x)[-1] - 1))


def value_and_derivative(r: TableRef, t, order: int = 1):
    """(x_d(t), ẋ_d(t)), with ``order=2`` also ẍ_d(t): cubic Hermite between grid points (ẍ_d
    its second derivative, linear within a grid step), the end values held outside."""
    n = r.x.shape[-1]
    u = (t - r.t0) / r.dt
    i = jnp.clip(jnp.floor(u), 0, n - 2).astype(jnp.int32)
    s = jnp.clip(u - i, 0.0, 1.0)
    x0, x1 = jnp.take(r.x, i, axis=-1), jnp.take(r.x, i + 1, axis=-1)
    v0, v1 = jnp.take(r.xdot, i, axis=-1) * r.dt, jnp.take(r.xdot, i + 1, axis=-1) * r.dt
    s2, s3 = s * s, s * s * s
    x = (2 * s3 - 3 * s2 + 1) * x0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * x1 + (s3 - s2) * v1
    dx = ((6 * s2 - 6 * s) * x0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * x1 + (3 * s2 - 2 * s) * v1) / r.dt
    inside = (u >= 0) & (u <= n - 1)
    if order == 1:
        return x, jnp.where(inside, dx, 0.0)
    a0, a1 = jnp.take(r.xddot, i, axis=-1) * r.dt, jnp.take(r.xddot, i + 1, axis=-1) * r.dt
    w0, w1 = jnp.take(r.xdot, i, axis=-1), jnp.take(r.xdot, i + 1, axis=-1)
    ddx = ((6 * s2 - 6 * s) * w0 + (3 * s2 - 4 * s + 1) * a0 + (-6 * s2 + 6 * s) * w1 + (3 * s2 - 2 * s) * a1) / r.dt
    return x, jnp.where(inside, dx, 0.0), jnp.where(inside, ddx, 0.0)


PAD = 100  # samples of cubic extrapolation at each end before the smoothing spline


def _spline_derivative(t: np.ndarray, x: np.ndarray, tg: np.ndarray) -> tuple:
    """(x, ẋ) on ``tg`` of a smoothing spline of (t, x), GCV-chosen smoothing. The spline's natural
    end conditions (x'' = 0) would bend ẋ near both ends (0.23 rad/s at t = 0 for 5·cos(2πt/3) at
    1 ms); the data are therefore extended by PAD samples of a least-squares cubic through their
    first and last PAD samples, which moves that bend outside the table (1e-3 rad/s there)."""
    from numpy.polynomial import polynomial as P
    from scipy.interpolate import make_smoothing_spline

    n = len(t)
    m = max(4, min(PAD, n // 4))
    dt = float(np.median(np.diff(t)))
    cl, cr = P.polyfit(t[:m] - t[0], x[:m], 3), P.polyfit(t[-m:] - t[-1], x[-m:], 3)
    tl, tr = -dt * np.arange(m, 0, -1), dt * np.arange(1, m + 1)
    T = np.concatenate([t[0] + tl, t, t[-1] + tr])
    X = np.concatenate([P.polyval(tl, cl), x, P.polyval(tr, cr)])
    sp = make_smoothing_spline(T, X)
    return sp(tg), sp.derivative()(tg)


def _interpolate(where: str):
    """``scipy.interpolate`` (not a run-time dependency of the package), or ValueError saying
    what to install or to give instead."""
    try:
        from scipy import interpolate
    except ImportError:
        raise ValueError(f"{where}: a reference file without an xd_dot column, or off a uniform time grid, "
                         "needs scipy for its spline (pip install scipy); or give xd_dot on a uniform grid") from None
    return interpolate


def from_columns(cols: dict, where: str) -> TableRef:
    """A ``TableRef`` of columns t, x_d[, xd_dot], or ValueError naming the column and the row."""
    for c in ("t", "x_d"):
        if c not in cols:
            raise ValueError(f"{where}: column {c!r} is missing (columns found: {', '.join(cols) or 'none'}; "
                             "required: t, x_d; optional: xd_dot, xd_ddot)")
    if "xd_ddot" in cols and "xd_dot" not in cols:
        raise ValueError(f"{where}: column 'xd_ddot' needs column 'xd_dot' too")
    names = ["t", "x_d"] + [c for c in ("xd_dot", "xd_ddot") if c in cols]
    n = len(cols["t"])
    for c in names:
        if len(cols[c]) != n:
            raise ValueError(f"{where}: column {c!r} has {len(cols[c])} rows, column 't' has {n}")
        bad = np.nonzero(~np.isfinite(cols[c]))[0]
        if bad.size:
            raise ValueError(f"{where}: column {c!r} row {bad[0] + 1}: {float(cols[c][bad[0]])!r} is not a finite number")
    if n < 5:
        raise ValueError(f"{where}: column 't' has {n} rows; a reference table needs at least 5")
    t = np.asarray(cols["t"], float)
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = bad[0] + 1
        raise ValueError(f"{where}: column 't' row {i + 1}: t = {t[i]!r} s does not increase (row {i}: {t[i - 1]!r} s)")
    x = np.asarray(cols["x_d"], float)
    dt = float(np.median(np.diff(t)))
    m = int(round((t[-1] - t[0]) / dt)) + 1
    tg = t[0] + dt * np.arange(m)
    uniform = m == n and np.allclose(tg, t, rtol=0, atol=1e-9 * max(1.0, abs(t[-1])))
    if "xd_dot" in cols:
        v = np.asarray(cols["xd_dot"], float)
        if not uniform:
            CubicSpline = _interpolate(where).CubicSpline
            x, v = CubicSpline(t, x)(tg), CubicSpline(t, v)(tg)
    else:
        _interpolate(where)
        xs, v = _spline_derivative(t, x, tg)
        x = x if uniform else xs
    if "xd_ddot" in cols:
        a = np.asarray(cols["xd_ddot"], float)
        a = a if uniform else _interpolate(where).CubicSpline(t, a)(tg)
    else:
        a = np.gradient(np.asarray(v, float), dt)
    return TableRef(float(t[0]), dt, np.asarray(x, float), np.asarray(v, float), np.asarray(a, float))


def trim(r: TableRef, horizon: float) -> TableRef:
    """The table up to the grid point after ``horizon`` and one more: values and derivatives at
    every t <= horizon + dt are those of the whole table (the Hermite cubic of a grid step reads
    only its two end points), and a batch carries no more of a long file than the run reads."""
    n = np.shape(r.x)[-1]
    m = min(n, int(np.ceil((float(horizon) - r.t0) / r.dt)) + 3)
    m = max(m, 2)
    return r._replace(x=np.asarray(r.x)[..., :m], xdot=np.asarray(r.xdot)[..., :m], xddot=np.asarray(r.xddot)[..., :m])


def batch(r: TableRef, n: int, horizon: float) -> TableRef:
    """``n`` copies of the table (``trim``-med to ``horizon``) along a leading batch axis, for ``vmap``."""
    from .trees import tile

    return tile(trim(r, horizon), int(n))


def digest(r: TableRef) -> str:
    """SHA-256 of the table's grid and values: the resume fingerprints of compare and the tuner
    notice a changed file under the same path."""
    import hashlib

    h = hashlib.sha256(np.asarray([r.t0, r.dt], float).tobytes())
    for a in (r.x, r.xdot, r.xddot):
        h.update(np.ascontiguousarray(np.asarray(a, float)).tobytes())
    return h.hexdigest()


def describe(r: TableRef) -> str:
    return f"t = {r.t0:g} .. {r.t_end:g} s, step {r.dt:g} s, {np.shape(r.x)[-1]} points"


def load(path: str, where: str = "run.reference.path") -> TableRef:
    from ..ident.data import read_columns

    try:
        cols = read_columns(path)
    except ValueError as exc:  # re-labelled: the reader names --data
        raise ValueError(str(exc).replace(f"--data {path!r}", f"{where} {path!r}")) from None
    return from_columns(cols, f"{where} {path!r}")


def check_covers(ref, horizon: float, where: str = "run.reference.path", horizon_name: str = "sim.horizon",
                 fix: str = "shorten --horizon or extend the file") -> None:
    """ValueError if a table reference ends before the horizon (a held end value is not a reference)."""
    if isinstance(ref, TableRef) and ref.t_end < horizon - 0.5 * ref.dt:
        raise ValueError(f"{where}: the reference file ends at t = {ref.t_end:g} s, before the horizon "
                         f"{horizon_name} = {horizon:g} s ({fix})")
