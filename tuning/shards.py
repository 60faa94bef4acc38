"""Fixed-width shards of a tuning batch on every device: the same bits on any device count.

The tuning objective (``problem.Objective``) evaluates a batch of B cases as ``n = ⌈B/S⌉``
shards of a fixed width S (``width``: a function of B only, never of the device count; the
last shard padded by repeating its last case). Every shard goes through the same compiled
one-device program of width S; the shards are spread over the devices in contiguous blocks
(a device runs its shards one after the other, the devices side by side in threads), several
processes exchange their shards' results (``exchange``), and the host combines them in shard
order. So a shard's numbers, and everything combined from them, are bitwise the same on 1, 2
or N devices and processes (tests/test_tuning_devices.py), as in the batch engine of ``anfc
compare`` (``anfc_jax.experiments.engine.evaluate``).
"""
from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import jax
import numpy as np

from anfc_jax.experiments.engine import LANES, _as_host
from anfc_jax.sim.trees import pad_rows

SPLIT = 2  # a batch is cut into (up to) SPLIT shards, so that two devices share it
MAX_WIDTH = 256  # the widest shard (more shards beyond SPLIT·MAX_WIDTH cases)
# The narrowest shard, in lanes (cases × the population of a vmapped population): below it
# XLA:CPU's per-sample overhead (≈ 100 small kernels a step) dominates and a narrower shard
# costs about as much as a wider one. Measured (2-core CPU, ANFC, float64, T = 3000, loaded
# machine): the forward at 8, 16, 32, 64 lanes 0.32, 0.33, 0.54, 0.58 s; the forward and
# backward at 8, 16, 32 cases 1.4, 2.2, 3.3 s (best of 5); anfc-tune's step (B = 16, T = 6000)
# in two shards of 8 took 3.66 s on one device and 1.95 s on two, the whole batch in one
# program 1.95 s on one (benchmarks/tune_devices.py): a gradient shard is not cut below 16.
MIN_LANES = {"forward": 64, "grad": 16}


def _up(n: int) -> int:
    return -(-int(n) // LANES) * LANES


def width(B: int, kind: str = "forward", lanes: int = 1) -> int:
    """The shard width S of a batch of B cases for a program ``kind`` ("forward": value,
    evaluate, population; "grad": value_and_grad) that runs ``lanes`` rollouts per case:
    ⌈B/SPLIT⌉, at least MIN_LANES[kind]/lanes, at most B and MAX_WIDTH, rounded up to a
    multiple of LANES. It depends on the batch alone, so the program a case goes through
    (and hence its bits) does not depend on the device count."""
    B = max(1, int(B))
    need = max(-(-B // SPLIT), -(-MIN_LANES[kind] // max(1, int(lanes))))
    return min(_up(MAX_WIDTH), _up(need), _up(B))


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where the shards of one batch run: ``n_shards`` shards of ``width`` cases; ``mine``:
    (device, shard indices) of this process's devices, each a contiguous block."""

    size: int
    width: int
    n_shards: int
    mine: tuple

    def split(self, tree) -> list:
        """The host tree (leading axis = the batch) cut into the shards (the last one padded)."""
        host = _as_host(pad_rows(tree, self.n_shards * self.width))
        S = self.width
        return [jax.tree_util.tree_map(lambda x, i=i: x[i * S:(i + 1) * S], host) for i in range(self.n_shards)]

    def real(self, i: int) -> np.ndarray:
        """(S,) 1 for the cases of shard i that are in the batch, 0 for the padding."""
        return (np.arange(i * self.width, (i + 1) * self.width) < self.size).astype(float)


def layout(size: int, S: int | None = None, kind: str = "forward", lanes: int = 1) -> Layout:
    """The shards of a batch of ``size`` cases over all devices (``S``: the width, default
    ``width(size, kind, lanes)``)."""
    S = int(S or width(size, kind, lanes))
    if S < 1 or S % LANES:
        raise ValueError(f"shard width must be a positive multiple of {LANES}, got {S}")
    n_shards = -(-int(size) // S)
    devices = jax.devices()
    per_dev = -(-n_shards // len(devices))
    mine = tuple((d, tuple(range(j * per_dev, min((j + 1) * per_dev, n_shards)))) for j, d in enumerate(devices)
                 if d.process_index == jax.process_index() and j * per_dev < n_shards)
    return Layout(int(size), S, n_shards, mine)


def run(lay: Layout, fn: Callable, shared=()) -> dict:
    """{i: fn(i, device, shared on that device)} for this process's shards i, each on its
    device (``shared`` put on each device once); the devices side by side in threads (the
    first call compiles the program for each device). Outputs stay where fn left them."""
    def work(item):
        d, ids = item
        put = jax.device_put(shared, d)
        return {i: fn(i, d, put) for i in ids}

    if len(lay.mine) <= 1:  # (none: a process whose devices have no shard of a small batch)
        return work(lay.mine[0]) if lay.mine else {}
    with ThreadPoolExecutor(len(lay.mine)) as ex:
        done = list(ex.map(work, lay.mine))
    return {i: o for d in done for i, o in d.items()}


def to_host(outs: dict) -> dict:
    return {i: jax.tree_util.tree_map(np.asarray, o) for i, o in outs.items()}


def exchange(lay: Layout, own: dict, template) -> list:
    """Every shard's host result, in shard order, on every process. ``own``: this process's
    {i: host tree}; ``template``: the tree of one shard's result (ShapeDtypeStructs, every
    leaf of one float dtype) or a function that returns it (called with several processes
    only), for the shards of other processes."""
    if jax.process_count() == 1:
        return [own[i] for i in range(lay.n_shards)]
    from jax.experimental import multihost_utils

    template = template() if callable(template) else template
    leaves, tree = jax.tree_util.tree_flatten(template)
    dtype = np.dtype(leaves[0].dtype)
    if any(np.dtype(x.dtype) != dtype for x in leaves):
        raise TypeError("shards.exchange: every leaf of a shard's result must have one dtype")
    sizes = [int(np.prod(x.shape)) for x in leaves]
    owner = np.full(lay.n_shards, -1, np.int32)
    buf = np.zeros((lay.n_shards, sum(sizes)), dtype)
    for i, o in own.items():
        owner[i] = jax.process_index()
        buf[i] = np.concatenate([np.asarray(x, dtype).ravel() for x in jax.tree_util.tree_leaves(o)])
    owners = np.asarray(multihost_utils.process_allgather(owner)).max(axis=0)
    bufs = np.asarray(multihost_utils.process_allgather(buf))  # (processes, n_shards, L)
    out = []
    for i in range(lay.n_shards):
        row, pos, vals = bufs[owners[i], i], 0, []
        for x, n in zip(leaves, sizes):
            vals.append(row[pos:pos + n].reshape(x.shape))
            pos += n
        out.append(jax.tree_util.tree_unflatten(tree, vals))
    return out


def concat(outs: list, axis: int = 0):
    """The shards' results (host trees, in shard order) joined along ``axis``."""
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=axis), *outs)


def ordered_sum(xs: list) -> np.ndarray:
    """Σ xs in list order (host arrays): the same bits whatever computed each term."""
    total = np.array(xs[0], copy=True)
    for x in xs[1:]:
        total = total + x
    return total
