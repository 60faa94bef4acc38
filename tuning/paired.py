"""Paired statistics of two controllers run on the same cases: mean difference, percentile
bootstrap 95 % confidence interval and win rate.

For a metric where lower is better (max|e1|, RMS e1, violation share, TV(u)) and a pair
(a, b), case i gives the difference d_i = m_a,i − m_b,i. Because both controllers saw the
same reference and the same plant draw, the case-to-case spread (hard references, stiff
plants) cancels in d_i and the interval is much narrower than two unpaired ones.

Diverged runs. After divergence the simulator freezes the state and stops the e- and
u-statistics, so max|e1|, RMS e1 and TV(u) of a diverged run describe the frozen loop, not
the controller: a case where either side diverged is *excluded* from the mean and the
interval of those metrics (never entered as 0). The violation share is defined for a
diverged run (every sample from the divergence on counts as outside F1), so every case
enters its mean and interval. In the win rate every case counts, for every metric: a side
that diverged loses against one that did not, two diverged sides tie.

Bootstrap: ``n_boot`` resamples of the case indices with replacement (NumPy generator with
a fixed seed), the mean of each resample, and the 2.5 / 97.5 percentiles of those means
(vectorised in blocks so that N = 4096 × 2000 resamples stays small in memory).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

N_BOOT = 2000
SEED = 0
BLOCK = 256  # resamples per vectorised block

# study metric -> (runs.csv column, whether a diverged case is excluded from mean and CI)
METRICS = {
    "max_abs_e1": ("max_abs_e1", True),
    "rms_e1": ("rms_e1", True),
    "violation_share": ("violation_fraction", False),
    "tv_u": ("tv_u", True),
}


def bootstrap_mean_ci(d, n_boot: int = N_BOOT, seed: int = SEED, level: float = 0.95) -> tuple:
    """(mean, [lo, hi]) of the mean of d with a percentile bootstrap over its entries.

    Returns (None, [None, None]) for an empty d; a single entry gives a zero-width interval.
    """
    d = np.asarray(d, float).reshape(-1)
    if d.size == 0:
        return None, [None, None]
    if not np.all(np.isfinite(d)):
        raise ValueError("paired differences must be finite (exclude undefined cases first)")
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    for start in range(0, n_boot, BLOCK):
        k = min(BLOCK, n_boot - start)
        idx = rng.integers(0, d.size, size=(k, d.size))
        means[start:start + k] = d[idx].mean(axis=1)
    q = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [q, 100.0 - q])
    return float(d.mean()), [float(lo), float(hi)]


def win_rate(a, b, div_a=None, div_b=None) -> Optional[float]:
    """Share of cases where a < b (a is better), ties counting half; a diverged side loses
    against a live one and two diverged sides tie, whatever their numbers."""
    a = np.asarray(a, float).reshape(-1)
    b = np.asarray(b, float).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired samples must have the same length, got {a.size} and {b.size}")
    if a.size == 0:
        return None
    da = np.zeros(a.size, bool) if div_a is None else np.asarray(div_a, bool).reshape(-1)
    db = np.zeros(b.size, bool) if div_b is None else np.asarray(div_b, bool).reshape(-1)
    score = np.where(a < b, 1.0, np.where(a > b, 0.0, 0.5))
    score = np.where(da & ~db, 0.0, score)
    score = np.where(db & ~da, 1.0, score)
    score = np.where(da & db, 0.5, score)
    return float(score.mean())


def paired(a, b, div_a, div_b, exclude_diverged: bool, n_boot: int = N_BOOT, seed: int = SEED) -> dict:
    """{"mean", "ci95", "win_rate"} of a − b over the cases (see the module docstring)."""
    a = np.asarray(a, float).reshape(-1)
    b = np.asarray(b, float).reshape(-1)
    div_a = np.asarray(div_a, bool).reshape(-1)
    div_b = np.asarray(div_b, bool).reshape(-1)
    keep = ~(div_a | div_b) if exclude_diverged else np.ones(a.size, bool)
    d = a[keep] - b[keep]
    keep_f = np.isfinite(d)
    mean, ci = bootstrap_mean_ci(d[keep_f], n_boot, seed)
    return {"mean": mean, "ci95": ci, "win_rate": win_rate(a, b, div_a, div_b)}


def n_used(div_a, div_b, exclude_diverged: bool) -> int:
    """Cases that enter the mean and the interval of a metric."""
    div_a = np.asarray(div_a, bool)
    div_b = np.asarray(div_b, bool)
    return int(np.sum(~(div_a | div_b))) if exclude_diverged else int(div_a.size)


def pairs(controllers) -> list[tuple]:
    """(first, second) for every ordered pair in registry order: anfc-anc, anfc-pid, anc-pid."""
    c = list(controllers)
    return [(c[i], c[j]) for i in range(len(c)) for j in range(i + 1, len(c))]


def columns_by_case(rows, controller: str, column: str) -> np.ndarray:
    """One controller's column of runs.csv rows, ordered by case index."""
    rs = sorted((r for r in rows if r["controller"] == controller), key=lambda r: int(r["case"]))
    return np.array([np.nan if r[column] in (None, "") else float(r[column]) for r in rs])


def paired_table(rows, controllers, n_boot: int = N_BOOT, seed: int = SEED) -> tuple[dict, dict]:
    """({"a-b": {metric: {mean, ci95, win_rate}}}, {"a-b": {metric: cases used}}) from rows."""
    table, used = {}, {}
    for a, b in pairs(controllers):
        key = f"{a}-{b}"
        ca = columns_by_case(rows, a, "case")
        cb = columns_by_case(rows, b, "case")
        if not np.array_equal(ca, cb):
            raise ValueError(f"paired statistics need the same cases for {a} and {b}")
        da = columns_by_case(rows, a, "diverged") > 0
        db = columns_by_case(rows, b, "diverged") > 0
        table[key], used[key] = {}, {}
        for metric, (col, excl) in METRICS.items():
            table[key][metric] = paired(columns_by_case(rows, a, col), columns_by_case(rows, b, col), da, db,
                                        excl, n_boot, seed)
            used[key][metric] = n_used(da, db, excl)
    return table, used
