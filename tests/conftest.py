"""Shared test set-up; the conventions are in docs/architecture.md ("Tests").

- x64 on for every test (the library's numbers are float64);
- ``@pytest.mark.slow``: long end-to-end runs (real CLIs in subprocesses, several processes,
  old-commit checks, fuzzers that simulate); ``-m "not slow"`` is the quick tier;
- closed-loop runs use ``loop_cfg`` (the default preset's [sim] over ``LOOP_HORIZON``) unless
  their assertion needs another horizon: runs of one controller with the same config and
  reference shapes share one compiled program for the whole session (a new horizon, transient
  or structure is a new compilation, a few seconds each on a 2-core machine);
- ``subprocess_env``: the environment of every test's subprocesses, with one persistent
  compilation cache for the whole session (and every pytest-xdist worker), so a program that
  one subprocess compiled is loaded, not compiled, by the next.
"""
import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.devices()  # start the backend with one CPU device: a CLI called in-process (compare and sweep
# default to --cpu-devices auto) then keeps it instead of splitting the test process's host

LOOP_HORIZON = 3.0  # s: the closed-loop tests' horizon (the default transient, 2 s, lies inside it)


@pytest.fixture(scope="session")
def default():
    """The ``default`` preset."""
    from anfc_jax.config import presets

    return presets.get("default")


@pytest.fixture(scope="session")
def loop_cfg(default):
    """The SimConfig of the closed-loop tests: the default preset's over LOOP_HORIZON."""
    return default.sim.replace(horizon=LOOP_HORIZON)


@pytest.fixture(scope="session")
def jax_cache_dir(tmp_path_factory) -> str:
    """One compilation-cache folder per session, shared by the xdist workers (their temporary
    folders are siblings) and by the subprocesses of every test module."""
    base = tmp_path_factory.getbasetemp()
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "jaxcache"
    folder.mkdir(exist_ok=True)
    return str(folder)


@pytest.fixture(scope="session")
def subprocess_env(jax_cache_dir):
    """Environment of the tests' subprocesses: the session's persistent compilation cache (keeps
    those tests short) and one CPU device unless a test sets XLA_FLAGS itself."""
    e = dict(os.environ)
    e["JAX_COMPILATION_CACHE_DIR"] = jax_cache_dir
    e["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    e["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
    e["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"  # compare/sweep default to auto
    return e
