"""The tuning objective in fixed-width shards (tuning/shards.py): the same bits on 1 and 2
devices and on 2 processes; the shard form's loss and gradient equal the plain one-program
loss and its jax.grad to 1e-12, and central finite differences. (The tests that compute
compile the job's tuning programs: slow; the subprocesses start once this process has
compiled them, load them from the session's compilation cache, and run beside this process's
remaining tests, which come first in the file.)

On PID's job (its programs compile in seconds; the sharding does not depend on the
controller), over 0.2 s, with a batch of 20 cases: the gradient in two shards of 16, the
second one mostly padding (so the padding's zero weights are exercised), the population of 8
candidates in two shards of 16 cases too, value and evaluate in one shard of 24. The effort budget is set 10 % below the
batch's TV(u), so the budget penalty (a batch term, ΣTV/Σbudget) is active and its weights
enter the gradient.
"""
import json
import socket
import subprocess
import sys

import numpy as np
import pytest

JOB = r"""
def job(aggregate="mean", budget=True):
    import numpy as np
    from tuning import config
    from tuning.engine import Engine
    c = config.TuneConfig(preset="default", controller="pid", horizon=0.2, batch=20, init="start", val_n=1,
                          val_horizon=0.2, aggregate=aggregate)
    s = config.validate(c)
    pre = s.preset
    eng = Engine(pre, s.settings, log=lambda *_: None, progress=False)
    obj = eng.objective(pre.params("pid"), pre.sim.gain_form, validation=False)
    u = np.asarray(s.space.encode(pre.params("pid")))
    cases = eng.train_batch(0)
    _, runs = obj.evaluate(u, cases)  # the batch's TV(u): the budget 10 % below it
    if budget:
        cases = cases.with_budget(0.9 * float(np.sum(runs["tv_u"]) / np.sum(cases.tv_ref)), 0.0)
    return s, obj, u, cases


def results():
    import jax
    import numpy as np
    out = {"devices": jax.device_count(), "processes": jax.process_count()}
    for agg in ("mean", "cvar", "worst"):
        s, obj, u, cases = job(agg)
        (L, parts), g = obj.value_and_grad(u, cases)
        V, _ = obj.value(u, cases)
        U = np.stack([u + 0.01 * k for k in range(-4, 4)])  # 8 rows: two shards of 16 cases
        E, runs = obj.evaluate(u, cases)
        out[agg] = {"loss": float(L), "grad": np.asarray(g).tolist(), "parts": {k: float(v) for k, v in parts.items()},
                    "value": float(V), "population": np.asarray(obj.population_value(U, cases)).tolist(),
                    "evaluate": E, "runs": {k: np.asarray(v).tolist() for k, v in runs.items()}}
    return out
"""
SCRIPT = r"""
import json, sys
import anfc_jax  # first: it sets XLA_FLAGS (the compile flags of the test process) before jax reads them
import jax
jax.config.update("jax_enable_x64", True)
if len(sys.argv) > 1:  # two processes: process id, port
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"127.0.0.1:{sys.argv[2]}", num_processes=2, process_id=int(sys.argv[1]))
""" + JOB + r"""
print(json.dumps(results()))
"""


def _ns():
    ns = {}
    exec(JOB, ns)
    return ns


@pytest.fixture(scope="module")
def _computed(request, subprocess_env):
    """(results() in this process, the subprocesses or None). This process (one CPU device:
    tests/conftest.py) computes first and writes every program it compiles to the session's
    compilation cache (jax's default writes only those of >= 1 s); then, if a test of this session
    needs them, the subprocesses are started: they load those programs instead of compiling them
    again four processes at once on a 2-core machine (measured: one process with a cold cache
    19 s of CPU, with the programs cached 7.5 s), and run beside the in-process tests that follow:
    {"two_devices": a process of two devices, "two_processes": two processes of one device each}."""
    import jax

    key = "jax_persistent_cache_min_compile_time_secs"
    before = getattr(jax.config, key)
    jax.config.update(key, 0.0)
    try:
        out = json.loads(json.dumps(_ns()["results"]()))
    finally:
        jax.config.update(key, before)
    procs = None
    if any("launched" in getattr(item, "fixturenames", ()) for item in request.session.items):
        port = str(_port())
        procs = {"two_devices": [_run(subprocess_env, devices=2)],
                 "two_processes": [_run(subprocess_env, str(i), port) for i in (0, 1)]}
    return out, procs


@pytest.fixture(scope="module")
def one_device(_computed):
    """results() in this process (one CPU device)."""
    return _computed[0]


@pytest.fixture(scope="module")
def launched(_computed):
    """The runs of results() in subprocesses, started after this process's own (``_computed``)."""
    assert _computed[1] is not None
    return _computed[1]


