"""Two real processes on localhost (gloo collectives on CPU): results equal one process."""
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

# one compare for every test of the module (3 chunks: a kill after the first one leaves work to
# resume), so its compiled programs are shared through the session's compilation cache (with
# test_compare_batch.py's too: the same compare with another seed)
ARGS = ["compare", "--n", "6", "--chunk", "2", "--horizon", "0.2", "--seed", "2", "--families", "sine,p2p",
        "--plants", "nominal,perturbed", "--no-figures", "--no-progress"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def env(subprocess_env):
    return subprocess_env


def _two(args, env, timeout=300):
    port = _port()
    procs = [subprocess.Popen([sys.executable, "-m", "anfc_jax.cli", *args, "--coordinator", f"127.0.0.1:{port}",
                               "--num-processes", "2", "--process-id", str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=timeout) for p in procs]
    return [p.returncode for p in procs], outs


@pytest.fixture(scope="module")
def two_process_run(env, tmp_path_factory):
    """The compare run by two processes of one CPU device each, both SIGKILLed after the first
    chunk and both restarted with --resume: {"runs_after_kill": whether runs.csv existed after the
    kill, "rcs": the resumed processes' exit statuses, "log": process 0's stderr of the resumed
    run, "rows": the final runs.csv (None if absent)}. Chunk 0 comes from the killed processes
    (a fresh folder: the uninterrupted run's start), chunks 1-2 and the merge from the resumed
    ones, so the rows compared with one process below are those of every step of a two-process
    run, and one pair of process launches serves both tests.

    Process 1 compiles its programs in both of its runs (jax 0.10.2): jax writes the persistent cache
    from process 0 only (compiler._cache_write), and on CPU the cache key holds the device assignment
    (process 1's device has id 2048), so no other process's entry matches it (measured: this compare
    in one process 14.1 s of CPU with a cold cache, 6.3 s with its programs cached)."""
    import signal
    import time

    from test_compare_batch import PAUSED_CLI

    part = str(tmp_path_factory.mktemp("killed") / "out")
    port = _port()
    procs = [subprocess.Popen([sys.executable, "-c", PAUSED_CLI, *ARGS, "--out", part, "--coordinator",
                               f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in (0, 1)]
    first, t0 = os.path.join(part, "parts", "chunk_000000.csv"), time.time()
    try:
        while not os.path.exists(first):
            assert all(p.poll() is None for p in procs), "a process ended before the first chunk"
            assert time.time() - t0 < 240, "first chunk never appeared"
            time.sleep(0.05)
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=30)
    runs = os.path.join(part, "runs.csv")
    after_kill = os.path.exists(runs)
    rcs, outs = _two(ARGS + ["--out", part, "--resume"], env)
    assert rcs == [0, 0], [o[1][-2000:] for o in outs]
    return {"runs_after_kill": after_kill, "rcs": rcs, "log": outs[0][1],
            "rows": open(runs).read() if os.path.exists(runs) else None}


def _cli_count() -> int:
    """A --cpu-devices count other than the default (auto: one device per core), so that an ignored
    option fails; 1 or 2: the device counts of the one-process runs below, not a third."""
    from anfc_jax import distributed as d

    return 1 if d.cpu_device_count("auto") != 1 else 2


@pytest.fixture(scope="module")
def one_process_runs(env, tmp_path_factory):
    """{n: (exit status, stderr, runs.csv)} of ARGS in one process of n = 1 and 2 CPU devices, side by
    side: the _cli_count() one split by --cpu-devices (no count in XLA_FLAGS), the other by XLA_FLAGS,
    which wins over the --cpu-devices 3 it is given too."""
    base, opt, procs = tmp_path_factory.mktemp("one"), _cli_count(), {}
    for n in (1, 2):
        extra, flags = ((["--cpu-devices", str(n)], "") if n == opt else
                        (["--cpu-devices", "3"], f"--xla_force_host_platform_device_count={n}"))
        procs[n] = subprocess.Popen([sys.executable, "-m", "anfc_jax.cli", *ARGS, "--out", str(base / f"one{n}"),
                                     *extra], env=dict(env, XLA_FLAGS=flags), stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
    runs = {}
    for n, p in procs.items():
        _, err = p.communicate(timeout=300)
        csv = base / f"one{n}" / "runs.csv"
        runs[n] = (p.returncode, err, csv.read_text() if csv.exists() else None)
    return runs


@pytest.mark.slow
def test_two_process_compare_equals_one_process(two_process_run, one_process_runs):
    """Byte-identical runs.csv: two processes of one CPU device each (two_process_run: its
    first chunk from a fresh start, the rest resumed), one process with two (virtual) devices
    and one process with one device (fixed-width shards, one program per device: the device
    count does not change a bit)."""
    rows, log = two_process_run["rows"], two_process_run["log"]
    assert "2 process(es)" in log
    assert rows is not None and rows.count("\n") == 1 + 3 * 6
    for n in (2, 1):
        rc, err, one = one_process_runs[n]
        assert rc == 0, err
        assert f"{n} × cpu device(s), 1 process(es)" in err, err[-500:]
        assert rows == one, n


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


@pytest.mark.slow
def test_cpu_devices_split_the_host_and_bad_values_exit_2(tmp_path, capsys, env, one_process_runs):
    """--cpu-devices N splits a CPU host into N JAX devices (the compare runs on them and says
    so); a device count in XLA_FLAGS wins; 0 or a word is refused with one line and exit 2."""
    from anfc_jax import cli

    for bad in ("0", "many"):
        out = tmp_path / f"bad{bad}"
        assert cli.main(ARGS + ["--out", str(out), "--cpu-devices", bad]) == 2 and not out.exists()
        err = capsys.readouterr().err.strip().splitlines()
        assert "--cpu-devices" in err[-1] and "integer >= 1 or 'auto'" in err[-1], err
    code = ("import sys, jax; from anfc_jax import distributed as d; d.set_cpu_devices(sys.argv[1]); "
            "print(len(jax.devices()), d.cpu_device_count('auto'))")
    cases = (("3", "", 3), ("auto", "", None))  # "3" under a count in XLA_FLAGS: one_process_runs, below
    procs = [subprocess.Popen([sys.executable, "-c", code, value], env=dict(env, XLA_FLAGS=flags),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for value, flags, _ in cases]
    for (value, flags, want), p in zip(cases, procs):  # fresh processes side by side (a started backend stays)
        out, err = p.communicate(timeout=120)
        n, auto = map(int, out.split())
        assert n == (auto if want is None else want), (value, flags, out, err[-500:])
    # the defaults: one device per core (compare, sweep, anfc-tune), and one per process of a
    # multi-process run (checked on the parsed options, before any backend starts)
    from anfc_jax import distributed as d
    from anfc_jax.cli.main import build_parser
    from tuning.cli import build_parser as tune

    t = tune().parse_args(["--out", "x"])
    for cmd in ("compare", "sweep"):
        argv = [cmd, "--out", "x"] + (["--config", "c.toml"] if cmd == "sweep" else [])
        a = build_parser().parse_args(argv)
        assert [d.cpu_devices(a), d.cpu_devices(a, several=True), d.cpu_devices(t)] == ["auto", 1, "auto"], cmd
    # the compare of one_process_runs split by --cpu-devices (a count other than the default) runs
    # on that many devices; the other one, given --cpu-devices 3 and a device count in XLA_FLAGS, on
    # the XLA_FLAGS count
    n = _cli_count()
    for m in (n, 3 - n):
        rc, err, _ = one_process_runs[m]
        assert rc == 0 and f"{m} × cpu device(s)" in err, (m, err[-1000:])


# The data-parallel tuning step on PID's job: the batch sharding and the collectives are the same for
# every controller (tuning/problem.py shard_batch), and PID's gradient compiles in seconds where
# ANFC's takes ~25 s (compiled for one device in this process, two devices in a subprocess, two
# processes). The training job is the study's --quick PID job (tests/test_tuning_objective.py's
# _job("pid"): its horizon, batch and parameter space; the validation set is not in the training
# objective), so the one-device gradient is the program that file compiles first and writes to the
# session's compilation cache, loaded here.
GRAD_JOB = r"""
def grad_job(n_dev):
    import jax
    import numpy as np
    from tuning import config, problem, study
    from tuning.engine import Engine
    assert jax.device_count() == n_dev, jax.devices()
    q = study.QUICK
    c = config.TuneConfig(preset="default", controller="pid", params="kp,ki,kd,kv,ka", horizon=q["train_horizon"],
                          batch=q["train_batch"], init="start", val_n=1, val_horizon=0.2)  # no validation here
    s = config.validate(c)
    pre = s.preset
    eng = Engine(pre, s.settings, log=lambda *_: None, progress=False)
    base = pre.params("pid")
    obj = eng.objective(base, pre.sim.gain_form, validation=False)
    cases = eng.train_batch(0)
    u = s.space.encode(base)
    (L, _), g = obj.value_and_grad(u, cases)
    amp = problem.shard_batch(cases).refs.amp
    return {"loss": float(L), "grad": np.asarray(g).tolist(),
            "sharded": len(amp.sharding.device_set) if hasattr(amp, "sharding") else 1}
"""
GRAD_SCRIPT = r"""
import json, sys
import anfc_jax  # first: it adds the test process's compile flag (ANFC_FAST_COMPILE) to XLA_FLAGS before jax reads them
import jax
jax.config.update("jax_enable_x64", True)
if len(sys.argv) > 2:  # two processes: process id, port
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"127.0.0.1:{sys.argv[3]}", num_processes=2, process_id=int(sys.argv[2]))
""" + GRAD_JOB + r"""
print(json.dumps(grad_job(int(sys.argv[1]))))
"""


@pytest.fixture(scope="module")
def one_device_gradient():
    """Loss and gradient of GRAD_JOB on one device (what the two tests below compare with): in this
    process, whose backend has one CPU device (tests/conftest.py)."""
    ns = {}
    exec(GRAD_JOB, ns)
    return json.loads(json.dumps(ns["grad_job"](1)))


@pytest.mark.slow
def test_data_parallel_tuning_gradient_equals_one_device(env, one_device_gradient):
    """anfc-tune's batch sharded over two devices: loss and gradient equal one device bitwise (the shards
    have a width set by the batch alone, tuning/shards.py)."""
    res = {1: one_device_gradient}
    e = dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", GRAD_SCRIPT, "2"], env=e, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res[2] = json.loads(r.stdout.strip().splitlines()[-1])
    assert res[2]["sharded"] == 2 and res[1]["sharded"] == 1
    assert res[2]["loss"] == res[1]["loss"]  # JSON keeps a float64 exactly (repr)
    g1, g2 = (np.asarray(res[n]["grad"]) for n in (1, 2))
    np.testing.assert_array_equal(g2, g1)
    assert np.max(np.abs(g1)) > 1e-6


@pytest.mark.slow
def test_two_process_tuning_step_equals_one_process(env, one_device_gradient):
    one = one_device_gradient
    e = dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    port = _port()
    procs = [subprocess.Popen([sys.executable, "-c", GRAD_SCRIPT, "2", str(i), str(port)], env=e,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    for out, _ in outs:
        two = json.loads(out.strip().splitlines()[-1])
        assert two["sharded"] == 2
        assert two["loss"] == one["loss"]
        np.testing.assert_array_equal(np.asarray(two["grad"]), np.asarray(one["grad"]))


@pytest.mark.slow
def test_killed_two_process_compare_resumes_to_the_same_rows(two_process_run, one_process_runs):
    """Both processes SIGKILLed after the first chunk, then both restarted with --resume
    (two_process_run): the rows of an uninterrupted run (one process, one device; the stale
    lock of the dead writer is taken over)."""
    assert not two_process_run["runs_after_kill"]
    assert two_process_run["rcs"] == [0, 0]
    assert "resuming: 1 of 3 chunks already done" in two_process_run["log"]
    rc, err, one = one_process_runs[1]
    assert rc == 0 and one is not None, err[-1000:]
    assert two_process_run["rows"] == one
