"""Recordings of a servo: read (CSV, CSV.gz or NPZ), check, write.

Columns (SI): ``t`` (s), ``u`` (N·m, the torque command logged at t_k), ``theta_m``, ``theta_l``
(rad, the encoder readings at t_k) and optionally ``omega_m``, ``omega_l`` (rad/s, the drive's speed
estimates). Every check names the column and the data row (1 = the first row after the header)
so that the user can find it: a missing column, a value that is not a finite number, t that does
not increase or is not uniformly sampled, |u| above the torque limit, columns of unequal length.
"""
from __future__ import annotations

import dataclasses
import gzip
import io as _io
import os
from typing import Optional

import numpy as np

REQUIRED = ("t", "u", "theta_m", "theta_l")
OPTIONAL = ("omega_m", "omega_l")
UNIFORM_TOL = 0.01  # relative deviation of a time step from the median step that is refused


@dataclasses.dataclass(frozen=True)
class Recording:
    t: np.ndarray  # (T,) s, uniform
    u: np.ndarray  # (T,) N·m, torque command at t_k
    theta_m: np.ndarray  # (T,) rad, motor encoder
    theta_l: np.ndarray  # (T,) rad, load encoder
    omega_m: Optional[np.ndarray] = None  # (T,) rad/s, drive's motor speed estimate (optional)
    omega_l: Optional[np.ndarray] = None  # (T,) rad/s
    source: str = "<memory>"

    @property
    def h(self) -> float:
        return float((self.t[-1] - self.t[0]) / (len(self.t) - 1))

    @property
    def duration(self) -> float:
        return float(len(self.t) * self.h)

    @property
    def has_speeds(self) -> bool:
        return self.omega_m is not None and self.omega_l is not None

    def slice(self, a: int, b: int) -> "Recording":
        cut = lambda x: None if x is None else x[a:b]
        return dataclasses.replace(self, t=self.t[a:b], u=self.u[a:b], theta_m=self.theta_m[a:b],
                                   theta_l=self.theta_l[a:b], omega_m=cut(self.omega_m), omega_l=cut(self.omega_l))


def _parse_csv(text: str, where: str) -> dict:
    lines = text.splitlines()
    while lines and not lines[0].strip():
        lines.pop(0)
    if not lines:
        raise ValueError(f"{where}: empty file (needs a header line with columns {', '.join(REQUIRED)})")
    names = [c.strip() for c in lines[0].split(",")]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"{where}: column {dup!r} appears twice in the header")
    cols = {n: [] for n in names}
    for i, line in enumerate(lines[1:], start=1):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != len(names):
            raise ValueError(f"{where}: row {i} has {len(cells)} values, the header {len(names)} columns")
        for n, c in zip(names, cells):
            try:
                cols[n].append(float(c))
            except ValueError:
                raise ValueError(f"{where}: column {n!r} row {i}: {c.strip()!r} is not a number") from None
    return {n: np.asarray(v, float) for n, v in cols.items()}


def read_columns(path: str) -> dict:
    """{column: float array} of a CSV (header line, comma-separated; ``.gz`` read transparently) or NPZ."""
    where = f"--data {path!r}"
    if not os.path.isfile(path):
        raise ValueError(f"{where}: no such file")
    if path.endswith(".npz"):
        try:
            with np.load(path, allow_pickle=False) as z:
                cols = {}
                for n in z.files:
                    a = np.asarray(z[n])
                    if a.ndim == 1 and (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
                        cols[n] = a.astype(float)
                return cols
        except (OSError, ValueError) as exc:
            raise ValueError(f"{where}: not a readable NPZ file ({exc})") from None
    try:
        raw = open(path, "rb").read()
        if path.endswith(".gz"):
            raw = gzip.decompress(raw)
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError, EOFError, gzip.BadGzipFile) as exc:
        raise ValueError(f"{where}: cannot read ({exc})") from None
    return _parse_csv(text, where)


