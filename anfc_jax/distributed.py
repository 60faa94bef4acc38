"""Several processes (on one machine or many) without a hand-written launcher.

Every batch command (``anfc compare``, ``anfc sweep``, ``anfc study``, ``anfc-tune``) takes

    --coordinator HOST:PORT --num-processes N --process-id I      (all three, or none)
    --distributed auto                                            (the cluster's own detection)

and calls ``initialize(args)`` before any JAX computation. On CPU hosts the cross-process
collectives use gloo (``jax_cpu_collectives_implementation``). Afterwards ``jax.devices()``
lists every process's devices; the batch engine shards over all of them, only process 0
writes files (``is_writer``), and results come back with ``multihost_utils``.
"""
from __future__ import annotations

import argparse

_STARTED = {"done": False}


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("several processes")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordinator (with --num-processes and --process-id)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="number of processes")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process, 0..N-1")
    g.add_argument("--distributed", default="off", choices=("off", "auto"),
                   help="auto: jax.distributed.initialize() detects the cluster (SLURM, ...) itself")


def settings(args) -> dict | None:
    """Validated keyword arguments of ``jax.distributed.initialize``, or None for one process."""
    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    mode = getattr(args, "distributed", "off")
    if mode == "auto":
        if any(given):
            raise ValueError("--distributed auto detects the cluster itself; leave out --coordinator, "
                             "--num-processes and --process-id")
        return {}
    if not any(given):
        return None
    if not all(given):
        raise ValueError("--coordinator, --num-processes and --process-id go together; give all three "
                         "(or --distributed auto)")
    host, sep, port = args.coordinator.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--coordinator must be HOST:PORT with a port in 1..65535, got {args.coordinator!r}")
    n, i = args.num_processes, args.process_id
    if n < 1:
        raise ValueError(f"--num-processes must be an integer >= 1, got {n}")
    if not 0 <= i < n:
        raise ValueError(f"--process-id must be in 0..{n - 1} (--num-processes {n}), got {i}")
    return {"coordinator_address": args.coordinator, "num_processes": n, "process_id": i}


def initialize(args) -> bool:
    """Join the process group described by ``args`` (no-op for one process). True if joined."""
    kw = settings(args)
    if kw is None or _STARTED["done"]:
        return False
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kw)
    _STARTED["done"] = True
    return True


def is_writer() -> bool:
    """Only process 0 writes files."""
    import jax

    return jax.process_index() == 0


def describe() -> str:
    import jax

    d = jax.devices()
    return f"{len(d)} × {d[0].platform} device(s), {jax.process_count()} process(es)"


def broadcast_int(value: int) -> int:
    """Process 0's value on every process (chunk sizes must agree everywhere)."""
    import jax

    if jax.process_count() == 1:
        return int(value)
    import numpy as np
    from jax.experimental import multihost_utils

    return int(np.asarray(multihost_utils.broadcast_one_to_all(np.int64(value))))
