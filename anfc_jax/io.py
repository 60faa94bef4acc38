"""Crash-safe output: every file is written to a temporary name and renamed into place."""
from __future__ import annotations

import json
import os

import numpy as np


def _tmp(path: str) -> str:
    return f"{path}.tmp{os.getpid()}"


def read_text(path: str, what: str) -> str:
    """The UTF-8 text of a user's file, or ValueError("cannot read <what> 'path': reason")."""
    try:
        with open(path, "rb") as fh:
            return fh.read().decode("utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read {what} {path!r}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ValueError(f"cannot read {what} {path!r}: not UTF-8 text") from None


def write_text(path: str, text: str) -> None:
    tmp = _tmp(path)
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def write_json(path: str, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_npz(path: str, **arrays) -> None:
    tmp = _tmp(path) + ".npz"  # np.savez appends .npz to names without it
    np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
    os.replace(tmp, path)


def save_figure(fig, path: str, **kw) -> None:
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{os.getpid()}{ext}"
    fig.savefig(tmp, **kw)
    os.replace(tmp, path)
