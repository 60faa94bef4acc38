"""Two-inertia servo with backlash (SPEC §1, paper Eq. 1-2), integrated by fixed-step RK4.

State x = [θl, θ̇l, θm, θ̇m]. The motor torque u is held constant over a control sample
(zero-order hold); disturbances are evaluated as functions of time inside the integrator.
"""
from __future__ import annotations

import jax.numpy as jnp

from .params import PlantParams


def smooth_backlash(delta, alpha, r):
    """Eq. (2): f(Δ) = Δ − α·(2/(1 + e^(−rΔ)) − 1) = Δ − α·tanh(rΔ/2)."""
    return delta - alpha * jnp.tanh(0.5 * r * delta)


def deadzone_backlash(delta, alpha):
    """Hard dead zone: 0 inside |Δ| <= α, Δ ∓ α outside."""
    return delta - jnp.clip(delta, -alpha, alpha)


def shaft_torque(delta, p: PlantParams):
    """T_s = k·f(Δ), blending smooth (deadzone = 0) and hard (deadzone = 1) backlash."""
    f = (1.0 - p.deadzone) * smooth_backlash(delta, p.alpha, p.r) \
        + p.deadzone * deadzone_backlash(delta, p.alpha)
    return p.k * f


def friction(omega, Fc, Fs, omega_s, omega_c):
    """Smooth Coulomb friction with optional Stribeck hump: (Fc + (Fs−Fc)e^(−(ω/ωs)²))·tanh(ω/ωc)."""
    level = Fc + (Fs - Fc) * jnp.exp(-jnp.square(omega / omega_s))
    return level * jnp.tanh(omega / omega_c)


def disturbance(t, const, amp, freq, step, t_step):
    return const + amp * jnp.sin(2.0 * jnp.pi * freq * t) + step * (t >= t_step)


def dynamics(x, u, t, p: PlantParams):
    """ẋ for applied (already saturated) motor torque u."""
    x1, x2, x3, x4 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    Ts = shaft_torque(x3 - x1, p)
    d_l = disturbance(t, p.dl_const, p.dl_amp, p.dl_freq, p.dl_step, p.dl_t_step)
    d_m = disturbance(t, p.dm_const, p.dm_amp, p.dm_freq, p.dm_step, p.dm_t_step)
    Tfl = friction(x2, p.Fc_l, p.Fs_l, p.omega_s, p.omega_c)
    Tfm = friction(x4, p.Fc_m, p.Fs_m, p.omega_s, p.omega_c)
    dx2 = (-p.b_l * x2 + Ts - Tfl + d_l) / p.J_l
    dx4 = (u - p.b_m * x4 - Ts - Tfm + d_m) / p.J_m
    return jnp.stack([x2, dx2, x4, dx4], axis=-1)


def saturate(u, p: PlantParams):
    return jnp.clip(u, -p.u_max, p.u_max)


def rk4(f, x, t, dt, n):
    """n classical RK4 steps of size dt of ẋ = f(x, t), unrolled (n is static)."""
    for _ in range(n):
        k1 = f(x, t)
        k2 = f(x + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = f(x + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = f(x + dt * k3, t + dt)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        t = t + dt
    return x


def step(x, u, t, h, substeps, p: PlantParams):
    """Advance the plant over one control sample [t, t+h] with u held (ZOH)."""
    return rk4(lambda xx, tt: dynamics(xx, u, tt, p), x, t, h / substeps, substeps)
