"""Batch evaluation engine: many closed-loop runs as fixed-width vmapped shards on every device.

Each call evaluates a stacked batch of (params, plant, ref) with the metrics-only rollout of
one controller as **shards of a fixed width S** (``shard_size``: at most SHARD, a multiple of
LANES, fixed by the chunk size, never by the device count). The shards are spread over all
visible devices in contiguous blocks; every device runs its shards one after the other with
the same one-device program of width S (compiled once per device, the devices side by side
in threads). So every run is computed by the same code whatever the number of devices or
processes, and ``runs.csv`` is byte-identical on 1, 2 or N devices and processes (tests in
test_multiprocess.py and test_compare_batch.py). Batches are padded to whole shards on every
device so that chunks of any length share one compiled program.

Several hosts: call ``jax.distributed.initialize()`` before anything else in every process
(see docs/compare.md); ``jax.devices()`` then lists all hosts' devices, every process builds
the same inputs, runs the shards of its own devices and gets the others' metrics with
``multihost_utils.process_allgather``.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..sim.params import FunnelParams, SimConfig
from ..sim import sensor as sensor_mod
from ..sim.rollout import narrow, rollout
from ..sim.trees import pad_rows, stack, tile  # noqa: F401 (stack, tile: re-exported by batch)

DEFAULT_MAX_CHUNK = 512
LANES = 8  # shard widths are multiples of this (SIMD width of float64 on AVX-512)
SHARD = 64  # the widest shard: runs vectorised together in one program (see shard_size)
BYTES_PER_CASE = 256 * 1024  # generous estimate for a metrics-only vmapped rollout and its inputs


@dataclasses.dataclass(frozen=True)
class Job:
    """A batch job: a fixed list of cases run by one or more controllers (the word "study"
    is kept for ``anfc study``). ``inputs(controller, idx)`` gives stacked (params, plant, ref) for case
    indices ``idx``; ``meta(idx)`` gives one dict of descriptive columns per case."""

    n_cases: int
    controllers: tuple
    cfgs: dict  # controller -> SimConfig (record=False is forced)
    spec: FunnelParams  # violations of every controller are counted against this funnel
    inputs: Callable
    meta: Callable
    meta_columns: tuple
    sensor: Any = None  # SensorParams of every controller's sim.sensor (None: ideal sensors)
    noise_index: Optional[Callable] = None  # case indices -> run indices of the noise seeds (default: same)
    metric_columns: tuple = ()  # per-run metric columns (() = storage.METRIC_COLUMNS)

    def sensors(self, idx):
        """Stacked SensorParams of cases ``idx`` (per-run noise seeds), or None."""
        return run_sensors(self.sensor, idx if self.noise_index is None else self.noise_index(idx))


def run_sensors(sensor, runs):
    """``sensor`` (SensorParams or None) stacked for runs ``runs`` with their own noise seeds, a
    pure function of (sensor.seed, run index): chunking, sharding and resuming do not change a
    run's noise, and every controller sees the same noise on the same case."""
    if sensor is None:
        return None
    runs = np.asarray(runs)
    seeds = np.asarray(sensor_mod.run_seeds(int(sensor.seed), runs))
    return tile(sensor, len(runs))._replace(seed=seeds)


def n_devices() -> int:
    return len(jax.devices())


def shard_size(chunk: int) -> int:
    """The shard width S of a job run in chunks of ``chunk`` cases: min(SHARD, chunk rounded
    up to a multiple of LANES). The chunk size never depends on the device count, so neither
    does the program a run goes through (and hence its bits)."""
    n = max(1, int(chunk))
    return min(SHARD, -(-n // LANES) * LANES)


@functools.lru_cache(maxsize=64)
def shard_metrics_fn(controller: str, cfg: SimConfig):
    """The jitted, vmapped metrics function of one shard (any width; one program per width
    and device). With a non-ideal ``cfg.sensor`` it takes a sixth argument, the stacked
    SensorParams."""
    ideal = cfg.sensor.ideal

    def one(params, plant, ref, spec, x0, sensor=None):
        return rollout(controller, params, plant, ref, spec, cfg, x0, jit=False, sensor=sensor).metrics

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None, None) + (() if ideal else (0,))))


def _run_shards(fn, device, shards, shared):
    """Dispatch every shard of ``shards`` (host trees) on ``device``, then bring the metrics
    back: a list of host dicts, one per shard. The first call compiles for the device."""
    put = jax.device_put(shared, device)
    outs = []
    for x in shards:
        x = jax.device_put(x, device)
        outs.append(fn(*x[:3], *put, *x[3:]))
    return [jax.tree_util.tree_map(np.asarray, o) for o in outs]


def place(tree, sharding):
    """Host arrays -> global arrays laid out by ``sharding`` (works on one host or several)."""
    dtype = jnp.result_type(float)

    def put(x):
        x = np.asarray(x)
        x = x if np.issubdtype(x.dtype, np.integer) else x.astype(dtype)  # noise seeds stay integers
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])
    return jax.tree_util.tree_map(put, tree)


