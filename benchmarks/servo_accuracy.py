"""RK4 at a preset's substeps against ``scipy.integrate.solve_ivp``, driven at the plant's resonance.

    python benchmarks/servo_accuracy.py [--presets default light heavy soft] [--horizon 1]
                                        [--substeps 1 2 4 8] [--out FILE.json]

For each preset: the open-loop plant (its ``[plant]``, friction, backlash and shaft damping
included) under a zero-order-hold torque u_k = u_max·(0.3·sin(ω_r t_k) + 0.2·sin(ω_a t_k)) at
its resonance ω_r = √(k(1/J_m + 1/J_l)) and anti-resonance ω_a = √(k/J_l), integrated by
``anfc_jax.sim.plant.step`` (RK4, ``sim.substeps`` per sample of ``sim.h``) and by DOP853
(rtol 1e-10, atol 1e-12, restarted at every sample from its own state, the same held torque)
on ``numpy_ref.plant_rhs``, the NumPy transcription. Reported per substep count: the largest
error of the angles (rad) and of the speeds (rad/s), each also relative to that state's peak
over the run, and the same without Coulomb friction (whose tanh(ω/ω_c) switching at every
zero crossing of a speed is what RK4 resolves worst; the rest is the resonance).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import numpy_ref as nr  # noqa: E402


def modes(p) -> tuple:
    """(ω_r, ω_a) in rad/s."""
    return math.sqrt(p.k * (1.0 / p.J_m + 1.0 / p.J_l)), math.sqrt(p.k / p.J_l)


def torque(p, h: float, n: int) -> np.ndarray:
    w_r, w_a = modes(p)
    t = np.arange(n) * h
    return p.u_max * (0.3 * np.sin(w_r * t) + 0.2 * np.sin(w_a * t))


def reference(p, u: np.ndarray, h: float) -> np.ndarray:
    """(n, 4) states after each sample, DOP853 on the NumPy right-hand side."""
    from scipy.integrate import solve_ivp

    q = nr.to_numpy(p)
    rhs = lambda t, x, uk: nr.plant_rhs(x[None, :], np.clip(uk, -p.u_max, p.u_max), t, q)[0]  # noqa: E731
    x, out = np.zeros(4), []
    for k, uk in enumerate(u):
        x = solve_ivp(rhs, (k * h, (k + 1) * h), x, method="DOP853", rtol=1e-10, atol=1e-12, args=(uk,)).y[:, -1]
        out.append(x)
    return np.array(out)


def rk4(p, u: np.ndarray, h: float, substeps: int) -> np.ndarray:
    import jax
    import jax.numpy as jnp

    from anfc_jax.sim import plant

    def body(x, k):
        x = plant.step(x, jnp.clip(jnp.asarray(u)[k], -p.u_max, p.u_max), k * h, h, substeps, p)
        return x, x

    return np.asarray(jax.jit(lambda x0: jax.lax.scan(body, x0, jnp.arange(len(u)))[1])(jnp.zeros(4)))


def errors(x: np.ndarray, ref: np.ndarray) -> dict:
    err = np.max(np.abs(x - ref), axis=0)
    peak = np.max(np.abs(ref), axis=0)
    return {"angle_rad": float(max(err[0], err[2])), "speed_rad_s": float(max(err[1], err[3])),
            "angle_rel": float(max(err[0] / peak[0], err[2] / peak[2])),
            "speed_rel": float(max(err[1] / peak[1], err[3] / peak[3]))}


def measure(name: str, horizon: float, substeps) -> dict:
    from anfc_jax.config import presets

    pre = presets.get(name)
    h = pre.sim.h
    n = int(round(horizon / h))
    w_r, w_a = modes(pre.plant)
    out = {"preset": name, "substeps_preset": pre.sim.substeps, "h": h, "omega_r": w_r, "omega_a": w_a,
           "omega_r_h_per_substep": {}, "with_friction": {}, "without_friction": {}}
    for label, p in (("with_friction", pre.plant),
                     ("without_friction", pre.plant._replace(Fc_m=0.0, Fc_l=0.0, Fs_m=0.0, Fs_l=0.0))):
        u = torque(p, h, n)
        ref = reference(p, u, h)
        for s in sorted(set(substeps) | {pre.sim.substeps}):
            out[label][str(s)] = errors(rk4(p, u, h, s), ref)
            out["omega_r_h_per_substep"][str(s)] = w_r * h / s
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["default", "light", "heavy", "soft"])
    ap.add_argument("--horizon", type=float, default=1.0)
    ap.add_argument("--substeps", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)
    rows = [measure(name, a.horizon, a.substeps) for name in a.presets]
    for r in rows:
        print(f"{r['preset']}: ω_r = {r['omega_r']:.0f} rad/s, ω_a = {r['omega_a']:.0f} rad/s, "
              f"preset substeps {r['substeps_preset']}")
        for label in ("with_friction", "without_friction"):
            for s, e in r[label].items():
                print(f"  {label:17s} substeps {s:>2s} (ω_r·h/s = {r['omega_r_h_per_substep'][s]:.3f}): "
                      f"angles {e['angle_rad']:.2e} rad ({e['angle_rel']:.1e} of peak), "
                      f"speeds {e['speed_rad_s']:.2e} rad/s ({e['speed_rel']:.1e} of peak)")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