def _run(env, *argv, devices=1):
    return subprocess.Popen([sys.executable, "-c", SCRIPT, *argv],
                            env=dict(env, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(proc, timeout=300):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


def _differ(a, b, path="") -> list:
    """The paths where two results (JSON trees) differ, NaN equal to NaN, floats bit for bit."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [path + ": keys"]
        return [p for k in a for p in _differ(a[k], b[k], f"{path}/{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [path + ": length"]
        return [p for i, (x, y) in enumerate(zip(a, b)) for p in _differ(x, y, f"{path}[{i}]")]
    same = np.array(a, np.float64).tobytes() == np.array(b, np.float64).tobytes()
    return [] if same else [f"{path}: {a!r} != {b!r}"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_width_depends_on_the_batch_only():
    from tuning import shards

    sizes = (1, 8, 12, 16, 17, 20, 64, 100, 256, 4096)
    assert [shards.width(b, "grad") for b in sizes] == [8, 8, 16, 16, 16, 16, 32, 56, 128, 256]
    assert [shards.width(b) for b in sizes] == [8, 8, 16, 16, 24, 24, 64, 64, 128, 256]
    assert [shards.width(b, lanes=8) for b in sizes] == [8, 8, 8, 8, 16, 16, 32, 56, 128, 256]
    lay = shards.layout(20, kind="grad")
    assert (lay.width, lay.n_shards) == (16, 2)
    assert lay.real(1).tolist() == [1.0] * 4 + [0.0] * 12
    with pytest.raises(ValueError, match="multiple of 8"):
        shards.layout(12, 12)


def test_tuning_commands_default_to_one_device_per_core():
    """anfc-tune and anfc study split the host into one device per core by default, as compare
    and sweep do (one device per process of a multi-process run); --cpu-devices 1 is kept."""
    from anfc_jax import distributed as d
    from anfc_jax.cli.main import build_parser
    from tuning.cli import build_parser as tune

    for a in (tune().parse_args(["--out", "x"]), build_parser().parse_args(["study", "--out", "x"])):
        assert [d.cpu_devices(a), d.cpu_devices(a, several=True)] == ["auto", 1]
    assert d.cpu_devices(tune().parse_args(["--out", "x", "--cpu-devices", "1"])) == 1


@pytest.mark.slow
def test_shard_gradient_equals_the_plain_gradient(one_device):
    """The shard form (per-run forward, the aggregate's weights, the shards' pull-backs) against
    jax.grad of the plain loss (``problem._value_and_grad``: the whole batch in one program):
    1e-12 relative. On CVaR (weights 1/k on the k worst runs, 0 elsewhere) with the budget
    penalty active (a weight on every run's TV): the mean's and the worst's weights come out of
    the same jax.grad of ``loss.aggregate``, and one plain program is compiled, not three."""
    import jax.numpy as jnp
    from tuning import problem

    s, obj, u, cases = _ns()["job"]("cvar")
    (L, parts), g = problem._value_and_grad(obj.static, jnp.asarray(u), *obj._args(cases))
    mine = one_device["cvar"]
    g, gs = np.asarray(g), np.asarray(mine["grad"])
    assert abs(mine["loss"] - float(L)) <= 1e-12 * abs(float(L))
    assert np.max(np.abs(gs - g)) <= 1e-12 * np.max(np.abs(g)), (gs, g)
    assert float(parts["budget"]) > 0 and np.max(np.abs(g)) > 1e-6
    for k, v in parts.items():
        assert mine["parts"][k] == pytest.approx(float(v), rel=1e-12, abs=1e-300), k
    for k in ("value", "evaluate"):
        assert mine[k] == pytest.approx(float(L), rel=1e-12), k
    assert mine["population"][4] == pytest.approx(float(L), rel=1e-12)  # its row 4 is u


@pytest.mark.slow
def test_shard_gradient_matches_central_differences(one_device):
    """d loss/du of the shard form against central differences of its value, mean and CVaR,
    without the budget (its TV term takes the slope of the rounded |Δu|, by design, so
    there the gradient is not the difference quotient's limit; tuning/loss.py); PID's loss is
    smooth here: every entry agrees to 1e-5 relative at a step of 1e-6."""
    job = _ns()["job"]
    for agg in ("mean", "cvar"):
        s, obj, u, cases = job(agg, budget=False)
        (_, parts), g = obj.value_and_grad(u, cases)
        g = np.asarray(g)
        assert float(parts["budget"]) == 0 and np.max(np.abs(g)) > 1e-6
        eps = 1e-6
        fd = []
        for i in range(len(u)):
            d = np.zeros_like(u)
            d[i] = eps
            fd.append((float(obj.value(u + d, cases)[0]) - float(obj.value(u - d, cases)[0])) / (2 * eps))
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8 * np.max(np.abs(g)), err_msg=agg)


@pytest.mark.slow
def test_two_devices_give_the_bits_of_one(launched, one_device):
    """Loss, gradient, parts, value, population values and evaluate's per-run figures of two
    devices (one shard each) are those of one device (both shards), bit for bit."""
    two = _result(launched["two_devices"][0])
    assert (two["devices"], one_device["devices"]) == (2, 1)
    for agg in ("mean", "cvar", "worst"):
        assert not _differ(two[agg], one_device[agg]), (agg, _differ(two[agg], one_device[agg])[:10])
    assert one_device["mean"]["parts"]["budget"] > 0  # the budget penalty is active
    assert np.max(np.abs(one_device["mean"]["grad"])) > 1e-6


@pytest.mark.slow
def test_two_processes_give_the_bits_of_one(launched, one_device):
    """The same from two processes of one device each (gloo collectives): every process gets
    every shard's results and combines them itself."""
    for p in launched["two_processes"]:
        two = _result(p)
        assert (two["devices"], two["processes"]) == (2, 2)
        for agg in ("mean", "cvar", "worst"):
            assert not _differ(two[agg], one_device[agg]), (agg, _differ(two[agg], one_device[agg])[:10])
