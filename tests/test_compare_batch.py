"""Batch engine in real subprocesses: SIGKILL + --resume gives the rows of an uninterrupted
run; two virtual CPU devices give the same numbers as one."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

# test_multiprocess.py's compare with another seed: the same compiled programs (shard width 8, the
# same families, plants and horizon), which the session's compilation cache then holds; 3 chunks
ARGS = ["compare", "--n", "6", "--chunk", "2", "--horizon", "0.2", "--seed", "3",
        "--families", "sine,p2p", "--plants", "nominal,perturbed", "--no-figures", "--no-progress"]


@pytest.fixture(scope="module")
def env(subprocess_env):
    return subprocess_env


# `anfc` with a sleep after each chunk is written, so that a kill lands between chunks
PAUSED_CLI = r"""
import sys, time
from anfc_jax.experiments import storage
write = storage.write_part
def write_then_pause(*args, **kw):
    write(*args, **kw)
    time.sleep(60)
storage.write_part = write_then_pause
from anfc_jax import cli
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_sigkill_then_resume_gives_identical_rows(tmp_path, env, capsys):
    """A real `anfc compare` process SIGKILLed after its first chunk, resumed with --resume (in
    this process, as the uninterrupted reference run: it loads the killed process's programs
    from the session's compilation cache, and the resume reuses the reference's)."""
    from anfc_jax import cli

    part = str(tmp_path / "killed")
    proc = subprocess.Popen([sys.executable, "-c", PAUSED_CLI, *ARGS, "--out", part], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = os.path.join(part, "parts", "chunk_000000.csv")
    t0 = time.time()
    while not os.path.exists(first):
        assert proc.poll() is None, "the run ended before its first chunk"
        assert time.time() - t0 < 240, "first chunk never appeared"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert sorted(os.listdir(os.path.join(part, "parts"))) == ["chunk_000000.csv"]
    assert not os.path.exists(os.path.join(part, "runs.csv"))
    # what a kill during the write of chunk 1 would leave behind: a partial temporary file
    with open(os.path.join(part, "parts", "chunk_000001.csv.tmp4242"), "w") as fh:
        fh.write("controller,case\nanfc,2\n")

    full = str(tmp_path / "full")
    assert cli.main(ARGS + ["--out", full]) == 0
    reference = open(os.path.join(full, "runs.csv")).read()
    assert reference.count("\n") == 1 + 3 * 6

    capsys.readouterr()
    assert cli.main(ARGS + ["--out", part, "--resume"]) == 0
    assert "resuming: 1 of 3 chunks already done" in capsys.readouterr().err
    assert open(os.path.join(part, "runs.csv")).read() == reference
    assert sorted(os.listdir(os.path.join(part, "parts"))) == [f"chunk_{c:06d}.csv" for c in range(3)]


def shard_run(n_dev: int) -> dict:
    """Metrics of five ANFC runs in two shards of 8 on this process's ``n_dev`` devices, and the
    (device id, shards) of every per-device dispatch (one device: in this process; two: in
    SHARD_SCRIPT's subprocess)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from anfc_jax.config import presets
    from anfc_jax.experiments import batch, engine, families, plant_draws

    assert len(jax.devices()) == n_dev, jax.devices()
    p = presets.load("default")
    # tests/test_compare.py's compare (--horizon 0.5, transient 0.25 = horizon/2, shards of 8): five
    # cases, one of every family on the nominal plant, are the static structure of its chunks, so
    # device 0's program is that compare's ANFC program (the session's compilation cache holds it
    # for whichever of the two files runs second)
    cfg = p.sim.replace(horizon=0.5, transient=0.25, record=False)
    idx = np.arange(5)  # odd: padded to a multiple of the device count
    refs, _ = families.generate(idx, families.FAMILIES, 1, 0.5, 1.0)
    plants, _ = plant_draws.generate(idx, plant_draws.PLANT_KINDS, p.plant, 20.0, 1, 0.5, 5)
    out = {}
    ran = []  # (device id, shards) of every per-device dispatch
    run_shards = engine._run_shards
    engine._run_shards = lambda fn, d, shards, shared: ran.append((d.id, len(shards))) or run_shards(fn, d, shards,
                                                                                                       shared)
    try:
        for ctl in ("anfc",):
            # shard width 8 over 5 runs padded to 16: two shards, one per device on two devices
            m = batch.evaluate(ctl, cfg, batch.tile(p.params(ctl), 5), plant_draws.stack(plants), refs, p.spec,
                               pad_to=16, shard=8)
            out[ctl] = {k: np.asarray(v, float).tolist() for k, v in m.items()}
    finally:
        engine._run_shards = run_shards
    out["ran"] = sorted([list(r) for r in ran])
    return out


SHARD_SCRIPT = (f"import json, sys; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); "
                "from test_compare_batch import shard_run; print(json.dumps(shard_run(int(sys.argv[1]))))")


@pytest.mark.slow
def test_two_virtual_devices_match_one(env):
    res = {}
    e = dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-c", SHARD_SCRIPT, "2"], env=e, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res[2] = json.loads(r.stdout.strip().splitlines()[-1])
    res[1] = json.loads(json.dumps(shard_run(1)))  # this process: one CPU device (tests/conftest.py)
    assert res[1]["ran"] == [[0, 2]] and res[2]["ran"] == [[0, 1], [1, 1]]
    for ctl in ("anfc",):
        for k, v in res[1][ctl].items():
            # bitwise: every device runs the same one-device program of the shard width
            assert np.array_equal(np.asarray(res[2][ctl][k]), np.asarray(v), equal_nan=True), f"{ctl}.{k}"
        assert len(res[1][ctl]["max_abs_e1"]) == 5
        assert len(set(res[1][ctl]["max_abs_e1"])) == 5  # five different runs, not one repeated


def test_shard_width_depends_on_the_chunk_only(monkeypatch):
    """The shard width (and so a run's program) follows the chunk size, never the device
    count; the automatic chunk gives every device at least one whole shard (64 GiB free)."""
    from anfc_jax.experiments import engine

    monkeypatch.setattr(engine.os, "sysconf", lambda name: 2 ** 24 if name == "SC_AVPHYS_PAGES" else 4096)
    assert [engine.shard_size(c) for c in (1, 8, 9, 64, 65, 512, 4096)] == [8, 8, 16, 64, 64, 64, 64]
    for n_dev in (1, 2, 3, 16):
        c = engine.auto_chunk(4096, n_dev)
        assert engine.shard_size(c) == engine.SHARD and c % engine.SHARD == 0 and c >= engine.SHARD * n_dev, (n_dev, c)
    assert engine.auto_chunk(20, 4) == 20 and engine.auto_chunk(100, 1) == 64
