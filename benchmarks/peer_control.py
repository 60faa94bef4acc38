"""The paper's PID loop in python-control: the peer a control engineer would otherwise pick.

The closed loop (plant RK4 under zero-order hold with the same substeps and arithmetic as
``numpy_ref``, PID with clamping anti-windup) is one discrete-time ``control.nlsys`` at the
sample time h, with state [x1, x2, x3, x4, ∫e] and input [x_d, ẋ_d], run by
``control.input_output_response``. ``python benchmarks/peer_control.py`` checks that its
case-1 max|e1| after 2 s equals the project's PID and times both; ``run.py --only peer``
records it with ``impl = "python-control"``. Needs the optional ``bench`` extra
(``pip install -e ".[bench]"``); without ``control`` it says so and skips.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy_ref as nr  # noqa: E402


def available() -> bool:
    try:
        import control  # noqa: F401
    except ImportError:
        return False
    return True


def pid_system(plant, pid, h: float, substeps: int):
    """The closed loop as a discrete-time ``control.nlsys`` (dt = h)."""
    import control as ct

    p = nr.to_numpy(plant)
    kp, ki, kd = float(pid.kp), float(pid.ki), float(pid.kd)

    def update(t, s, r, params):
        x, integ = s[:4], s[4]
        xd, xdd = r[0], r[1]
        e, edot = xd - x[0], xdd - x[1]
        u = kp * e + ki * integ + kd * edot
        windup = abs(u) > p.u_max and e * u > 0  # clamping anti-windup, as in the project's PID
        ua = float(np.clip(u, -p.u_max, p.u_max))
        xn = nr.rk4(lambda xx, tt: nr.plant_rhs(xx, ua, tt, p), x[None, :], t, h / substeps, substeps)[0]
        return np.concatenate([xn, [integ if windup else integ + h * e]])

    def output(t, s, r, params):
        x, integ = s[:4], s[4]
        u = kp * (r[0] - x[0]) + ki * integ + kd * (r[1] - x[1])
        return np.array([x[0], np.clip(u, -p.u_max, p.u_max)])

    return ct.nlsys(update, output, inputs=["xd", "xd_dot"], outputs=["x1", "u"],
                    states=["x1", "x2", "x3", "x4", "integ"], dt=h, name="pid_loop")


def run_case(plant, pid, ref, h: float, substeps: int, n_steps: int):
    """(t, x1, u, x_d, seconds) of one run of the python-control loop."""
    import control as ct

    t = np.arange(n_steps) * h
    xd, xdd = _ref_series(ref, t)
    sys_ = pid_system(plant, pid, h, substeps)
    t0 = time.perf_counter()
    resp = ct.input_output_response(sys_, t, np.stack([xd, xdd]), X0=np.zeros(5))
    sec = time.perf_counter() - t0
    return t, resp.outputs[0], resp.outputs[1], xd, sec


def _ref_series(ref, t):
    r = nr.to_numpy(ref)
    one = type(r)(*[np.asarray(v)[None, ...] for v in r])  # batch of one
    xd = np.empty_like(t)
    xdd = np.empty_like(t)
    for k, tk in enumerate(t):
        a, b = nr.reference(one, tk)
        xd[k], xdd[k] = a[0], b[0]
    return xd, xdd


def main() -> int:
    if not available():
        print("python-control is not installed (pip install -e '.[bench]'): peer benchmark skipped")
        return 0
    import jax

    jax.config.update("jax_enable_x64", True)
    from anfc_jax.config import presets
    from anfc_jax.sim import references
    from anfc_jax.sim.rollout import rollout

    pre = presets.get("default")
    ref = references.paper_case("case1", pre.ramp)
    n = pre.sim.n_steps
    t, x1, u, xd, sec = run_case(pre.plant, pre.pid, ref, pre.sim.h, pre.sim.substeps, n)
    after = t >= pre.sim.transient
    peer = float(np.max(np.abs(x1 - xd)[after]))
    res = rollout("pid", pre.params("pid"), pre.plant, ref, pre.spec, pre.sim)
    mine = float(res.metrics["max_abs_e1_after"])
    print(f"python-control PID: {n / sec:.3g} steps/s ({sec:.2f} s for {n} steps), case-1 max|e1| after "
          f"{pre.sim.transient:g} s = {peer:.6g} rad; anfc-jax PID: {mine:.6g} rad "
          f"(|difference| {abs(peer - mine):.2e} rad)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
