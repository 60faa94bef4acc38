"""Shared CLI behaviour: bad input prints one line and exits with status 2."""
from __future__ import annotations

import argparse
import os
import sys

from .. import files


class UsageError(ValueError):
    """Bad input detected by a CLI (same handling as ValueError)."""


class Parser(argparse.ArgumentParser):
    """argparse whose own errors raise UsageError, so ``guarded`` prints one line, exit 2."""

    def error(self, message):
        raise UsageError(message)


def guarded(prog: str, fn, argv=None) -> int:
    """Run fn(argv); a ValueError becomes 'prog: error: message' on stderr and exit status 2."""
    try:
        return fn(argv) or 0
    except ValueError as exc:
        msg = " ".join(str(exc).split())
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2


def enable_x64(dtype: str) -> None:
    """Set JAX precision; only CLI entry points and tests/conftest.py call this."""
    import jax

    if dtype not in ("float32", "float64"):
        raise ValueError(f"--dtype must be float32 or float64, got {dtype!r}")
    jax.config.update("jax_enable_x64", dtype == "float64")


def prepare_out(path: str) -> str:
    """The --out folder, created (``files.check_out`` refuses a path that is a file)."""
    os.makedirs(files.check_out(path), exist_ok=True)
    return path
