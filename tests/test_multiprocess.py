"""Two real processes on localhost (gloo collectives on CPU): results equal one process."""
import os
import socket
import subprocess
import sys

import pytest

ARGS = ["compare", "--n", "6", "--chunk", "4", "--horizon", "0.2", "--seed", "2", "--families", "sine,p2p",
        "--plants", "nominal,perturbed", "--no-figures", "--no-progress"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    e = dict(os.environ)
    e["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jaxcache"))
    e["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    e["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
    e.pop("XLA_FLAGS", None)
    return e


def _two(args, env, timeout=300):
    port = _port()
    procs = [subprocess.Popen([sys.executable, "-m", "anfc_jax.cli", *args, "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=timeout) for p in procs]
    return [p.returncode for p in procs], outs


def test_two_process_compare_equals_one_process(tmp_path, env):
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    r = subprocess.run([sys.executable, "-m", "anfc_jax.cli", *ARGS, "--out", one], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rcs, outs = _two(ARGS + ["--out", two], env)
    assert rcs == [0, 0], [o[1][-2000:] for o in outs]
    assert "2 process(es)" in outs[0][1]
    assert open(os.path.join(two, "runs.csv")).read() == open(os.path.join(one, "runs.csv")).read()


def test_bad_process_arguments_exit_2(tmp_path, capsys):
    from anfc_jax import cli

    for extra, needle in ((["--coordinator", "127.0.0.1:1234"], "go together"),
                          (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "HOST:PORT"),
                          (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
                           "--process-id must be in 0..1")):
        out = tmp_path / "x"
        assert cli.main(ARGS + ["--out", str(out), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
        assert not out.exists()
