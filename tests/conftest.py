import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def subprocess_env(tmp_path_factory):
    """Environment of the tests' subprocesses: a persistent compilation cache shared by them
    (keeps those tests short) and one CPU device unless a test sets XLA_FLAGS itself."""
    e = dict(os.environ)
    e["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jaxcache"))
    e["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    e["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
    e.pop("XLA_FLAGS", None)
    return e
