"""Summary statistics of a set of runs: one name per meaning, shared by compare, sweep, tuning
and studies.

- ``violation_rate_runs``: share of runs with any sample |e1| >= F1, or diverged (over all runs);
- ``violation_share_samples``: mean over all runs of the share of samples outside F1 (a
  diverged run counts every sample from its divergence on);
- ``max_abs_e1_p50`` / ``_p95`` / ``_max``, ``max_abs_e1_after_p95`` (rad), ``rms_e1_mean``
  (rad), ``peak_abs_u_max`` (N·m), ``tv_u_mean`` (N·m), ``rms_du_mean`` (N·m),
  ``saturated_share_mean``: percentiles, means and maxima over the **non-diverged** runs only
  (a diverged run's figures describe the frozen loop, not the controller), skipping runs
  whose figure is undefined (NaN); None where no such run is left;
- ``diverged``: the number of diverged runs.

Two entry points give the same numbers: ``summarize_metrics`` takes a batched metrics dict
(``rollout(...).metrics`` under vmap, leading axis = runs), ``summarize_rows`` takes the rows
of runs.csv (``storage.read_csv``: empty cells are None).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

SUMMARY_KEYS = ("violation_rate_runs", "violation_share_samples", "max_abs_e1_p50", "max_abs_e1_p95",
                "max_abs_e1_max", "max_abs_e1_after_p95", "rms_e1_mean", "peak_abs_u_max", "tv_u_mean",
                "rms_du_mean", "saturated_share_mean", "diverged")
RETIRED = {"violation_rate": ("violation_rate_runs", "violation_share_samples")}
# names that meant the same as a statistic's (or metric's) one name, used in records written
# before issue 18 (tuning's history.json, checkpoints): ``upgrade_names`` reads them
RENAMED = {"p95_max_abs_e1_after": "max_abs_e1_after_p95", "n_diverged": "diverged",
           "violation_rate_per_surface": "violation_fraction_per_surface"}
# the values each statistic can take (shares and rates in [0, 1], everything else >= 0): a
# figure's colour scale stays inside them
BOUNDS = {k: (0.0, 1.0) if k in ("violation_rate_runs", "violation_share_samples", "saturated_share_mean")
          else (0.0, float("inf")) for k in SUMMARY_KEYS}

# the per-run columns a summary reads (metrics-dict keys and runs.csv columns alike)
INPUTS = ("max_abs_e1", "max_abs_e1_after", "rms_e1", "peak_abs_u", "tv_u", "rms_du", "saturated_share",
          "violation_fraction", "diverged")

# statistic -> (per-run column, reduction over the non-diverged runs)
_REDUCED = {
    "max_abs_e1_p50": ("max_abs_e1", lambda v: np.percentile(v, 50)),
    "max_abs_e1_p95": ("max_abs_e1", lambda v: np.percentile(v, 95)),
    "max_abs_e1_max": ("max_abs_e1", np.max),
    "max_abs_e1_after_p95": ("max_abs_e1_after", lambda v: np.percentile(v, 95)),
    "rms_e1_mean": ("rms_e1", np.mean),
    "peak_abs_u_max": ("peak_abs_u", np.max),
    "tv_u_mean": ("tv_u", np.mean),
    "rms_du_mean": ("rms_du", np.mean),
    "saturated_share_mean": ("saturated_share", np.mean),
}


def check_key(key: str, where: str) -> str:
    """``key`` if it names a summary statistic; a retired name gets the names that replaced it."""
    if key in RETIRED:
        raise ValueError(f"{where} {key!r} is ambiguous and no longer accepted; use "
                         f"{' (share of runs) or '.join(repr(k) for k in RETIRED[key])} (mean share of samples)")
    if key not in SUMMARY_KEYS:
        raise ValueError(f"{where} must be one of {list(SUMMARY_KEYS)}, got {key!r}")
    return key


def upgrade_names(record, where: str, renamed: Mapping[str, str] = RENAMED, log=None):
    """``record`` (a dict, nested dicts and lists included) with every retired key under its
    current name; one message on stderr (or to ``log``) names what was renamed, in ``where``.
    A record holding both names of one meaning is refused (ValueError)."""
    import sys

    seen = set()

    def walk(x):
        if isinstance(x, list):
            return [walk(v) for v in x]
        if not isinstance(x, dict):
            return x
        out = {}
        for k, v in x.items():
            new = renamed.get(k, k)
            if new != k:
                seen.add(k)
                if new in x:
                    raise ValueError(f"{where}: holds both {k!r} and {new!r} (one meaning, two names)")
            out[new] = walk(v)
        return out

    res = walk(record)
    if seen:
        msg = f"{where}: read retired names " + ", ".join(f"{k!r} as {renamed[k]!r}" for k in sorted(seen))
        (log or (lambda m: print(m, file=sys.stderr)))(msg)
    return res


def fmt(v, spec: str) -> str:
    """A statistic for a table; None (no run to stand on) as –."""
    return "–" if v is None else format(v, spec)


def _column(values) -> np.ndarray:
    """Floats with None (an empty CSV cell) as NaN."""
    return np.array([np.nan if v is None else float(v) for v in np.ravel(np.asarray(values, dtype=object))])


def summarize_columns(cols: Mapping[str, Sequence]) -> dict:
    """The statistics of ``SUMMARY_KEYS`` from per-run columns (``INPUTS``; None or NaN = undefined)."""
    c = {k: _column(cols[k]) if k in cols else None for k in INPUTS}
    div = c["diverged"] > 0
    vf = c["violation_fraction"]
    out = {
        "violation_rate_runs": float(np.mean((vf > 0) | div)) if div.size else None,
        "violation_share_samples": float(np.mean(vf)) if div.size else None,
    }
    for key, (col, reduce) in _REDUCED.items():
        v = c[col]
        if v is None:
            out[key] = None
            continue
        v = v[~div]
        v = v[np.isfinite(v)]
        out[key] = float(reduce(v)) if v.size else None
    out["diverged"] = int(np.sum(div))
    return {k: out[k] for k in SUMMARY_KEYS}


def summarize_metrics(m: Mapping[str, np.ndarray]) -> dict:
    """Statistics of a batched metrics dict (leading axis = runs)."""
    return summarize_columns({k: np.asarray(m[k]).reshape(-1) for k in INPUTS if k in m})


def summarize_rows(rows: Sequence[dict], controllers: Sequence[str]) -> dict:
    """{controller: statistics} over the rows of each controller (controllers without rows left out)."""
    out = {}
    for ctl in controllers:
        rs = [r for r in rows if r["controller"] == ctl]
        if rs:
            out[ctl] = summarize_columns({k: [r.get(k) for r in rs] for k in INPUTS if k in rs[0]})
    return out


def violation_rate_by(rows: Sequence[dict], controllers: Sequence[str], key: str) -> dict:
    """{controller: {group: violation_rate_runs}} for a grouping column (e.g. 'family')."""
    groups = sorted({r[key] for r in rows}, key=str)
    out = {}
    for ctl in controllers:
        out[ctl] = {}
        for g in groups:
            rs = [r for r in rows if r["controller"] == ctl and r[key] == g]
            if rs:
                out[ctl][g] = summarize_columns({k: [r.get(k) for r in rs] for k in INPUTS if k in rs[0]})[
                    "violation_rate_runs"]
    return out


# ------------------------------------------------------------------------------ the torque-demand axis

DEMAND_KEYS = ("runs", "diverged", "lost_1rad", "max_abs_e1_over_p50", "max_abs_e1_over_p95", "max_abs_e1_over_max",
               "max_abs_e1_post_p50", "max_abs_e1_post_p95", "max_abs_e1_post_max", "t_reenter_f1_p50",
               "t_reenter_f1_p95", "t_reenter_f1_max", "dwell_runs", "reenter_dwell_share", "tail_runs",
               "reenter_tail_share", "saturated_share_mean")
REENTER_WINDOW = 1.0  # s: re-entry into F1 within this after the last over-limit sample counts (issue 19)


def _pct(v, q):
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else None


def demand_columns(cols: Mapping[str, Sequence], horizon: float, window: float = REENTER_WINDOW) -> dict:
    """Statistics of the runs of one controller at one torque demand (``DEMAND_KEYS``).

    ``lost_1rad``: runs with max|e1| >= 1 rad or diverged. Percentiles over the non-diverged runs.
    ``t_reenter_f1`` percentiles over the non-diverged runs with an over-limit sample (inf, a run that
    ends outside F1, counts in the share but not in the percentiles). ``reenter_dwell_share``: share of
    the *dwelling* runs (the reference at rest for ``window`` s or longer at the end: ``rest_s``) that
    are back inside F1 for good within ``window`` s of their last over-limit sample, a diverged run
    failing; ``reenter_tail_share``: the same over every run with ``window`` s or more left after its
    last over-limit sample (``tail_runs``), whatever the reference does there.
    """
    c = {k: _column(cols[k]) for k in ("diverged", "max_abs_e1", "max_abs_e1_over", "max_abs_e1_post",
                                        "t_reenter_f1", "t_over_last", "rest_s", "saturated_share")}
    div = c["diverged"] > 0
    live = ~div
    t_re = c["t_reenter_f1"]
    ok = live & (t_re <= window)
    over = np.isfinite(c["t_over_last"])  # runs with an over-limit sample (of the case: reference and plant draw)
    dwell = over & (c["rest_s"] >= window)
    tail = over & (horizon - c["t_over_last"] >= window)
    out = {"runs": int(div.size), "diverged": int(np.sum(div)),
           "lost_1rad": int(np.sum(div | (c["max_abs_e1"] >= 1.0)))}
    for key in ("max_abs_e1_over", "max_abs_e1_post"):
        v = c[key][live]
        out[f"{key}_p50"], out[f"{key}_p95"] = _pct(v, 50), _pct(v, 95)
        v = v[np.isfinite(v)]
        out[f"{key}_max"] = float(np.max(v)) if v.size else None
    v = t_re[live & np.isfinite(t_re)]
    out["t_reenter_f1_p50"], out["t_reenter_f1_p95"] = _pct(v, 50), _pct(v, 95)
    out["t_reenter_f1_max"] = float(np.max(v)) if v.size else None
    out["dwell_runs"], out["tail_runs"] = int(np.sum(dwell)), int(np.sum(tail))
    out["reenter_dwell_share"] = float(np.mean(ok[dwell])) if np.any(dwell) else None
    out["reenter_tail_share"] = float(np.mean(ok[tail])) if np.any(tail) else None
    v = c["saturated_share"][live]
    v = v[np.isfinite(v)]
    out["saturated_share_mean"] = float(np.mean(v)) if v.size else None
    return {k: out[k] for k in DEMAND_KEYS}


def demand_summary(rows: Sequence[dict], controllers: Sequence[str], horizon: float,
                   window: float = REENTER_WINDOW) -> dict:
    """{demand (as a string key): {controller: ``demand_columns``}} over the rows of ``anfc compare --demand``."""
    out = {}
    for d in sorted({float(r["demand"]) for r in rows}):
        out[f"{d:g}"] = {}
        for ctl in controllers:
            rs = [r for r in rows if r["controller"] == ctl and float(r["demand"]) == d]
            if rs:
                out[f"{d:g}"][ctl] = demand_columns({k: [r.get(k) for r in rs] for k in rs[0]}, horizon, window)
    return out
