"""Storage of a batch job: per-run rows, chunk parts, the configuration fingerprint, resume.

``DIR/config.json`` holds the resolved configuration and its SHA-256 fingerprint. Each
finished chunk is written as ``DIR/parts/chunk_NNNNNN.csv`` in one atomic step (temporary
file + rename, ``write_part``), so a process killed at any point leaves only whole chunks;
``--resume`` skips the chunks present. When every chunk is present the parts are merged, in
(controller, case) order, into ``DIR/runs.csv``.

Cells: floats are written with ``repr`` (they round-trip exactly); an undefined statistic
(NaN, e.g. an after-transient figure of a run that diverged before the transient) is an
empty cell, read back as None.
"""
from __future__ import annotations

import csv
import glob
import hashlib
import io
import json
import math
import os
import sys
from typing import Optional, Sequence

import numpy as np

from .. import files

METRIC_COLUMNS = ("max_abs_e1", "max_abs_e1_after", "max_abs_e1_over_phiinf1", "rms_e1", "rms_e1_after",
                  "iae_e1", "violated", "violation_fraction", "vf_s1", "vf_s2", "vf_s3", "vf_s4",
                  "max_violation_depth", "peak_abs_u", "tv_u", "rms_du", "saturated_share", "diverged",
                  "t_diverged")
_FLOAT_COLUMNS = ("max_abs_e1", "max_abs_e1_after", "rms_e1", "rms_e1_after", "iae_e1", "violation_fraction",
                  "max_violation_depth", "peak_abs_u", "tv_u", "rms_du", "saturated_share", "t_diverged")
# the over-limit metrics of a run with ``SimConfig.demand`` (``metrics.demand_finish``)
DEMAND_COLUMNS = ("demand_share", "t_over_first", "t_over_last", "max_abs_e1_over", "max_abs_e1_post", "t_reenter_f1")


# ------------------------------------------------------------------------------ rows

def metric_rows(m: dict, phiinf1: float, columns: Sequence[str] = METRIC_COLUMNS) -> list[dict]:
    """Per-run metric columns (``METRIC_COLUMNS``, and ``DEMAND_COLUMNS`` where ``columns`` has them)
    from a batched metrics dict (NaN = undefined)."""
    rows = []
    extra = [k for k in columns if k in DEMAND_COLUMNS]
    for j in range(len(m["max_abs_e1"])):
        r = {k: float(m[k][j]) for k in (*_FLOAT_COLUMNS, *extra)}
        vf = m["violation_fraction_per_surface"][j]
        div = bool(m["diverged"][j])
        r["max_abs_e1_over_phiinf1"] = r["max_abs_e1"] / phiinf1
        # any sample with |e1| >= F1; a diverged run has left the funnel by definition
        r["violated"] = int(r["violation_fraction"] > 0 or div)
        r.update(vf_s1=float(vf[0]), vf_s2=float(vf[1]), vf_s3=float(vf[2]), vf_s4=float(vf[3]), diverged=int(div))
        rows.append({k: r[k] for k in columns})
    return rows


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    if isinstance(v, float):
        return repr(v)  # round-trips exactly
    return str(v)


def rows_to_csv(rows: Sequence[dict], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r[c]) for c in columns])
    return buf.getvalue()


def read_csv(path: str) -> list[dict]:
    """Rows of a runs/part CSV with numbers parsed (int, float, None for an empty cell, or string)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: _parse(v) for k, v in r.items()} for r in rows]


def _parse(s: str):
    if s == "":
        return None
    for cast in (int, float):
        try:
            return cast(s)
        except ValueError:
            pass
    return s


# ------------------------------------------------------------------------------ parts

def part_path(out: str, c: int) -> str:
    return os.path.join(out, "parts", f"chunk_{c:06d}.csv")


def missing_chunks(out: str, n_chunks: int) -> list[int]:
    return [c for c in range(n_chunks) if not os.path.exists(part_path(out, c))]


def remove_stale(out: str) -> None:
    """Delete the temporary files a killed process may have left in DIR/parts."""
    for stale in glob.glob(os.path.join(out, "parts", "*.tmp*")):
        os.remove(stale)


def write_part(out: str, c: int, rows: Sequence[dict], columns: Sequence[str]) -> None:
    """Chunk c's rows, in one atomic step."""
    files.write_text(part_path(out, c), rows_to_csv(rows, columns))


