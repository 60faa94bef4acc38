"""The paper's PID loop in python-control: the peer a control engineer would otherwise pick.

The closed loop (plant RK4 under zero-order hold with the same substeps and arithmetic as
``numpy_ref.plant_rhs``, written on Python floats as a user would for one run; PID
u = kp·e + ki·∫e + kd·ė with clamping anti-windup) is one discrete-time ``control.nlsys`` at
the sample time h, with state [x1, x2, x3, x4, ∫e] and input [x_d, ẋ_d], run by
``control.input_output_response``. ``compare`` runs it and the project's PID on paper case 1
and returns both max|e1| after the transient; ``python benchmarks/peer_control.py`` prints
them, ``run.py --only peer`` records them (``impl = "python-control"``). Needs the optional
``bench`` extra (``pip install -e ".[bench]"``); without ``control`` it says so and skips.
"""
from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import numpy_ref as nr  # noqa: E402

SKIP_MESSAGE = "python-control is not installed (pip install -e '.[bench]'): peer benchmark skipped"


def available() -> bool:
    try:
        import control  # noqa: F401
    except ImportError:
        return False
    return True


def paper_pid(pid):
    """The printed PID (kp, ki, kd of ``pid``; no feed-forward, no derivative filter)."""
    return pid._replace(kv=0.0, ka=0.0, tau_d=0.0)


def _plant_step(p, substeps: int, h: float):
    """x(t + h) from x(t) under a held torque: RK4 on floats, the formula of numpy_ref.plant_rhs."""
    P = {k: float(v) for k, v in p._asdict().items()}
    J_l, J_m, b_l, b_m, k, alpha, r, dz = (P[n] for n in ("J_l", "J_m", "b_l", "b_m", "k", "alpha", "r", "deadzone"))
    two_pi = 2.0 * math.pi

    def rhs(x1, x2, x3, x4, u, t):
        d = x3 - x1
        f = (1.0 - dz) * (d - alpha * math.tanh(0.5 * r * d)) + dz * (d - min(max(d, -alpha), alpha))
        Ts = k * f + P["c_s"] * (x4 - x2)
        d_l = P["dl_const"] + P["dl_amp"] * math.sin(two_pi * P["dl_freq"] * t) + P["dl_step"] * (t >= P["dl_t_step"])
        d_m = P["dm_const"] + P["dm_amp"] * math.sin(two_pi * P["dm_freq"] * t) + P["dm_step"] * (t >= P["dm_t_step"])
        Tfl = (P["Fc_l"] + (P["Fs_l"] - P["Fc_l"]) * math.exp(-(x2 / P["omega_s"]) ** 2)) * math.tanh(x2 / P["omega_c"])
        Tfm = (P["Fc_m"] + (P["Fs_m"] - P["Fc_m"]) * math.exp(-(x4 / P["omega_s"]) ** 2)) * math.tanh(x4 / P["omega_c"])
        return x2, (-b_l * x2 + Ts - Tfl + d_l) / J_l, x4, (u - b_m * x4 - Ts - Tfm + d_m) / J_m

    dt = h / substeps

    def step(x, u, t):
        for _ in range(substeps):
            k1 = rhs(*x, u, t)
            k2 = rhs(*(xi + 0.5 * dt * ki for xi, ki in zip(x, k1)), u, t + 0.5 * dt)
            k3 = rhs(*(xi + 0.5 * dt * ki for xi, ki in zip(x, k2)), u, t + 0.5 * dt)
            k4 = rhs(*(xi + dt * ki for xi, ki in zip(x, k3)), u, t + dt)
            x = tuple(xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + e) for xi, a, b, c, e in zip(x, k1, k2, k3, k4))
            t = t + dt
        return x
    return step


def pid_system(plant, pid, h: float, substeps: int):
    """The closed loop as a discrete-time ``control.nlsys`` (dt = h), input [x_d, ẋ_d], output [x1, u]."""
    import control as ct

    if pid.kv != 0 or pid.ka != 0 or pid.tau_d != 0:
        raise ValueError(f"pid.kv, pid.ka and pid.tau_d must be 0 for the python-control peer (the printed PID), "
                         f"got {float(pid.kv)}, {float(pid.ka)}, {float(pid.tau_d)}")
    u_max = float(plant.u_max)
    kp, ki, kd = float(pid.kp), float(pid.ki), float(pid.kd)
    plant_step = _plant_step(nr.to_numpy(plant), substeps, h)

    def update(t, s, r, params):
        e, edot = r[0] - s[0], r[1] - s[1]
        u = kp * e + ki * s[4] + kd * edot
        windup = abs(u) > u_max and e * u > 0  # clamping anti-windup, as in the project's PID
        x = plant_step((s[0], s[1], s[2], s[3]), min(max(u, -u_max), u_max), t)
        return np.array([*x, s[4] if windup else s[4] + h * e])

    def output(t, s, r, params):
        u = kp * (r[0] - s[0]) + ki * s[4] + kd * (r[1] - s[1])
        return np.array([s[0], min(max(u, -u_max), u_max)])

    return ct.nlsys(update, output, inputs=["xd", "xd_dot"], outputs=["x1", "u"],
                    states=["x1", "x2", "x3", "x4", "integ"], dt=h, name="pid_loop")


