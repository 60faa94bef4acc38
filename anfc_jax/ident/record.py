"""An open-loop experiment on a simulated servo: the torque commands of a file through the
preset's actuator (delay, torque limit), its ``[plant]`` (RK4 at ``sim.substeps``) and its
``[sensor]`` (encoders, noise, speed estimate): what a drive would log while playing an
excitation. This is ``anfc simulate --torque-file`` and the "run on the servo" step of the
identification workflow when the servo is a preset.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..sim import plant as plant_mod
from ..sim import sensor as sensor_mod
from ..sim.params import PlantParams, SimConfig
from .data import Recording


@functools.partial(jax.jit, static_argnums=(0,))
def _open_loop(cfg: SimConfig, plant: PlantParams, sensor, u_cmd, x0):
    scfg, h, st = cfg.sensor, cfg.h, cfg.plant_structure
    fx = sensor_mod.fixed(scfg, sensor, h)
    s0 = sensor_mod.init(scfg, sensor, x0, h)

    def body(carry, k):
        x, s = carry
        xm, s = sensor_mod.measure(scfg, sensor, s, x, k, h, fx)
        ua, s = sensor_mod.actuate(scfg, s, u_cmd[k])
        u = plant_mod.saturate(ua, plant)
        t = k.astype(x.dtype) * h
        return (plant_mod.step(x, u, t, h, cfg.substeps, plant, None, st), s), (x, xm, u)

    _, (x, xm, u) = jax.lax.scan(body, (x0, s0), jnp.arange(u_cmd.shape[0]))
    return x, xm, u


def simulate(preset, u_cmd, x0=None) -> tuple[Recording, dict]:
    """(the recording a drive would log, {"x": true states (T, 4), "u_applied": (T,)}) of the torque
    commands ``u_cmd`` (one per sample of ``preset.sim.h``, from t = 0) on the preset's servo."""
    u_cmd = np.asarray(u_cmd, float)
    dtype = jnp.result_type(float)
    x0 = jnp.zeros(4, dtype) if x0 is None else jnp.asarray(x0, dtype)
    cfg = preset.sim.replace(plant_structure=plant_mod.structure_of(preset.plant))
    # the sensor chain runs even when it is ideal, so that speeds are "exact" ones: same code either way
    x, xm, u = _open_loop(cfg, preset.plant, preset.sensor_params(), jnp.asarray(u_cmd, dtype), x0)
    x, xm, u = np.asarray(x), np.asarray(xm), np.asarray(u)
    t = np.arange(len(u_cmd)) * float(preset.sim.h)
    rec = Recording(t, u_cmd, xm[:, 2], xm[:, 0], xm[:, 3], xm[:, 1], source=f"simulated preset {preset.name!r}")
    return rec, {"x": x, "u_applied": u}


def estimate_speeds(rec: Recording, sensor_cfg, sensor_params) -> tuple[np.ndarray, np.ndarray]:
    """(ω̂_m, ω̂_l): the preset's speed estimator (``sensor.speed``; ``exact`` has none, so the
    α-β observer at ``observer_bw`` stands in) run on the recorded angles, causal as in a drive."""
    kind = sensor_cfg.speed if sensor_cfg.speed != "exact" else "observer"
    scfg = sensor_mod.SensorConfig(speed=kind)
    h = rec.h
    th = np.column_stack([rec.theta_l, rec.theta_m])
    w0 = (th[1] - th[0]) / h
    x0 = jnp.asarray([th[0, 0], w0[0], th[0, 1], w0[1]])
    w = _estimate(scfg, sensor_params, jnp.asarray(th), x0, h)
    w = np.asarray(w)
    return w[:, 1], w[:, 0]


@functools.partial(jax.jit, static_argnums=(0, 4))
def _estimate(scfg, sp, th, x0, h):
    fx = sensor_mod.fixed(scfg, sp, h)
    s0 = sensor_mod.init(scfg, sp, x0, h)

    def body(s, k):
        x = jnp.stack([th[k, 0], 0.0, th[k, 1], 0.0])
        xm, s = sensor_mod.measure(scfg, sp, s, x, k, h, fx)
        return s, jnp.stack([xm[1], xm[3]])

    return jax.lax.scan(body, s0, jnp.arange(th.shape[0]))[1]