def merge(out: str, controllers: Sequence[str], columns: Sequence[str], n_chunks: int) -> list[dict]:
    """All parts, in (controller, case) order, into DIR/runs.csv; return the rows."""
    rows = []
    for c in range(n_chunks):
        rows.extend(read_csv(part_path(out, c)))
    order = {c: i for i, c in enumerate(controllers)}
    rows.sort(key=lambda r: (order[r["controller"]], r["case"]))
    files.write_text(os.path.join(out, "runs.csv"), rows_to_csv(rows, columns))
    return rows


# ------------------------------------------------------------------------------ config / resume

def fingerprint(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=_json_default).encode()).hexdigest()


def _json_default(o):
    if isinstance(o, (np.generic,)):
        return o.item()
    if isinstance(o, (np.ndarray, tuple)):
        return list(np.asarray(o).tolist())
    raise TypeError(f"cannot serialise {type(o).__name__}")


def prepare(out: str, kind: str, config: dict, chunk: Optional[int], n_cases: int, resume: bool) -> int:
    """Check DIR against ``config`` (before anything is written) and return the chunk size.

    A fresh run refuses a folder that already holds results; ``resume`` refuses one whose
    configuration differs. Both raise ValueError and leave the folder untouched.
    """
    import jax

    from .engine import auto_chunk, n_devices

    cfg_path = os.path.join(out, "config.json")
    config = {**config, "metric_columns": list(METRIC_COLUMNS)}
    fp = fingerprint(config)
    code = code_hash()
    if jax.process_count() > 1:
        # every process must use the same chunks: the automatic size depends on a host's free
        # memory, so several processes use a fixed one (or --chunk); only process 0 reads and
        # writes the folder, and it refuses a stored run whose chunk size differs
        if chunk is None:
            chunk = multi_process_chunk(n_cases, n_devices())
        if jax.process_index() != 0:
            return int(chunk)
    files.check_out(out)
    if os.path.exists(cfg_path):
        return _check_resume(out, cfg_path, kind, config, fp, code, chunk, resume)
    if chunk is None:
        chunk = auto_chunk(n_cases, n_devices())
    os.makedirs(os.path.join(out, "parts"), exist_ok=True)
    files.write_json(cfg_path, {"kind": kind, "fingerprint": fp, "code": code, "chunk": int(chunk), "n_cases": n_cases,
                             "config": json.loads(json.dumps(config, default=_json_default))})
    return int(chunk)


def multi_process_chunk(n_cases: int, n_dev: int) -> int:
    """The chunk size every process of a multi-process run derives alike (no memory reading)."""
    from .engine import DEFAULT_MAX_CHUNK, SHARD, whole_shards

    return whole_shards(min(n_cases, max(DEFAULT_MAX_CHUNK, SHARD * n_dev)))


def _check_resume(out, cfg_path, kind, config, fp, code, chunk, resume) -> int:
    """The stored chunk size of a folder that may be resumed with ``config`` (ValueError if not)."""
    try:
        with open(cfg_path) as fh:
            old = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--out {out!r}: cannot read {cfg_path}: {exc}") from None
    if not resume:
        raise ValueError(f"--out {out!r} already holds results; pass --resume to continue them "
                         f"or choose another folder")
    if old.get("kind") != kind or old.get("fingerprint") != fp:
        diff = _first_difference(old.get("config", {}), config)
        raise ValueError(f"--resume: {out!r} holds results of a different configuration"
                         f"{' (' + diff + ')' if diff else ''}; use a new --out")
    if chunk is not None and chunk != old["chunk"]:
        raise ValueError(f"--resume: --chunk {chunk} differs from the stored chunk size "
                         f"{old['chunk']} of {out!r}; leave --chunk out to continue")
    if old.get("code") != code:
        print(f"warning: --resume: the simulator source changed since {out!r} was started; "
              f"the remaining chunks use the new code", file=sys.stderr)
    return int(old["chunk"])


def code_hash() -> str:
    """SHA-256 of the package's Python sources (recorded; a changed hash on --resume warns)."""
    h = hashlib.sha256()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for path in sorted(glob.glob(os.path.join(root, "**", "*.py"), recursive=True)):
        with open(path, "rb") as fh:
            h.update(os.path.relpath(path, root).encode() + b"\0" + fh.read())
    return h.hexdigest()


def _first_difference(a, b, path="") -> str:
    b = json.loads(json.dumps(b, default=_json_default))
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{path + k} only in {'the stored' if k in a else 'the new'} configuration"
            d = _first_difference(a[k], b[k], f"{path}{k}.")
            if d:
                return d
        return ""
    if a != b:
        return f"{path.rstrip('.')}: stored {a!r}, now {b!r}"
    return ""
