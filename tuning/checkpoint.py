"""Checkpoints of a tuning job: ``DIR/checkpoint.npz``, written atomically (temp file + rename).

A checkpoint holds Adam's state as arrays (``optimize.state_to_arrays``) and one JSON entry
``meta``: the configuration fingerprint, the engine's state (start record, validations, the
best validated point, rollouts spent, finished CMA-ES stages) and Adam's scalar state (step,
history, ...). ``restore`` reads one back for ``--resume`` and refuses,
with one line naming the file and what is wrong, a file that is not a readable ``.npz``
(truncated, another format), one that is not an ``anfc-tune`` checkpoint, one written by
another configuration, and one whose arrays do not fit this configuration. Nothing is
written before these checks pass.
"""
from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np

from anfc_jax import files

from . import optimize
from .config import first_difference, lookup

NAME = "checkpoint.npz"
META_KEYS = ("fingerprint", "engine", *optimize.META)


def path_in(out: str) -> str:
    return os.path.join(out, NAME)


def save(path: str, fp: dict, engine_state: dict, state: dict) -> None:
    meta = {"fingerprint": fp, "engine": engine_state, **{k: state[k] for k in optimize.META}}
    arrays = optimize.state_to_arrays(state)
    arrays["meta"] = np.array(json.dumps(meta, default=float))
    files.write_npz(path, **arrays)


def load(path: str) -> tuple[dict, dict]:
    """(arrays, meta) of a checkpoint file; ValueError naming the file if it is not one."""
    where = f"--resume: checkpoint {path!r}"
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - BadZipFile, EOFError, OSError, ValueError, ...
        raise ValueError(f"{where} is not a readable .npz file (truncated or another format): "
                         f"{type(exc).__name__}: {exc}") from None
    if not isinstance(arrays, dict) or "meta" not in arrays:
        raise ValueError(f"{where} is not an anfc-tune checkpoint: it has no 'meta' entry "
                         f"(entries: {sorted(arrays)[:6]})")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except ValueError as exc:
        raise ValueError(f"{where} is not an anfc-tune checkpoint: 'meta' is not JSON ({exc})") from None
    missing = [k for k in META_KEYS if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise ValueError(f"{where} is not an anfc-tune checkpoint: 'meta' lacks {missing}")
    return arrays, meta


def check_out(out: str, resume: bool, overwrite: bool) -> None:
    """Refuse an --out that cannot take this job (before anything is written)."""
    files.check_out(out)
    ck = path_in(out)
    if resume and not os.path.exists(ck):
        raise ValueError(f"--resume: no checkpoint in --out {out!r} ({NAME} not found)")
    if not resume and os.path.exists(ck) and not overwrite:
        raise ValueError(f"--out {out!r} already holds a checkpoint; pass --resume to continue it or "
                         f"--overwrite to start again")


def _state(path: str, arrays: dict, meta: dict, adam: optimize.AdamConfig, size: int) -> dict:
    """The optimiser state of a checkpoint, checked against this configuration's shapes."""
    where = f"--resume: checkpoint {path!r}"
    template = optimize.init_state(jnp.zeros(size), adam)
    want = optimize.state_to_arrays(template)
    for k, a in want.items():
        got = arrays.get(k)
        if got is None or got.shape != a.shape or got.dtype.kind != a.dtype.kind:
            found = "is missing" if got is None else f"is {got.dtype} {got.shape}"
            raise ValueError(f"{where} does not fit this configuration: array {k!r} {found}, "
                             f"expected {a.dtype} {a.shape}")
    try:
        return optimize.state_from_arrays(arrays, meta, adam)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where} has an unreadable optimiser state: {exc}") from None


def restore(path: str, fp: dict, adam: optimize.AdamConfig, size: int, starts) -> tuple[dict, dict]:
    """(engine state, Adam state) of the checkpoint at ``path`` for a job with fingerprint
    ``fp``, ``size`` tuned entries and start candidate names ``starts``; ValueError if it cannot
    be resumed here."""
    arrays, meta = load(path)
    d = first_difference(meta["fingerprint"], fp) if isinstance(meta["fingerprint"], dict) else "fingerprint"
    if d:
        raise ValueError(f"--resume: checkpoint {path!r} was written by a different configuration: "
                         f"{d} = {lookup(meta['fingerprint'], d)!r} there, {lookup(fp, d)!r} now; "
                         f"resume with the same options or choose another --out")
    eng = meta["engine"]
    start = eng.get("start") if isinstance(eng, dict) else None
    if not isinstance(start, dict) or start.get("name") not in starts or len(start.get("u0", ())) != size:
        raise ValueError(f"--resume: checkpoint {path!r} has a start record that does not fit this "
                         f"configuration (start {str(start)[:80]!r})")
    return eng, _state(path, arrays, meta, adam, size)
