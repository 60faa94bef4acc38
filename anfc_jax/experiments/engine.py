"""Batch evaluation engine: many closed-loop runs as one jitted, sharded ``vmap``.

Each call evaluates a stacked batch of (params, plant, ref) with the metrics-only rollout of
one controller, its batch axis sharded over all visible devices with a ``NamedSharding`` on a
1-D mesh ("batch"). Batches are padded to a fixed size (a multiple of LANES × the device
count) so that chunks of any length share one compiled program and a run's numbers do not
depend on the device count.

Several hosts: call ``jax.distributed.initialize()`` before anything else in every process
(see docs/compare.md); ``jax.devices()`` then lists all hosts' devices, every process builds
the same inputs, places its own shards with ``jax.make_array_from_callback`` and gets the
results back with ``multihost_utils.process_allgather``.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..sim.params import FunnelParams, SimConfig
from ..sim import sensor as sensor_mod
from ..sim.rollout import narrow, rollout
from ..sim.trees import stack, tile  # noqa: F401 (re-exported by batch)

DEFAULT_MAX_CHUNK = 512
LANES = 8  # per-device batch padded to a multiple of this (SIMD width of float64 on AVX-512)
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


@functools.lru_cache(maxsize=None)
def _mesh(n_dev: int) -> Mesh:
    return Mesh(np.array(jax.devices()[:n_dev]), ("batch",))


@functools.lru_cache(maxsize=64)
def sharded_metrics_fn(controller: str, cfg: SimConfig, n_dev: int):
    """(jitted vmapped metrics function, batch sharding, replicated sharding). With a non-ideal
    ``cfg.sensor`` the function takes a sixth argument, the stacked SensorParams."""
    mesh = _mesh(n_dev)
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    repl = NamedSharding(mesh, PartitionSpec())
    if cfg.sensor.ideal:
        def one(params, plant, ref, spec, x0):
            return rollout(controller, params, plant, ref, spec, cfg, x0, jit=False).metrics

        f = jax.vmap(one, in_axes=(0, 0, 0, None, None))
        return jax.jit(f, in_shardings=(shard, shard, shard, repl, repl), out_shardings=shard), shard, repl

    def one_s(params, plant, ref, spec, x0, sensor):
        return rollout(controller, params, plant, ref, spec, cfg, x0, jit=False, sensor=sensor).metrics

    f = jax.vmap(one_s, in_axes=(0, 0, 0, None, None, 0))
    return jax.jit(f, in_shardings=(shard, shard, shard, repl, repl, shard), out_shardings=shard), shard, repl


def place(tree, sharding):
    """Host arrays -> global arrays laid out by ``sharding`` (works on one host or several)."""
    dtype = jnp.result_type(float)

    def put(x):
        x = np.asarray(x)
        x = x if np.issubdtype(x.dtype, np.integer) else x.astype(dtype)  # noise seeds stay integers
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
             pad_to: Optional[int] = None, n_dev: Optional[int] = None, sensor=None) -> dict:
    """Metrics (host numpy arrays, leading axis B) of B runs, sharded over ``n_dev`` devices.

    params, plant and ref are stacked along axis 0. The batch is padded to ``pad_to`` (and to
    a multiple of LANES × the device count) so that chunks of any length share one compiled program.
    """
    n_dev = n_dev or n_devices()
    B = int(np.shape(jax.tree_util.tree_leaves(ref)[0])[0])
    size = max(B, pad_to or 0)
    # every device gets a multiple of LANES runs: all runs take the same vectorised code path,
    # so a run's numbers do not depend on how the devices are spread over processes (bitwise,
    # checked in the tests); another device count changes the per-device batch and may change
    # the last bits (measured: up to 3.5e-5 relative in one metric of 1536 rows, 1 vs 2 devices)
    size = -(-size // (n_dev * LANES)) * n_dev * LANES
    cfg = narrow(cfg, plant, ref, params)  # static structure of the chunk (zero terms left out, m = 0.5)
    fn, shard, repl = sharded_metrics_fn(controller, cfg.replace(record=False), n_dev)
    if not cfg.sensor.ideal and sensor is None:
        raise ValueError("evaluate: the sim's sensor is not ideal; pass the stacked SensorParams")
    batched = (params, plant, ref) if cfg.sensor.ideal else (params, plant, ref, sensor)
    args = place(_pad_rows(batched, size), shard)
    spec_g = place(spec, repl)
    x0 = place(np.zeros(4), repl)
    out = fn(*args[:3], spec_g, x0, *args[3:])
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