def run_case(plant, pid, ref, h: float, substeps: int, n_steps: int):
    """(t, x1, u, x_d, seconds) of one run from rest; seconds = ``input_output_response`` alone."""
    import control as ct

    t = np.arange(n_steps) * h
    xd, xdd = _ref_series(ref, t)
    sys_ = pid_system(plant, pid, h, substeps)
    t0 = time.perf_counter()
    resp = ct.input_output_response(sys_, t, np.stack([xd, xdd]), X0=np.zeros(5))
    sec = time.perf_counter() - t0
    return t, np.asarray(resp.outputs[0]), np.asarray(resp.outputs[1]), xd, sec


def _ref_series(ref, t):
    """x_d and ẋ_d of one reference at the sample times (numpy_ref.reference, exact derivative)."""
    r = nr.to_numpy(ref)
    one = type(r)(*[np.asarray(v)[None, ...] for v in r])  # batch of one
    xd, xdd = np.empty_like(t), np.empty_like(t)
    for k, tk in enumerate(t):
        a, b = nr.reference(one, tk)
        xd[k], xdd[k] = a[0], b[0]
    return xd, xdd


def agree_digits(a: float, b: float, digits: int = 4) -> bool:
    """True if a equals b to ``digits`` significant digits of b (|a − b| ≤ half a unit in that digit)."""
    if b == 0:
        return a == 0
    return abs(a - b) <= 0.5 * 10.0 ** (math.floor(math.log10(abs(b))) - digits + 1)


def compare(preset, horizon: float, transient: float, case: str = "case1") -> dict:
    """python-control and anfc-jax PID (the printed gains of ``preset``) on one paper case, float64.

    Returns steps, python-control seconds, both max|e1| over t ≥ transient, the largest
    |x1| difference over the run, and whether max|e1| agrees to 4 significant digits.
    Needs x64 on (the caller sets it).
    """
    from anfc_jax.sim import references
    from anfc_jax.sim.rollout import rollout

    pid = paper_pid(preset.pid)
    ref = references.paper_case(case, preset.ramp)
    sim = preset.sim.replace(horizon=horizon, transient=transient, record=True)
    n = sim.n_steps
    t, x1, _, xd, sec = run_case(preset.plant, pid, ref, sim.h, sim.substeps, n)
    peer = float(np.max(np.abs(x1 - xd)[t >= transient]))
    res = rollout("pid", pid, preset.plant, ref, preset.spec, sim)
    mine = float(res.metrics["max_abs_e1_after"])
    dx1 = float(np.max(np.abs(np.asarray(res.record.x)[:, 0] - x1)))
    return {"case": case, "steps": n, "seconds": sec, "horizon": horizon, "transient": transient,
            "python_control": peer, "anfc_jax": mine, "abs_difference": abs(peer - mine),
            "max_abs_x1_difference": dx1, "agree_4_digits": agree_digits(peer, mine)}


def worker_peer(cfg, dtype):
    """run.py worker: one python-control run of paper case 1 (compared with the project's PID),
    then JAX's batched PID, same gains, plant and dtype (float64), at the batch sizes of cfg."""
    from workers import _setup, _time_forward, emit, log
    if not available():
        log("  " + SKIP_MESSAGE)
        return
    _setup("float64")
    from anfc_jax.config import presets
    from common import record
    preset = presets.get("default")
    c = compare(preset, cfg["horizon"], cfg["transient"])
    e1 = {k: c[k] for k in ("python_control", "anfc_jax", "abs_difference", "agree_4_digits")}
    rec = record("peer", "python-control", "pid", "float64", 1, c["steps"], preset.esn.n, 1, c["seconds"],
                 max_abs_e1_after=e1, transient=c["transient"], case=c["case"],
                 max_abs_x1_difference=c["max_abs_x1_difference"], control_version=_control_version())
    emit(rec)
    log(f"  peer python-control pid float64 T={c['steps']}: {c['seconds']:.2f} s, {rec['steps_per_second']:.3g} steps/s; "
        f"{c['case']} max|e1| after {c['transient']:g} s {c['python_control']:.6g} rad vs anfc-jax "
        f"{c['anfc_jax']:.6g} rad ({'agree' if c['agree_4_digits'] else 'DIFFER'} to 4 digits)")
    jax_preset = preset.replace(pid=paper_pid(preset.pid))
    for B in cfg["jax_batches"]:
        T = cfg["jax_steps"]
        emit(_time_forward(jax_preset, "pid", B, T, "float64", 3 if B * T <= 4096 * 10_000 else 2, "peer"))


def _control_version():
    import control
    return getattr(control, "__version__", "?")


def main() -> int:
    if not available():
        print(SKIP_MESSAGE)
        return 0
    import jax

    jax.config.update("jax_enable_x64", True)
    from anfc_jax.config import presets

    pre = presets.get("default")
    c = compare(pre, pre.sim.horizon, pre.sim.transient)
    print(f"python-control PID: {c['steps'] / c['seconds']:.3g} steps/s ({c['seconds']:.2f} s for {c['steps']} steps), "
          f"case-1 max|e1| after {c['transient']:g} s = {c['python_control']:.6g} rad; anfc-jax PID: "
          f"{c['anfc_jax']:.6g} rad (|difference| {c['abs_difference']:.2e} rad, max |Δx1| {c['max_abs_x1_difference']:.2e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