def check(cols: dict, where: str, u_max: Optional[float] = None) -> Recording:
    """A ``Recording`` of the columns, or ValueError naming the column and the row of the first defect."""
    missing = [c for c in REQUIRED if c not in cols]
    if missing:
        raise ValueError(f"{where}: column {missing[0]!r} is missing (columns found: {', '.join(cols) or 'none'}; "
                         f"required: {', '.join(REQUIRED)}; optional: {', '.join(OPTIONAL)})")
    speeds = [c for c in OPTIONAL if c in cols]
    if len(speeds) == 1:
        other = next(c for c in OPTIONAL if c not in cols)
        raise ValueError(f"{where}: column {other!r} is missing (give both speeds or neither)")
    names = [*REQUIRED, *speeds]
    n = len(cols["t"])
    for c in names:
        if len(cols[c]) != n:
            raise ValueError(f"{where}: column {c!r} has {len(cols[c])} rows, column 't' has {n}")
    if n < 3:
        raise ValueError(f"{where}: column 't' has {n} rows; a recording needs many samples")
    for c in names:
        bad = np.nonzero(~np.isfinite(cols[c]))[0]
        if bad.size:
            raise ValueError(f"{where}: column {c!r} row {bad[0] + 1}: {float(cols[c][bad[0]])!r} is not a finite number")
    t = cols["t"]
    dt = np.diff(t)
    bad = np.nonzero(dt <= 0)[0]
    if bad.size:
        i = bad[0] + 1
        raise ValueError(f"{where}: column 't' row {i + 1}: t = {float(t[i])!r} s does not increase (row {i}: {float(t[i - 1])!r} s)")
    step = float(np.median(dt))
    bad = np.nonzero(np.abs(dt - step) > UNIFORM_TOL * step)[0]
    if bad.size:
        i = bad[0] + 1
        raise ValueError(f"{where}: column 't' row {i + 1}: step {dt[i - 1]:.6g} s differs from the median step "
                         f"{step:.6g} s by more than {UNIFORM_TOL:.0%} (uniform sampling required)")
    if u_max is not None:
        bad = np.nonzero(np.abs(cols["u"]) > u_max * (1 + 1e-9))[0]
        if bad.size:
            i = bad[0]
            raise ValueError(f"{where}: column 'u' row {i + 1}: |u| = {abs(cols['u'][i]):.6g} N·m is above the "
                             f"preset's torque limit plant.u_max = {u_max:g} N·m")
    get = lambda c: np.asarray(cols[c], float) if c in cols else None
    return Recording(get("t"), get("u"), get("theta_m"), get("theta_l"), get("omega_m"), get("omega_l"), where)


def load(path: str, u_max: Optional[float] = None) -> Recording:
    """Read and check a recording file (ValueError naming column and row on bad data)."""
    return check(read_columns(path), f"--data {path!r}", u_max)


def csv_text(cols: dict, fmt: str = "%.10g") -> str:
    """The columns as CSV text (header line, then one row per sample)."""
    names = list(cols)
    data = np.column_stack([np.asarray(cols[n], float) for n in names])
    buf = _io.StringIO()
    np.savetxt(buf, data, fmt=fmt, delimiter=",", header=",".join(names), comments="")
    return buf.getvalue()


def write(path: str, rec: Recording, fmt: str = "%.10g") -> None:
    """Write a recording as CSV (``.csv``, or gzip-compressed ``.csv.gz``) or NPZ, atomically."""
    from .. import files

    cols = {"t": rec.t, "u": rec.u, "theta_m": rec.theta_m, "theta_l": rec.theta_l}
    if rec.has_speeds:
        cols.update(omega_m=rec.omega_m, omega_l=rec.omega_l)
    if path.endswith(".npz"):
        files.write_npz(path, **cols)
    elif path.endswith(".gz"):
        files.write_bytes(path, gzip.compress(csv_text(cols, fmt).encode(), mtime=0))
    else:
        files.write_text(path, csv_text(cols, fmt))
