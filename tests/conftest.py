"""Shared test set-up; the conventions are in docs/architecture.md ("Tests").

- x64 on for every test (the library's numbers are float64);
- ``@pytest.mark.slow``: long end-to-end runs (real CLIs in subprocesses, several processes,
  old-commit checks, fuzzers that simulate); ``-m "not slow"`` is the quick tier;
- closed-loop runs use ``loop_cfg`` (the default preset's [sim] over ``LOOP_HORIZON``) unless
  their assertion needs another horizon: runs of one controller with the same config and
  reference shapes share one compiled program for the whole session (a new horizon, transient
  or structure is a new compilation, a few seconds each on a 2-core machine);
- one persistent compilation cache for the whole session: the test processes (every
  pytest-xdist worker) write the programs that take a second or more to compile into it, and
  ``subprocess_env``, the environment of every test's subprocesses, points them to it, so a
  program that one process compiled is loaded, not compiled, by the next (a subprocess that
  repeats an in-process run, a worker that meets another worker's tuning job).
"""
import os

os.environ.setdefault("ANFC_FAST_COMPILE", "1")  # XLA:CPU's faster-compiling emitters (anfc_jax/__init__.py)
import anfc_jax  # noqa: F401,E402 - first: it sets XLA_FLAGS before a backend starts
import jax  # noqa: E402
import pytest

from hypothesis import settings as _hypothesis_settings  # noqa: E402

# Fuzz tests draw the same examples on every run (the "ci" profile, the default): a failure is
# reproducible, and the suite's time does not depend on how many drawn presets happen to be valid
# (a valid one compiles a new loop: test_mutated_preset_value took 12-38 s with random draws);
# `--hypothesis-profile=explore` draws new examples each run.
_hypothesis_settings.register_profile("ci", derandomize=True, database=None)
_hypothesis_settings.register_profile("explore", derandomize=False)
_hypothesis_settings.load_profile("ci")

jax.config.update("jax_enable_x64", True)
jax.devices()  # start the backend with one CPU device: a CLI called in-process (compare and sweep
# default to --cpu-devices auto) then keeps it instead of splitting the test process's host

LOOP_HORIZON = 3.0  # s: the closed-loop tests' horizon (the default transient, 2 s, lies inside it)

# The files that take longest in the full suite, longest first (per-file sums of --durations on
# the 2-core machine). With --dist loadgroup a worker runs a whole file (its group, below), so the
# long files start first and the many short ones fill in after them; pyproject's addopts has
# --no-loadscope-reorder (xdist would otherwise order the files by their number of tests and
# start the long, few-test files last). Other files keep their order, after these. test_study comes
# after test_tuning_objective, whose gradient jobs are the study's (--quick): both are in the
# SAME_WORKER group below, so the study finds those programs compiled in its worker's memory.
LONGEST_FIRST = ("test_multiprocess.py", "test_tuning_objective.py", "test_tuning_starts.py", "test_core.py",
                 "test_tuning_cli.py", "test_identify.py", "test_study.py", "test_limits.py", "test_tuning_devices.py",
                 "test_ref_file.py", "test_benchmarks.py", "test_sensor.py", "test_bench_peer.py", "test_compare_batch.py",
                 "test_compare.py", "test_tuning_engine.py")


# Files that compile the same tuning programs (test_tuning_objective's jobs are `anfc study --quick`'s;
# test_tuning_engine's SMALL job is test_tuning_cli's): with `--dist loadgroup` (the README's command)
# they run on one worker, in LONGEST_FIRST order, so the later ones find the programs compiled.
# Every other file is a group of its own: a worker runs a whole file, as --dist loadfile would.
SAME_WORKER = {name: "tuning" for name in ("test_tuning_objective.py", "test_tuning_cli.py", "test_study.py",
                                           "test_tuning_engine.py", "test_bench_grad_tuning.py")}


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's order is kept
    for item in items:
        item.add_marker(pytest.mark.xdist_group(SAME_WORKER.get(item.path.name, item.path.name)))


@pytest.fixture(scope="session")
def default():
    """The ``default`` preset."""
    from anfc_jax.config import presets

    return presets.get("default")


@pytest.fixture(scope="session")
def loop_cfg(default):
    """The SimConfig of the closed-loop tests: the default preset's over LOOP_HORIZON."""
    return default.sim.replace(horizon=LOOP_HORIZON)


def _cache_dir(tmp_path_factory) -> str:
    """One compilation-cache folder per session, shared by the xdist workers (their temporary
    folders are siblings) and by the subprocesses of every test module."""
    base = tmp_path_factory.getbasetemp()
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "jaxcache"
    folder.mkdir(exist_ok=True)
    return str(folder)


@pytest.hookimpl(trylast=True)  # after the tmp_path plugin has set up the session's folders
def pytest_configure(config):
    """The test process itself uses the session's cache (before any test compiles): jax's defaults
    (programs of >= 1 s compile time) are written, and loaded by the other workers and subprocesses."""
    jax.config.update("jax_compilation_cache_dir", _cache_dir(config._tmp_path_factory))


@pytest.fixture(scope="session")
def jax_cache_dir(tmp_path_factory) -> str:
    return _cache_dir(tmp_path_factory)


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
