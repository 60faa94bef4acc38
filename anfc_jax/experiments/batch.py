"""Chunked, sharded and resumable batch evaluation of many closed-loop runs.

A *study* is a fixed list of cases (case i = one reference and one plant draw, or one sweep
point and reference) run by one or more controllers. ``run_study`` evaluates it chunk by
chunk: each chunk is one jitted ``vmap`` of the metrics-only rollout per controller, its
batch axis sharded over all visible devices with a ``NamedSharding`` on a 1-D mesh
("batch"); chunks are padded to one fixed size so the program compiles once.

Storage and resume. ``DIR/config.json`` holds the resolved configuration and its SHA-256
fingerprint. Each finished chunk is written as ``DIR/parts/chunk_NNNNNN.csv`` in one atomic
step (temporary file + rename), so a process killed at any point leaves only whole chunks;
``--resume`` skips the chunks present and recomputes the rest. When every chunk is present
the parts are merged, in (controller, case) order, into ``DIR/runs.csv``. Case inputs are a
pure function of (configuration, case index), so a resumed run ends with exactly the rows
of an uninterrupted one.

Several hosts: call ``jax.distributed.initialize()`` before anything else in every process
(see docs/compare.md); ``jax.devices()`` then lists all hosts' devices, every process builds
the same chunk inputs, places its own shards with ``jax.make_array_from_callback`` and gets
the results back with ``multihost_utils.process_allgather``; only process 0 writes files.
"""
from __future__ import annotations

import csv
import dataclasses
import functools
import glob
import hashlib
import io as _io
import json
import os
import sys
import time
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import io
from ..sim.params import FunnelParams, SimConfig
from ..sim.rollout import rollout

PAUSE_ENV = "ANFC_BATCH_PAUSE"  # seconds to sleep after each chunk (tests of kill/resume)
DEFAULT_MAX_CHUNK = 512
LANES = 8  # per-device batch padded to a multiple of this (SIMD width of float64 on AVX-512)
BYTES_PER_CASE = 256 * 1024  # generous estimate for a metrics-only vmapped rollout and its inputs

METRIC_COLUMNS = ("max_abs_e1", "max_abs_e1_after", "max_abs_e1_over_phiinf1", "rms_e1", "rms_e1_after",
                  "iae_e1", "violated", "violation_fraction", "vf_s1", "vf_s2", "vf_s3", "vf_s4",
                  "max_violation_depth", "peak_abs_u", "tv_u", "diverged", "t_diverged")


@dataclasses.dataclass(frozen=True)
class Study:
    """What to run. ``inputs(controller, idx)`` gives stacked (params, plant, ref) for case
    indices ``idx``; ``meta(idx)`` gives one dict of descriptive columns per case."""

    n_cases: int
    controllers: tuple
    cfgs: dict  # controller -> SimConfig (record=False is forced)
    spec: FunnelParams  # violations of every controller are counted against this funnel
    inputs: Callable
    meta: Callable
    meta_columns: tuple


# ------------------------------------------------------------------------------ devices

def n_devices() -> int:
    return len(jax.devices())


@functools.lru_cache(maxsize=None)
def _mesh(n_dev: int) -> Mesh:
    return Mesh(np.array(jax.devices()[:n_dev]), ("batch",))


@functools.lru_cache(maxsize=64)
def _sharded_metrics_fn(controller: str, cfg: SimConfig, n_dev: int):
    mesh = _mesh(n_dev)
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    repl = NamedSharding(mesh, PartitionSpec())

    def one(params, plant, ref, spec, x0):
        return rollout(controller, params, plant, ref, spec, cfg, x0, jit=False).metrics

    f = jax.vmap(one, in_axes=(0, 0, 0, None, None))
    return jax.jit(f, in_shardings=(shard, shard, shard, repl, repl), out_shardings=shard), shard, repl


def _place(tree, sharding):
    """Host arrays -> global arrays laid out by ``sharding`` (works on one host or several)."""
    dtype = jnp.result_type(float)

    def put(x):
        x = np.asarray(x, dtype=dtype)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])
    return jax.tree_util.tree_map(put, tree)


