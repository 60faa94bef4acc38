"""Chunked, sharded and resumable batch jobs: the chunk loop over ``engine`` and ``storage``.

A *job* (``engine.Job``) is a fixed list of cases (case i = one reference and one plant
draw, or one sweep point and reference) run by one or more controllers. ``run_job``
evaluates it chunk by chunk (``engine.evaluate``: one jitted, sharded vmap per controller)
and stores each finished chunk atomically (``storage.write_part``); a resumed run skips the
chunks present. Case inputs are a pure function of (configuration, case index), so a resumed
run ends with exactly the rows of an uninterrupted one. Only process 0 of a multi-host run
writes files.

The names of ``engine`` and ``storage`` that callers use are re-exported here.
"""
from __future__ import annotations

import sys
from typing import Callable

import jax
import numpy as np

from . import storage
from .engine import (DEFAULT_MAX_CHUNK, LANES, SHARD, Job, auto_chunk, chunk_cache, evaluate,  # noqa: F401
                     n_devices, record_runs, run_sensors, shard_size, stack, tile)
from .storage import (DEMAND_COLUMNS, METRIC_COLUMNS, fingerprint, merge, metric_rows, prepare, read_csv,  # noqa: F401
                      rows_to_csv)


def _done_runs(job: Job, chunk: int, n_chunks: int, todo: list) -> int:
    skip = set(todo)
    return sum(min(chunk, job.n_cases - c * chunk) for c in range(n_chunks) if c not in skip) * len(job.controllers)


def run_job(job: Job, out: str, chunk: int, progress: bool = True,
              log: Callable = print) -> list[dict]:
    """Evaluate every missing chunk, then merge all parts into ``out/runs.csv``; return the rows."""
    from tqdm import tqdm

    metric_columns = job.metric_columns or METRIC_COLUMNS
    columns = ("controller", *job.meta_columns, *metric_columns)
    n_chunks = -(-job.n_cases // chunk)
    writer = jax.process_index() == 0
    if writer:
        storage.remove_stale(out)
    todo = storage.missing_chunks(out, n_chunks)
    done_runs = _done_runs(job, chunk, n_chunks, todo)
    if done_runs:
        log(f"resuming: {n_chunks - len(todo)} of {n_chunks} chunks already done")
    phiinf1 = float(np.asarray(job.spec.phiinf)[0])
    shard = shard_size(chunk)  # the job's shard width: the same on any device count
    bar = tqdm(total=job.n_cases * len(job.controllers), initial=done_runs, unit="run",
               disable=not progress, file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
    for c in todo:
        idx = np.arange(c * chunk, min((c + 1) * chunk, job.n_cases))
        meta = job.meta(idx)
        rows = []
        for ctl in job.controllers:
            params, plant, ref = job.inputs(ctl, idx)
            m = evaluate(ctl, job.cfgs[ctl], params, plant, ref, job.spec, pad_to=chunk,
                         sensor=job.sensors(idx), shard=shard)
            rows.extend({"controller": ctl, **md, **mr}
                        for md, mr in zip(meta, metric_rows(m, phiinf1, metric_columns)))
            bar.update(len(idx))
        if writer:
            storage.write_part(out, c, rows, columns)
    bar.close()
    if not writer:
        return []  # other processes of a multi-host run only compute their shards
    return storage.merge(out, job.controllers, columns, n_chunks)

