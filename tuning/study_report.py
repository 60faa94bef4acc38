"""Outputs of ``anfc study``: study.json (the interface scripts rely on), summary.md and the
figures (tracking vs effort, CDF of max|e1|)."""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from anfc_jax import files

from . import paired
from .study_eval import HELDOUT_KEYS

COLORS = {"anfc": "tab:blue", "anc": "tab:orange", "pid": "tab:green"}


def study_json(controllers: Sequence[str], results: dict, heldout: dict, table: dict) -> dict:
    """{"controllers": {ctl: {tuned_preset, budget_used, heldout}}, "paired": {"a-b": {metric:
    {mean, ci95, win_rate}}}}, nothing more (extra detail goes to details.json)."""
    return {"controllers": {c: {"tuned_preset": f"tuned_{c}.toml", "budget_used": results[c]["budget_used"],
                                "heldout": {k: heldout[c][k] for k in HELDOUT_KEYS}} for c in controllers},
            "paired": table}


def _f(v, fmt="{:.4g}") -> str:
    return "–" if v is None else fmt.format(v)


def summary_markdown(info: dict, controllers, results: dict, heldout: dict, table: dict, used: dict) -> str:
    lines = ["# anfc study", "",
             f"Preset `{info['preset']}`; training: fresh minibatches of {info['train_batch']} cases (reference "
             f"families × plant draws × sensor noise, seed {info['seed']}), {info['train_horizon']:g} s; "
             f"validation: {info['val_n']} cases, {info['val_horizon']:g} s; held-out: N = {info['n']} cases "
             f"(seed {info['heldout_seed']}), {info['heldout_horizon']:g} s, {info['dtype']}. Budget per "
             f"controller: {info['budget']:g} {info['unit']}: the start phase (validations, the global stage if "
             "the start diverges or saturates), then half Adam and half CMA-ES on fresh minibatches; each "
             "controller keeps its best validated point (the anfc-tune engine's selection).", "",
             "## Tuning", "",
             "| controller | start | selected | validation loss | constraints | ρ = t(grad)/t(fwd) | "
             "Adam steps | CMA-ES gens | validations | rollouts used |", "|" + "---|" * 10]
    for c in controllers:
        r, b = results[c], results[c]["budget_used"]
        v = r["verdict"]
        cons = "met" if v["feasible"] else "violates " + ", ".join(v["violated"])
        lines.append(f"| {c.upper()} | {r['start']} | {r['selected']} | {_f(r['validation']['loss'])} | {cons} | "
                     f"{b['grad_cost_ratio']:.3g} | {b['adam']['steps']} | {b['cmaes']['generations']} | "
                     f"{b['validation']['validations']} | {b['total_rollouts']:.4g} |")
    lines += ["", "## Held-out results", "",
              "| controller | violation rate (runs) | violation share (samples) | max\\|e1\\| p50 (rad) | "
              "p95 (rad) | mean RMS e1 (rad) | mean TV(u) (N·m) | diverged |", "|" + "---|" * 8]
    for c in controllers:
        h = heldout[c]
        lines.append(f"| {c.upper()} | {_f(h['violation_rate_runs'], '{:.3f}')} | "
                     f"{_f(h['violation_share_samples'], '{:.4f}')} | {_f(h['max_abs_e1_p50'])} | "
                     f"{_f(h['max_abs_e1_p95'])} | {_f(h['rms_e1_mean'])} | {_f(h['tv_u_mean'])} | "
                     f"{h['diverged']} |")
    lines += ["", "## Paired differences (first − second, per case; negative = first better)", "",
              "Mean with percentile-bootstrap 95 % CI over cases (2000 resamples, seeded) and win rate of "
              "the first (ties half). max\\|e1\\| (whole run), RMS e1 and TV(u) leave out cases where "
              "either side diverged (n = cases used); the win rate counts every case, a diverged side "
              "losing.", "",
              "| pair | metric | mean | 95 % CI | win rate | n |", "|---|---|---|---|---|---|"]
    for pair, metrics in table.items():
        for m, s in metrics.items():
            lo, hi = s["ci95"]
            lines.append(f"| {pair.upper()} | {m} | {_f(s['mean'])} | [{_f(lo)}, {_f(hi)}] | "
                         f"{_f(s['win_rate'], '{:.3f}')} | {used[pair][m]} |")
    return "\n".join(lines) + "\n"


def pareto_figure(rows, controllers, path: str):
    """Held-out RMS e1 against TV(u): one cloud of cases per controller (non-diverged runs), the
    median marked, with 5–95 % percentile bars on both axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.4), dpi=100)
    for c in controllers:
        rs = [r for r in rows if r["controller"] == c and not int(r["diverged"])]
        if not rs:
            continue
        tv = np.maximum([float(r["tv_u"]) for r in rs], 1e-9)
        rms = np.maximum([float(r["rms_e1"]) for r in rs], 1e-12)
        col = COLORS.get(c)
        ax.scatter(tv, rms, s=9, alpha=0.35, color=col, lw=0)
        mx, my = np.median(tv), np.median(rms)
        xq, yq = np.percentile(tv, [5, 95]), np.percentile(rms, [5, 95])
        ax.errorbar([mx], [my], xerr=[[mx - xq[0]], [xq[1] - mx]], yerr=[[my - yq[0]], [yq[1] - my]],
                    fmt="o", color=col, ms=7, capsize=3, label=f"{c.upper()} (median, 5–95 %)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("TV(u) = Σ|Δu| over the run (N·m)")
    ax.set_ylabel("RMS e1 (rad)")
    ax.set_title("Tracking vs effort, held-out cases")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.save_figure(fig, path)
    plt.close(fig)


def write_all(out: str, info: dict, controllers, results: dict, rows, spec, transient: float,
              figures: bool = True) -> dict:
    """Write study.json, details.json, summary.md and the figures; return study.json's dict."""
    from anfc_jax.experiments import figures as cfig

    from .study_eval import heldout_summary

    heldout = {c: heldout_summary(rows, c) for c in controllers}
    table, used = paired.paired_table(rows, controllers)
    doc = study_json(controllers, results, heldout, table)
    files.write_json(os.path.join(out, "details.json"), {"info": info, "tuning": results, "paired_cases_used": used})
    files.write_text(os.path.join(out, "summary.md"), summary_markdown(info, controllers, results, heldout, table, used))
    if figures:
        pareto_figure(rows, controllers, os.path.join(out, "pareto.png"))
        cfig.cdf_figure(rows, controllers, float(np.asarray(spec.phiinf)[0]), float(np.asarray(spec.phi0)[0]),
                        os.path.join(out, "cdf_max_e1.png"), transient=transient)
    files.write_json(os.path.join(out, "study.json"), doc)  # last: its presence marks a finished study
    return doc