def _to_host(x) -> np.ndarray:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _pad_rows(tree, size: int):
    """Pad the leading axis to ``size`` by repeating the last entry."""
    def pad(x):
        x = np.asarray(x)
        if x.shape[0] == size:
            return x
        return np.concatenate([x, np.repeat(x[-1:], size - x.shape[0], axis=0)])
    return jax.tree_util.tree_map(pad, tree)


def evaluate(controller: str, cfg: SimConfig, params, plant, ref, spec: FunnelParams,
             pad_to: Optional[int] = None, n_dev: Optional[int] = None) -> dict:
    """Metrics (host numpy arrays, leading axis B) of B runs, sharded over ``n_dev`` devices.

    params, plant and ref are stacked along axis 0. The batch is padded to ``pad_to`` (and to
    a multiple of LANES × the device count) so that chunks of any length share one compiled program.
    """
    n_dev = n_dev or n_devices()
    B = int(np.shape(jax.tree_util.tree_leaves(ref)[0])[0])
    size = max(B, pad_to or 0)
    # every device gets a multiple of LANES runs: all runs take the same vectorised code path,
    # so a run's numbers do not depend on the device count (bitwise, checked in the tests)
    size = -(-size // (n_dev * LANES)) * n_dev * LANES
    fn, shard, repl = _sharded_metrics_fn(controller, cfg.replace(record=False), n_dev)
    args = _place(_pad_rows((params, plant, ref), size), shard)
    spec_g = _place(spec, repl)
    x0 = _place(np.zeros(4), repl)
    out = fn(*args, spec_g, x0)
    return {k: _to_host(v)[:B] for k, v in out.items()}


def auto_chunk(n_cases: int, n_dev: int, max_chunk: int = DEFAULT_MAX_CHUNK) -> int:
    """Cases per chunk: the available memory / BYTES_PER_CASE budget (1/8 of what is free),
    at most ``max_chunk`` and N, a multiple of the device count."""
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        avail = 2 ** 31
    by_mem = max(1, int(avail // 8 // BYTES_PER_CASE))
    c = min(n_cases, max_chunk, by_mem)
    return max(n_dev, (c // n_dev) * n_dev) if c >= n_dev else c


# ------------------------------------------------------------------------------ rows

def metric_rows(m: dict, phiinf1: float) -> list[dict]:
    """Per-run metric columns (``METRIC_COLUMNS``) from a batched metrics dict."""
    B = len(m["max_abs_e1"])
    rows = []
    for j in range(B):
        vf = m["violation_fraction_per_surface"][j]
        div = bool(m["diverged"][j])
        rows.append({
            "max_abs_e1": float(m["max_abs_e1"][j]),
            "max_abs_e1_after": float(m["max_abs_e1_after"][j]),
            "max_abs_e1_over_phiinf1": float(m["max_abs_e1"][j]) / phiinf1,
            "rms_e1": float(m["rms_e1"][j]),
            "rms_e1_after": float(m["rms_e1_after"][j]),
            "iae_e1": float(m["iae_e1"][j]),
            # any sample with |e1| >= F1; a diverged run has left the funnel by definition
            "violated": int(float(m["violation_fraction"][j]) > 0 or div),
            "violation_fraction": float(m["violation_fraction"][j]),
            "vf_s1": float(vf[0]), "vf_s2": float(vf[1]), "vf_s3": float(vf[2]), "vf_s4": float(vf[3]),
            "max_violation_depth": float(m["max_violation_depth"][j]),
            "peak_abs_u": float(m["peak_abs_u"][j]),
            "tv_u": float(m["tv_u"][j]),
            "diverged": int(div),
            "t_diverged": float(m["t_diverged"][j]),
        })
    return rows


def _fmt(v) -> str:
    if isinstance(v, float):
        return repr(v)  # round-trips exactly
    return str(v)


def rows_to_csv(rows: Sequence[dict], columns: Sequence[str]) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r[c]) for c in columns])
    return buf.getvalue()


def read_csv(path: str) -> list[dict]:
    """Rows of a runs/part CSV with numbers parsed (int, float or string)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: _parse(v) for k, v in r.items()} for r in rows]


def _parse(s: str):
    for cast in (int, float):
        try:
            return cast(s)
        except ValueError:
            pass
    return s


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
    cfg_path = os.path.join(out, "config.json")
    config = {**config, "metric_columns": list(METRIC_COLUMNS)}
    fp = fingerprint(config)
    code = code_hash()
    if jax.process_count() > 1:
        if chunk is None:
            raise ValueError("--chunk is required when running on several processes "
                             "(the automatic size depends on each host's free memory)")
        if jax.process_index() != 0:  # process 0 checks and writes the folder
            return int(chunk)
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} exists and is not a directory")
    have = os.path.exists(cfg_path)
    if have:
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
    if chunk is None:
        chunk = auto_chunk(n_cases, n_devices())
    os.makedirs(os.path.join(out, "parts"), exist_ok=True)
    io.write_json(cfg_path, {"kind": kind, "fingerprint": fp, "code": code, "chunk": int(chunk), "n_cases": n_cases,
                             "config": json.loads(json.dumps(config, default=_json_default))})
    return int(chunk)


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


def _part_path(out: str, c: int) -> str:
    return os.path.join(out, "parts", f"chunk_{c:06d}.csv")


def run_study(study: Study, out: str, chunk: int, progress: bool = True,
              log: Callable = print) -> list[dict]:
    """Evaluate every missing chunk, then merge all parts into ``out/runs.csv``; return the rows."""
    from tqdm import tqdm

    columns = ("controller", *study.meta_columns, *METRIC_COLUMNS)
    n_chunks = -(-study.n_cases // chunk)
    writer = jax.process_index() == 0
    for stale in glob.glob(os.path.join(out, "parts", "*.tmp*")) if writer else []:  # left by a killed process
        os.remove(stale)
    todo = [c for c in range(n_chunks) if not os.path.exists(_part_path(out, c))]
    nctl = len(study.controllers)
    done_runs = sum(min(chunk, study.n_cases - c * chunk) for c in range(n_chunks) if c not in set(todo)) * nctl
    if done_runs:
        log(f"resuming: {n_chunks - len(todo)} of {n_chunks} chunks already done")
    phiinf1 = float(np.asarray(study.spec.phiinf)[0])
    pause = float(os.environ.get(PAUSE_ENV, "0") or 0)
    bar = tqdm(total=study.n_cases * nctl, initial=done_runs, unit="run", disable=not progress,
               file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
    for c in todo:
        idx = np.arange(c * chunk, min((c + 1) * chunk, study.n_cases))
        meta = study.meta(idx)
        rows = []
        for ctl in study.controllers:
            params, plant, ref = study.inputs(ctl, idx)
            m = evaluate(ctl, study.cfgs[ctl], params, plant, ref, study.spec, pad_to=chunk)
            for md, mr in zip(meta, metric_rows(m, phiinf1)):
                rows.append({"controller": ctl, **md, **mr})
            bar.update(len(idx))
        if writer:
            io.write_text(_part_path(out, c), rows_to_csv(rows, columns))
        if pause:
            time.sleep(pause)
    bar.close()
    if not writer:
        return []  # other processes of a multi-host run only compute their shards
    return merge(out, study.controllers, columns, n_chunks)


def merge(out: str, controllers: Sequence[str], columns: Sequence[str], n_chunks: int) -> list[dict]:
    rows = []
    for c in range(n_chunks):
        rows.extend(read_csv(_part_path(out, c)))
    order = {c: i for i, c in enumerate(controllers)}
    rows.sort(key=lambda r: (order[r["controller"]], r["case"]))
    io.write_text(os.path.join(out, "runs.csv"), rows_to_csv(rows, columns))
    return rows


def tile(tree, n: int):
    """A pytree of one controller's parameters repeated along a new leading axis of size n."""
    return jax.tree_util.tree_map(
        lambda x: np.broadcast_to(np.asarray(x, dtype=float), (n,) + np.shape(x)).copy(), tree)


def record_runs(controller: str, cfg: SimConfig, params, plant, ref, spec: FunnelParams):
    """Full trajectories (``Record``, leading batch axis) of a few runs, for figures."""
    def one(p, pl, r):
        return rollout(controller, p, pl, r, spec, cfg.replace(record=True), None, jit=False).record
    return jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one))(params, plant, ref))
