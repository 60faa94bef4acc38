"""Figures of ``anfc compare`` and ``anfc sweep`` (matplotlib, Agg, written atomically)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .. import files

COLORS = {"anfc": "tab:blue", "anc": "tab:orange", "pid": "tab:green"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _ratio(v, scale: float) -> float:
    return np.nan if v is None else float(v) / scale


def cdf_figure(rows: Sequence[dict], controllers: Sequence[str], phiinf1: float, phi01: float, path: str,
               transient: float | None = None) -> list:
    """Empirical CDF of max|e1|/φ∞1 per controller (log x): over the whole run and, in a
    second panel, after the transient (the start-up peak and the steady accuracy differ).

    The fraction is of all runs of a controller, so runs whose figure is undefined (diverged
    before it) keep the curve below 1. Returns the curves drawn: (column, controller, x, y).
    """
    plt = _plt()
    panels = [("max_abs_e1", "whole run")]
    if transient is not None:
        panels.append(("max_abs_e1_after", f"after t = {transient:g} s"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), dpi=100, squeeze=False,
                             sharey=True)
    curves = []
    for ax, (key, title) in zip(axes[0], panels):
        for ctl in controllers:
            sel = [r for r in rows if r["controller"] == ctl]
            v = np.array([_ratio(r[key], phiinf1) for r in sel])
            v = np.sort(v[np.isfinite(v)])
            if v.size == 0:
                continue
            ndiv = sum(int(r["diverged"]) for r in sel)
            viol = np.mean([int(r["violated"]) for r in sel])
            y = np.arange(1, v.size + 1) / len(sel)
            ax.step(np.maximum(v, 1e-6), y, where="post", color=COLORS.get(ctl), lw=1.6,
                    label=f"{ctl.upper()}: violated {viol:.1%}, diverged {ndiv}")
            curves.append((key, ctl, v, y))
        ax.axvline(1.0, color="k", ls="--", lw=0.8)
        ax.axvline((phi01 + phiinf1) / phiinf1, color="k", ls=":", lw=0.8)
        ax.text(1.0, 0.02, " φ∞1", fontsize=8)
        ax.text((phi01 + phiinf1) / phiinf1, 0.1, " F1(0)", fontsize=8)
        ax.set_xscale("log")
        from matplotlib.ticker import NullFormatter
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(f"max|e1| / φ∞1 ({title})")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="upper left")
    axes[0, 0].set_ylabel(f"fraction of runs (n = {sum(1 for r in rows if r['controller'] == controllers[0])} each)")
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)
    return curves


def violation_figure(by_family: dict, by_plant: dict, path: str):
    """Grouped bars: violation_rate_runs per reference family and per plant draw."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4), dpi=110, gridspec_kw={"width_ratios": [5, 4]})
    for ax, table, title in ((axes[0], by_family, "reference family"), (axes[1], by_plant, "plant draw")):
        ctls = list(table)
        groups = sorted({g for d in table.values() for g in d})
        w = 0.8 / max(len(ctls), 1)
        x = np.arange(len(groups))
        for j, ctl in enumerate(ctls):
            vals = [table[ctl].get(g) for g in groups]
            ax.bar(x + (j - (len(ctls) - 1) / 2) * w, [np.nan if v is None else v for v in vals], w,
                   color=COLORS.get(ctl), label=ctl.upper())
        ax.set_xticks(x, groups, fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_xlabel(title)
        ax.set_ylabel("violation rate (share of runs)")
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)


def worst_figure(traces: dict, path: str):
    """e1(t) of the worst runs of each controller (rows) with the funnel ±F1(t)."""
    plt = _plt()
    ctls = [c for c in traces if traces[c]]
    k = max((len(traces[c]) for c in ctls), default=1)
    fig, axes = plt.subplots(len(ctls), k, figsize=(3.3 * k, 2.3 * len(ctls)), dpi=100, squeeze=False)
    for i, ctl in enumerate(ctls):
        for j in range(k):
            ax = axes[i, j]
            if j >= len(traces[ctl]):
                ax.axis("off")
                continue
            meta, row, t, e1, F1 = traces[ctl][j]
            ax.fill_between(t, -F1, F1, color="0.85", lw=0, label="±F1")
            ax.plot(t, e1, color=COLORS.get(ctl), lw=0.9, label="e1")
            lim = max(float(np.max(np.abs(e1))), float(np.max(F1))) * 1.1
            ax.set_ylim(-lim, lim)
            tag = " diverged" if int(row["diverged"]) else ""
            ax.set_title(f"{ctl.upper()} case {meta['case']}: {meta['family']}, {meta['plant_kind']}{tag}\n"
                         f"max|e1| = {_ratio(row['max_abs_e1'], 1.0):.3g} rad", fontsize=7)
            ax.tick_params(labelsize=7)
            if i == len(ctls) - 1:
                ax.set_xlabel("t (s)", fontsize=7)
            if j == 0:
                ax.set_ylabel("e1 (rad)", fontsize=7)
    axes[0, 0].legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)


