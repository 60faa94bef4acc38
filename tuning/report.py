"""Figures of a tuning run: the loss curve and the paper's two cases before/after."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from anfc_jax import files  # noqa: E402
from anfc_jax.sim import controllers  # noqa: E402

from .loss import PARTS  # noqa: E402


def loss_curve(history: list, validations: list, baseline: dict | None, path: str, batch: int) -> None:
    """Training loss (each step on its own fresh minibatch) and its parts against rollouts
    (steps × batch); the validation loss of every validated Adam iterate (circles, filled where
    the constraints are met); CMA-ES generation best if a baseline ran."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    pos = lambda v: np.where(np.isfinite(v) & (v > 0), v, np.nan)  # a log axis takes neither 0 nor inf
    if history:
        x = (np.array([h["step"] for h in history]) + 1) * batch
        ax.plot(x, pos(np.array([h["loss"] for h in history], float)), "k-", lw=1.5, label="training loss")
        for p in PARTS:
            if p in history[0]:
                v = pos(np.array([h[p] for h in history], float))
                if np.any(v > 0):
                    ax.plot(x, v, lw=0.8, label=p)
    val = [v for v in validations if v["where"].startswith(("adam:", "start:"))]
    if val:
        xs = np.array([0 if v["where"].startswith("start") else int(v["where"].split(":")[1]) for v in val]) * batch
        ys = pos(np.array([v["summary"]["loss"] if v["summary"]["loss"] is not None else np.nan for v in val], float))
        ok = np.array([v["verdict"]["feasible"] for v in val])
        ax.plot(xs, ys, "b-", lw=1, alpha=0.5)
        ax.plot(xs[ok], ys[ok], "bo", ms=5, label="validation (constraints met)")
        ax.plot(xs[~ok], ys[~ok], "bo", mfc="none", ms=5, label="validation (violated)")
    if baseline:
        hb = baseline["history"]
        xb = (np.array([h["generation"] for h in hb]) + 1) * baseline["popsize"] * batch
        ax.plot(xb, pos(np.array([h["gen_best"] for h in hb], float)), "r--", lw=1.5, label="CMA-ES generation best")
    ax.set_yscale("log")
    ax.set_xlabel("training rollouts")
    ax.set_ylabel("loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    files.save_figure(fig, path, dpi=110)
    plt.close(fig)


def before_after(before: dict, after: dict, controller: str, path: str, names=("before", "after")) -> None:
    """Row per paper case: e1 with the funnel ±F1 (before, after); max_i |e_i|/F_i (after)."""
    cases = list(after)
    fig, axes = plt.subplots(len(cases), 2, figsize=(11, 3.4 * len(cases)), squeeze=False)
    for r, case in enumerate(cases):
        a, b = after[case], before[case]
        ax = axes[r, 0]
        t = a["t"]
        F1 = a["F"][:, 0]
        ax.fill_between(t, -F1, F1, color="0.85", label="funnel ±F1")
        eb = b["e"][:, 0]
        lim = 1.5 * float(np.max(F1))
        ax.plot(b["t"], np.clip(eb, -lim, lim), "r-", lw=0.8,
                label=f"{names[0]}{' (diverged)' if b['diverged'] else ''}")
        ax.plot(t, a["e"][:, 0], "b-", lw=0.8, label=names[1])
        ax.set_ylim(-lim, lim)
        ax.set_title(f"{case}: e1 = x1 − x_d (rad)")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=8, loc="upper right")
        ax = axes[r, 1]
        n_s = 4 if controllers.get(controller).own_funnel else 1
        for i in range(n_s):
            ax.semilogy(t, np.abs(a["e"][:, i]) / a["F"][:, i] + 1e-12, lw=0.8, label=f"|e{i + 1}|/F{i + 1}")
        ax.axhline(1.0, color="k", lw=1)
        ax.set_ylim(1e-4, 3)
        ma = a["metrics"]
        ax.set_title(f"{case} after: viol/surface {np.round(ma['violation_fraction_per_surface'], 4).tolist()}",
                     fontsize=9)
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7, loc="lower right", ncol=2)
    fig.tight_layout()
    files.save_figure(fig, path, dpi=100)
    plt.close(fig)
