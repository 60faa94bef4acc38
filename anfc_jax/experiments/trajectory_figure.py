"""Figures in the style of the paper's Fig. 6 and 7: position, error with the ±F1 funnel, torque."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..files import save_figure  # noqa: E402

COLORS = {"anfc": "tab:red", "anc": "tab:blue", "pid": "tab:green"}
LABELS = {"anfc": "ANFC", "anc": "ANC", "pid": "PID"}


def _div_time(rec):
    d = np.asarray(rec.diverged)
    return float(np.asarray(rec.t)[np.argmax(d)]) if d.any() else None


def plot_case(records: dict, title: str, path: str) -> None:
    """records: {controller: Record (numpy-convertible)}; writes one PNG with three panels."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 8.5), sharex=True, constrained_layout=True)
    any_rec = next(iter(records.values()))
    t = np.asarray(any_rec.t)
    F1 = np.asarray(any_rec.F)[:, 0]
    axes[0].plot(t, np.asarray(any_rec.x_d), "k--", lw=1.5, label="$x_d$")
    axes[1].fill_between(t, -F1, F1, color="0.85", label="funnel $\\pm F_1$")
    axes[1].plot(t, F1, color="0.4", lw=0.8)
    axes[1].plot(t, -F1, color="0.4", lw=0.8)
    emax = 0.0
    for name, rec in records.items():
        c, lab = COLORS.get(name), LABELS.get(name, name)
        td = _div_time(rec)
        if td is not None:
            lab += f" (diverged at {td:.2f} s)"
        x1 = np.asarray(rec.x)[:, 0]
        e1 = np.asarray(rec.e)[:, 0]
        live = ~np.asarray(rec.diverged)
        axes[0].plot(t[live], x1[live], color=c, lw=1.0, label=lab)
        axes[1].plot(t[live], e1[live], color=c, lw=1.0, label=lab)
        axes[2].plot(t[live], np.asarray(rec.u)[live], color=c, lw=0.8, label=lab)
        if live.any():
            emax = max(emax, float(np.max(np.abs(e1[live]))))
    lim = min(max(emax, float(F1.max())) * 1.1, 5.0 * float(F1.max()))
    axes[1].set_ylim(-lim, lim)
    axes[0].set_ylabel("load position $x_1$ [rad]")
    axes[1].set_ylabel("tracking error $e_1$ [rad]")
    axes[2].set_ylabel("control torque $u$ [N·m]")
    axes[2].set_xlabel("time [s]")
    axes[0].set_title(title)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    save_figure(fig, path, dpi=110)
    plt.close(fig)
