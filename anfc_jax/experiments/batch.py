"""Chunked, sharded and resumable batch studies: the chunk loop over ``engine`` and ``storage``.

A *study* (``engine.Study``) is a fixed list of cases (case i = one reference and one plant
draw, or one sweep point and reference) run by one or more controllers. ``run_study``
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
from .engine import (DEFAULT_MAX_CHUNK, LANES, Study, auto_chunk, chunk_cache, evaluate, n_devices,  # noqa: F401
                     record_runs, run_sensors, stack, tile)
from .storage import (DEMAND_COLUMNS, METRIC_COLUMNS, fingerprint, merge, metric_rows, prepare, read_csv,  # noqa: F401
                      rows_to_csv)


def _done_runs(study: Study, chunk: int, n_chunks: int, todo: list) -> int:
    skip = set(todo)
    return sum(min(chunk, study.n_cases - c * chunk) for c in range(n_chunks) if c not in skip) * len(study.controllers)


def run_study(study: Study, out: str, chunk: int, progress: bool = True,
              log: Callable = print) -> list[dict]:
    """Evaluate every missing chunk, then merge all parts into ``out/runs.csv``; return the rows."""
    from tqdm import tqdm

    metric_columns = study.metric_columns or METRIC_COLUMNS
    columns = ("controller", *study.meta_columns, *metric_columns)
    n_chunks = -(-study.n_cases // chunk)
    writer = jax.process_index() == 0
    if writer:
        storage.remove_stale(out)
    todo = storage.missing_chunks(out, n_chunks)
    done_runs = _done_runs(study, chunk, n_chunks, todo)
    if done_runs:
        log(f"resuming: {n_chunks - len(todo)} of {n_chunks} chunks already done")
    phiinf1 = float(np.asarray(study.spec.phiinf)[0])
    bar = tqdm(total=study.n_cases * len(study.controllers), initial=done_runs, unit="run",
               disable=not progress, file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
    for c in todo:
        idx = np.arange(c * chunk, min((c + 1) * chunk, study.n_cases))
        meta = study.meta(idx)
        rows = []
        for ctl in study.controllers:
            params, plant, ref = study.inputs(ctl, idx)
            m = evaluate(ctl, study.cfgs[ctl], params, plant, ref, study.spec, pad_to=chunk,
                         sensor=study.sensors(idx))
            rows.extend({"controller": ctl, **md, **mr}
                        for md, mr in zip(meta, metric_rows(m, phiinf1, metric_columns)))
            bar.update(len(idx))
        if writer:
            storage.write_part(out, c, rows, columns)
    bar.close()
    if not writer:
        return []  # other processes of a multi-host run only compute their shards
    return storage.merge(out, study.controllers, columns, n_chunks)