def evaluate(controller: str, cfg: SimConfig, params, plant, ref, spec: FunnelParams,
             pad_to: Optional[int] = None, n_dev: Optional[int] = None, sensor=None,
             shard: Optional[int] = None) -> dict:
    """Metrics (host numpy arrays, leading axis B) of B runs, in shards of ``shard`` runs
    (default ``shard_size(max(B, pad_to))``: pass the chunk size as ``pad_to``) spread over
    ``n_dev`` devices.

    params, plant and ref are stacked along axis 0. The batch is padded to ``pad_to`` and to
    whole shards, every device of this process runs its contiguous block of shards with the
    one program of width ``shard`` (compiled for each device, concurrently), and several
    processes exchange their shards' metrics. A run's numbers depend on ``shard`` only, not
    on the device or process count: bitwise (tests/test_shards.py). (One SPMD program over a
    mesh was not: XLA optimises a partitioned module differently from a one-device module,
    and the last bits of some runs moved; a different width may move them too, as XLA
    vectorises lanes differently.)
    """
    n_dev = n_dev or n_devices()
    B = int(np.shape(jax.tree_util.tree_leaves(ref)[0])[0])
    size = max(B, pad_to or 0)
    shard = int(shard or shard_size(size))
    if shard < 1 or shard % LANES:
        raise ValueError(f"evaluate: shard must be a positive multiple of {LANES}, got {shard}")
    per_dev = -(-size // (n_dev * shard))  # shards per device
    n_shards = per_dev * n_dev
    cfg = narrow(cfg, plant, ref, params)  # static structure of the chunk (zero terms left out, m = 0.5)
    fn = shard_metrics_fn(controller, cfg.replace(record=False))
    if not cfg.sensor.ideal and sensor is None:
        raise ValueError("evaluate: the sim's sensor is not ideal; pass the stacked SensorParams")
    batched = (params, plant, ref) if cfg.sensor.ideal else (params, plant, ref, sensor)
    host = _as_host(pad_rows(batched, n_shards * shard))
    shared = _as_host((spec, np.zeros(4)))
    devices = jax.devices()[:n_dev]
    mine = [(d, range(j * per_dev, (j + 1) * per_dev)) for j, d in enumerate(devices)
            if d.process_index == jax.process_index()]

    def work(item):
        d, ids = item
        parts = [jax.tree_util.tree_map(lambda x, i=i: x[i * shard:(i + 1) * shard], host) for i in ids]
        return list(ids), _run_shards(fn, d, parts, shared)

    if len(mine) == 1:
        done = [work(mine[0])]
    else:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(len(mine)) as ex:  # the devices compile and run side by side
            done = list(ex.map(work, mine))
    by_shard = {i: o for ids, outs in done for i, o in zip(ids, outs)}
    keys = sorted(next(iter(by_shard.values())))
    if jax.process_count() > 1:
        by_shard = _exchange(by_shard, keys, n_shards, shard)
    return {k: np.concatenate([by_shard[i][k] for i in range(n_shards)])[:B] for k in keys}


def _as_host(tree):
    """Host numpy arrays in the computation's float dtype (integer noise seeds stay integers)."""
    dtype = jnp.result_type(float)

    def conv(x):
        x = np.asarray(x)
        return x if np.issubdtype(x.dtype, np.integer) or x.dtype == bool else x.astype(dtype)
    return jax.tree_util.tree_map(conv, tree)


def _exchange(by_shard: dict, keys, n_shards: int, shard: int) -> dict:
    """Every process's shards' metrics on every process (``process_allgather`` of a full-size
    buffer per process, in which each shard is taken from the process that computed it)."""
    from jax.experimental import multihost_utils

    owner = np.full(n_shards, -1, np.int64)
    for i in by_shard:
        owner[i] = jax.process_index()
    owners = np.asarray(multihost_utils.process_allgather(owner)).max(axis=0)
    some = next(iter(by_shard.values()))
    out = {}
    for k in keys:
        buf = np.zeros((n_shards * shard,) + some[k].shape[1:], some[k].dtype)
        for i, o in by_shard.items():
            buf[i * shard:(i + 1) * shard] = o[k]
        out[k] = np.asarray(multihost_utils.process_allgather(buf))  # (n_proc, n_shards·shard, ...)
    return {i: {k: out[k][owners[i], i * shard:(i + 1) * shard] for k in keys} for i in range(n_shards)}


def auto_chunk(n_cases: int, n_dev: int, max_chunk: int = DEFAULT_MAX_CHUNK) -> int:
    """Cases per chunk: at most N, the available memory / BYTES_PER_CASE budget (1/8 of what
    is free) and ``max_chunk`` (raised to one shard per device where there are more than
    ``max_chunk / SHARD`` devices), in whole shards of SHARD runs once above SHARD."""
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        avail = 2 ** 31
    by_mem = max(1, int(avail // 8 // BYTES_PER_CASE))
    return whole_shards(min(n_cases, max(max_chunk, SHARD * n_dev), by_mem))


def whole_shards(c: int) -> int:
    """``c`` rounded down to whole shards of SHARD runs when above SHARD (at least 1)."""
    return max(1, int(c if c <= SHARD else (c // SHARD) * SHARD))


def chunk_cache(make: Callable) -> Callable:
    """``make(idx)`` remembered for the last chunk only: a chunk's inputs are built once and
    read by every controller (and by ``Job.meta``) before the next chunk starts."""
    memo = {}

    def cached(idx):
        key = (int(idx[0]), len(idx))
        if key not in memo:
            memo.clear()
            memo[key] = make(idx)
        return memo[key]
    return cached


def record_runs(controller: str, cfg: SimConfig, params, plant, ref, spec: FunnelParams, sensor=None):
    """Full trajectories (``Record``, leading batch axis) of a few runs, for figures."""
    def one(p, pl, r, s):
        return rollout(controller, p, pl, r, spec, cfg.replace(record=True), None, jit=False, sensor=s).record
    rec = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None if sensor is None else 0)))(params, plant, ref, sensor)
    return jax.tree_util.tree_map(np.asarray, rec)