def color_limits(values, bounds=(-np.inf, np.inf)) -> tuple:
    """(vmin, vmax) of one colour scale for all ``values``: their finite range. When every value
    is the same: the whole of ``bounds`` (the values the statistic can take) if both are finite
    (a rate of 0.000 everywhere: 0 to 1), else ±10 % around it (±1 around 0), moved up to stay
    above a finite lower bound (0 diverged everywhere: 0 to 2)."""
    lo_b, hi_b = (float(b) for b in bounds)
    v = np.asarray(values, float).ravel()
    v = v[np.isfinite(v)]
    if v.size and v.max() > v.min():
        return float(v.min()), float(v.max())
    if np.isfinite(lo_b) and np.isfinite(hi_b):
        return lo_b, hi_b
    x = float(v[0]) if v.size else max(lo_b, 0.0)
    span = abs(x) / 10 if x else 1.0
    lo = max(x - span, lo_b)
    return lo, lo + 2 * span


def heatmap_figure(xname: str, xs, yname: str, ys, values: dict, label: str, path: str,
                   bounds=(-np.inf, np.inf)) -> dict:
    """One heat map per controller of ``values[ctl]`` (shape (len(ys), len(xs))), all on one
    colour scale (``color_limits``; ``bounds``: the values the metric can take). Returns the
    colours painted, {ctl: RGBA array}."""
    import matplotlib.colors

    plt = _plt()
    ctls = list(values)
    fig, axes = plt.subplots(1, len(ctls), figsize=(3.6 * len(ctls) + 0.8, 3.2), dpi=110, squeeze=False,
                             layout="constrained")
    norm = matplotlib.colors.Normalize(*color_limits(np.concatenate([np.ravel(v) for v in values.values()]), bounds))
    images = {}
    for ax, ctl in zip(axes[0], ctls):
        images[ctl] = ax.imshow(values[ctl], origin="lower", aspect="auto", norm=norm, cmap="viridis")
        ax.set_xticks(range(len(xs)), [f"{v:.3g}" for v in xs], fontsize=7, rotation=45)
        ax.set_yticks(range(len(ys)), [f"{v:.3g}" for v in ys], fontsize=7)
        ax.set_xlabel(xname, fontsize=8)
        ax.set_ylabel(yname, fontsize=8)
        ax.set_title(ctl.upper(), fontsize=9)
        for (yi, xi), v in np.ndenumerate(values[ctl]):
            ax.text(xi, yi, f"{v:.2g}", ha="center", va="center", fontsize=6, color="w" if norm(v) < 0.5 else "k")
    fig.colorbar(images[ctls[-1]], ax=axes[0].tolist(), label=label)
    files.save_figure(fig, path)
    painted = {ctl: im.to_rgba(im.get_array()) for ctl, im in images.items()}
    plt.close(fig)
    return painted


def line_figure(xname: str, xs, values: dict, label: str, path: str):
    """One-parameter sweeps: the metric against the parameter, one line per controller."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.5), dpi=110)
    for ctl, v in values.items():
        ax.plot(xs, v, "o-", color=COLORS.get(ctl), label=ctl.upper())
    ax.set_xlabel(xname)
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)


def demand_figure(demand: dict, controllers: Sequence[str], path: str, phiinf1: float) -> list:
    """max|e1| against the torque demand D (``anfc compare --demand``): while the demand exceeds u_max
    and after it, p50 (solid) and p95 (dashed) of each controller over its non-diverged runs; the
    diverged count in the legend. Returns the lines drawn: (panel key, controller, D, p50, p95)."""
    plt = _plt()
    ds = [float(d) for d in demand]
    fig, axes = plt.subplots(1, 2, figsize=(10.4, 3.8), dpi=100, squeeze=False, sharey=True)
    lines = []
    for ax, (key, title) in zip(axes[0], (("max_abs_e1_over", "while the demand exceeds u_max"),
                                           ("max_abs_e1_post", "after the last over-limit sample"))):
        for ctl in controllers:
            per = [demand[d].get(ctl) for d in demand]
            if not all(per):
                continue
            p50 = np.array([np.nan if s[f"{key}_p50"] is None else s[f"{key}_p50"] for s in per])
            p95 = np.array([np.nan if s[f"{key}_p95"] is None else s[f"{key}_p95"] for s in per])
            ndiv = ", ".join(str(s["diverged"]) for s in per)
            ax.plot(ds, p50, "o-", color=COLORS.get(ctl), lw=1.6, label=f"{ctl.upper()} (diverged {ndiv})")
            ax.plot(ds, p95, "s--", color=COLORS.get(ctl), lw=1.0)
            lines.append((key, ctl, ds, p50, p95))
        ax.axhline(phiinf1, color="k", ls=":", lw=0.8)
        ax.text(ds[0], phiinf1, " φ∞1", fontsize=8, va="bottom")
        ax.set_yscale("log")
        ax.set_xlabel("torque demand D = u_req / u_max")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("max|e1| (rad): p50 solid, p95 dashed")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)
    return lines
