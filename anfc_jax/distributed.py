"""Several processes (on one machine or many) without a hand-written launcher.

Every batch command (``anfc compare``, ``anfc sweep``, ``anfc study``, ``anfc-tune``) takes

    --coordinator HOST:PORT --num-processes N --process-id I      (all three, or none)
    --distributed auto                                            (the cluster's own detection)

and calls ``initialize(args)`` before any JAX computation. On CPU hosts the cross-process
collectives use gloo (``jax_cpu_collectives_implementation``). Afterwards ``jax.devices()``
lists every process's devices; the batch engine shards over all of them, only process 0
writes files (``is_writer``), and results come back with ``multihost_utils``.

``--cpu-devices N|auto`` splits a CPU host into N JAX devices (``jax_num_cpu_devices``; auto:
one per core), each running its share of the batch on its own core: XLA:CPU spreads one
device's small per-sample kernels over the cores poorly (the ANFC loop at B = 4096 ran
7.3e6–8.5e6 steps/s on one device with 2 threads, 8.7e6 pinned to one core, 1.3e7–1.8e7 on
2 devices on the 2-core benchmark machine). Every batch command defaults to auto, with
results bitwise the same on any device count: ``anfc compare`` and ``anfc sweep`` run
fixed-width shards with one program per device (``engine.evaluate``), and so do ``anfc-tune``
and ``anfc study`` for the tuning loss and its gradient (``tuning.shards``: per-run losses of
fixed-width shards, the batch's aggregate and budget penalty combined in shard order, the
gradient as the shards' pull-backs with the aggregate's weights). With several processes the
default is one device per process.
"""
from __future__ import annotations

import argparse

_STARTED = {"done": False}


def _cpu_devices(text: str):
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1 or 'auto', got {text!r}")
    return n


def add_arguments(p: argparse.ArgumentParser, cpu_default=1) -> None:
    """The device and process options; ``cpu_default`` is the command's ``--cpu-devices``
    default (1 or "auto"; several processes take 1 per process unless it is given)."""
    g = p.add_argument_group("devices and processes")
    g.add_argument("--cpu-devices", type=_cpu_devices, default=None, metavar="N|auto",
                   help=f"JAX devices a CPU host is split into (auto: one per core; default {cpu_default}, "
                        "1 per process with several processes); ignored when XLA_FLAGS sets "
                        "--xla_force_host_platform_device_count")
    p.set_defaults(cpu_devices_default=cpu_default)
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


def cpu_device_count(value) -> int:
    """Devices for ``--cpu-devices`` (auto: the cores this process may use)."""
    if value != "auto":
        return int(value)
    import os
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cpu_devices(args, several: bool = False):
    """The ``--cpu-devices`` value in force: as given, else the command's default (1 for a
    process of a multi-process run)."""
    value = getattr(args, "cpu_devices", None)
    if value is not None:
        return value
    return 1 if several else getattr(args, "cpu_devices_default", 1)


def set_cpu_devices(value) -> None:
    """Split the CPU backend into ``value`` devices (before JAX starts its backends); a device
    count already in XLA_FLAGS wins, and a started backend is left as it is."""
    import os
    if value is None or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    import jax
    n = cpu_device_count(value)
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backends already initialised (e.g. a caller computed before): keep them
        pass


def initialize(args) -> bool:
    """Split the CPU host (``--cpu-devices``), then join the process group described by ``args``
    (no-op for one process). True if joined."""
    kw = settings(args)
    set_cpu_devices(cpu_devices(args, several=kw is not None))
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
