"""A torque excitation for an identification experiment, designed from a preset's model.

    u(t) = w(t)·[A_s·sin(2π f_s t) + A_m·m(t)]

- f_s (the slow part) reverses the torque and the speed: the backlash gap is crossed and the
  Coulomb friction seen at both signs, twice per period. Its amplitude A_s drives the rigid body
  (J = J_m + J_l, b = b_m + b_l of ``[model]``) to a speed amplitude of ``speed_share``·v_max
  (the servo's reference limit, ``families.servo_limits``), plus both Coulomb levels of ``[plant]``;
- m(t), peak 1, is a Schroeder-phased multisine on log-spaced lines of [f_lo, f_hi] plus a
  logarithmic sweep over the same band (the sweep's share ``sweep_share``), so that the
  anti-resonance f_a = √(k/J_l)/2π and the resonance f_r = √(k(1/J_m + 1/J_l))/2π are inside:
  f_lo = f_a/8, f_hi = min(1.5·f_r, 0.4/h);
- w(t) tapers in and out over ``taper`` seconds (from rest, back to rest);
- A_m = ``peak_share``·u_max − A_s, so |u| ≤ peak_share·u_max < u_max always.

f_s = f_lo/4, and the shortest record that ``anfc identify`` accepts for a preset is
``MIN_SLOW_PERIODS`` periods of f_s (``band(model, h).min_duration``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

MIN_SLOW_PERIODS = 4  # a record shorter than this many slow periods is refused ("too short for the band")
N_LINES = 48  # multisine lines


class Band(NamedTuple):
    f_a: float  # Hz, anti-resonance of the model √(k/J_l)/2π
    f_r: float  # Hz, resonance √(k(1/J_m + 1/J_l))/2π
    f_lo: float  # Hz, lowest multisine line
    f_hi: float  # Hz, highest multisine line
    f_s: float  # Hz, slow reversal

    @property
    def min_duration(self) -> float:
        """s, the shortest record for this band: MIN_SLOW_PERIODS periods of f_s."""
        return MIN_SLOW_PERIODS / self.f_s


def band(model, h: float) -> Band:
    """The excitation band of a ``ModelParams`` (J_m, J_l, k) at sample time h."""
    J_m, J_l, k = float(model.J_m), float(model.J_l), float(model.k)
    f_a = math.sqrt(k / J_l) / (2 * math.pi)
    f_r = math.sqrt(k * (1 / J_m + 1 / J_l)) / (2 * math.pi)
    f_lo = f_a / 8
    f_hi = min(1.5 * f_r, 0.4 / h)
    return Band(f_a, f_r, f_lo, f_hi, f_lo / 4)


class Excitation(NamedTuple):
    t: np.ndarray  # (T,) s, sample times k·h
    u: np.ndarray  # (T,) N·m, torque command
    band: Band
    A_s: float  # N·m, slow amplitude
    A_m: float  # N·m, multisine + sweep peak


def design(preset, duration: float = 60.0, seed: int = 0, speed_share: float = 0.25, peak_share: float = 0.9,
           sweep_share: float = 0.3, taper: float = 0.5) -> Excitation:
    """The excitation of ``preset`` (its ``[model]``, the Coulomb levels and u_max of ``[plant]``,
    ``sim.h``); ``seed`` draws nothing but the Schroeder phase offset, so two seeds give two
    different but equally flat multisines. ValueError if the duration is shorter than the band needs
    or the torque limit cannot drive the slow part."""
    from ..experiments.families import servo_limits

    h = float(preset.sim.h)
    b = band(preset.model, h)
    if not duration >= b.min_duration:
        raise ValueError(f"--duration must be >= {b.min_duration:.3g} s ({MIN_SLOW_PERIODS} periods of the slow "
                         f"reversal f_s = {b.f_s:.3g} Hz of preset {preset.name!r}), got {duration!r}")
    if not 0 < peak_share < 1:
        raise ValueError(f"peak share must be in (0, 1), got {peak_share!r}")
    m, pl = preset.model, preset.plant
    u_max = float(pl.u_max)
    J, bb = float(m.J_m + m.J_l), float(m.b_m + m.b_l)
    v = speed_share * min(servo_limits(m, u_max).v_max, 1e3)
    A_s = v * abs(complex(bb, 2 * math.pi * b.f_s * J)) + float(pl.Fc_m + pl.Fc_l)
    A_m = peak_share * u_max - A_s
    if A_m <= 0.1 * peak_share * u_max:
        raise ValueError(f"preset {preset.name!r}: the slow part needs {A_s:.3g} N·m of u_max = {u_max:g} N·m; "
                         "lower the speed share")
    n = int(round(duration / h))
    t = np.arange(n) * h
    # multisine on log-spaced lines, each rounded to a multiple of 1/duration (periodic over the record)
    df = 1.0 / duration
    lines = np.unique(np.round(np.geomspace(b.f_lo, b.f_hi, N_LINES) / df)) * df
    rng = np.random.default_rng(seed)
    kk = np.arange(1, lines.size + 1)
    phases = -np.pi * kk * (kk - 1) / lines.size + rng.uniform(0, 2 * np.pi)  # Schroeder: low crest factor
    ms = np.zeros(n)
    for f, ph in zip(lines, phases):
        ms += np.sin(2 * np.pi * f * t + ph)
    ms /= np.max(np.abs(ms))
    # logarithmic sweep f_lo -> f_hi over the record
    K = math.log(b.f_hi / b.f_lo)
    sweep = np.sin(2 * np.pi * b.f_lo * duration / K * (np.exp(K * t / duration) - 1.0))
    mix = (1 - sweep_share) * ms + sweep_share * sweep
    mix /= np.max(np.abs(mix))
    w = np.ones(n)
    nt = int(round(taper / h))
    if nt > 0 and 2 * nt < n:
        ramp = 0.5 * (1 - np.cos(np.pi * np.arange(nt) / nt))
        w[:nt], w[n - nt:] = ramp, ramp[::-1]
    u = w * (A_s * np.sin(2 * np.pi * b.f_s * t) + A_m * mix)
    return Excitation(t, u, b, float(A_s), float(A_m))


def write(ex: Excitation, out: str, preset_name: str) -> list[str]:
    """excitation.csv (t, u) and excitation.png (the signal, a zoom and its spectrum) in ``out``."""
    import os

    from .. import files
    from .data import csv_text

    files.write_text(os.path.join(out, "excitation.csv"), csv_text({"t": ex.t, "u": ex.u}))
    _figure(ex, os.path.join(out, "excitation.png"), preset_name)
    return ["excitation.csv", "excitation.png"]


def _figure(ex: Excitation, path: str, name: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .. import files

    b = ex.band
    fig, ax = plt.subplots(3, 1, figsize=(9, 8))
    ax[0].plot(ex.t, ex.u, lw=0.4)
    ax[0].set(xlabel="t (s)", ylabel="u (N·m)", title=f"excitation for preset {name}: {ex.t[-1] + ex.t[1]:.3g} s, "
              f"|u| ≤ {np.max(np.abs(ex.u)):.3g} N·m")
    z = (ex.t >= ex.t[len(ex.t) // 2]) & (ex.t < ex.t[len(ex.t) // 2] + 2.0 / b.f_s)
    ax[1].plot(ex.t[z], ex.u[z], lw=0.6)
    ax[1].set(xlabel="t (s)", ylabel="u (N·m)", title="two slow periods")
    h = ex.t[1] - ex.t[0]
    U = np.abs(np.fft.rfft(ex.u)) / len(ex.u)
    f = np.fft.rfftfreq(len(ex.u), h)
    ax[2].loglog(f[1:], U[1:] + 1e-12, lw=0.4)
    for fx, lab in ((b.f_s, "f_s"), (b.f_a, "anti-resonance"), (b.f_r, "resonance")):
        ax[2].axvline(fx, color="k", ls="--", lw=0.7)
        ax[2].text(fx, ax[2].get_ylim()[1], lab, rotation=90, va="top", ha="right", fontsize=8)
    ax[2].axvspan(b.f_lo, b.f_hi, color="C1", alpha=0.1)
    ax[2].set(xlabel="f (Hz)", ylabel="|U(f)|", title=f"spectrum; band {b.f_lo:.3g}–{b.f_hi:.3g} Hz shaded")
    fig.tight_layout()
    files.save_figure(fig, path, dpi=110)
    plt.close(fig)
