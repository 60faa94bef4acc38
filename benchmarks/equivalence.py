"""The current closed-loop step computes the same loop as the step at an earlier commit.

    python benchmarks/equivalence.py [--commit 93c7d85] [--horizon 2] [--out FILE.json]

Extracts ``anfc_jax`` at ``--commit`` (``git archive``) as the package ``anfc_orig`` (default:
93c7d85, main before the performance work of issue 10: no static plant or reference
structure), then, in float64 with the default preset, for ANFC, ANC and PID on both paper
cases and on a batch of 8 random ramped sines:

1. one sample at a time: drives the ORIGINAL loop (``closed_loop``'s step) and, at every
   sample, applies the current step, narrowed to the plant's and reference's structure as
   ``rollout()`` runs it, to the same carry; reports the largest difference of the new
   carry and outputs relative to the largest element of each array (target ≤ 1e-15);
2. whole runs: the current rollout against the original one, next to the original's own
   jit-vs-no-jit difference (the rounding noise floor of this loop, which amplifies
   ulp-level differences by ≈ 1e8 over 2 s), and the run metrics.

The reference ramp-in changed on purpose since (issue 19: the C³ smoothstep): the original loop is
given the current reference function, and the DSC laws run with the original's feed-forward
through the CTDs (``ff = 0``), without the adaptation gate and the braking curve.

The step-level comparison needs the carry layout of ``anfc_jax.sim.rollout.LoopCarry``
(commits from the layer restructuring on); an older commit is refused with a message, as
is one not in the local history (an sdist or a shallow clone: skipped, status 0).
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from common import commit_available, extract_commit, sine_batch  # noqa: E402

DEFAULT_COMMIT = "93c7d85"


def _rel(a, b):
    import numpy as np
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(a))), 1e-300)) if a.size else 0.0


def _worst(x, y):
    """(largest relative difference over the leaves of two pytrees, the path of that leaf)."""
    import jax
    lx = jax.tree_util.tree_flatten_with_path(x)[0]
    ly = jax.tree_util.tree_leaves(y)
    if len(lx) != len(ly):
        raise ValueError(f"carries differ in structure: {len(lx)} vs {len(ly)} leaves")
    return max(((_rel(u, v), jax.tree_util.keystr(k)) for (k, u), v in zip(lx, ly)), default=(0.0, ""))


def old_config(orig_params, cfg):
    """The original SimConfig with the current one's values for the fields it has."""
    names = {f.name for f in dataclasses.fields(orig_params.SimConfig)}
    vals = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name in names}
    if "sensor" in vals:
        vals["sensor"] = orig_params.SimConfig().sensor  # ideal in both
    return orig_params.SimConfig(**vals)


def compare(commit: str = DEFAULT_COMMIT, horizon: float = 2.0, controllers=("anfc", "anc", "pid"),
            generic_m: bool = False) -> dict:
    """{"one_sample": {name: worst relative difference}, "runs": [...]} (see the module docstring).

    ``generic_m``: the one-sample step keeps the CTD exponent traced (as the original does) instead of
    the static m = 0.5 of ``rollout()``, whose square-root chain differs from the general power by a few
    ulp; the step is then the original's bit for bit. Float64: the caller enables x64 (``main`` does; the
    tests' conftest does)."""
    import jax
    import jax.numpy as jnp
    if not jax.config.jax_enable_x64:
        raise ValueError("equivalence.compare runs in float64: call jax.config.update('jax_enable_x64', True) "
                         "first (main() does)")
    sys.path.insert(0, extract_commit(commit))
    try:
        o_ro = importlib.import_module("anfc_orig.sim.rollout")
        o_par = importlib.import_module("anfc_orig.sim.params")
    except ImportError as exc:
        raise SystemExit(f"commit {commit} has no anfc_jax.sim.rollout.closed_loop ({exc}); "
                         f"pick a commit from the layer restructuring on") from None
    if not hasattr(o_ro, "closed_loop"):
        raise SystemExit(f"commit {commit}: anfc_jax.sim.rollout has no closed_loop; pick a later commit")
    from anfc_jax.config import presets
    from anfc_jax.sim import references
    from anfc_jax.sim import rollout as n_ro
    # the reference function changed on purpose after that commit (issue 19: the C³ ramp-in); the original
    # loop gets the current one, so that the comparison measures the loop and not the reference
    o_refs = importlib.import_module("anfc_orig.sim.references")
    o_refs.split_value_and_derivative = lambda r, t: references.split_value_and_derivative(r, t)
    P = presets.get("default")
    cfg = P.sim.replace(horizon=horizon)
    ocfg = old_config(o_par, cfg)
    refs = {"case1": references.paper_case("case1", P.ramp), "case2": references.paper_case("case2", P.ramp),
            "8 sines": sine_batch(8, P.ramp, seed=3)}
    one, runs = {}, []
    x0 = jnp.zeros(4)
    for ctrl in controllers:
        params, plant = P.params(ctrl), P.plant
        if hasattr(params, "ff"):  # the original law: the CTD feed-forward, no gate, no braking, no floor, no
            # model backlash (issue 19)
            params = params._replace(ff=0.0, adapt_gate=0.0, brake=0.0, inner_floor=0.0, brake_ahead=0.0,
                                     model=params.model._replace(alpha=0.0))
        for name, ref in refs.items():
            batched = np.ndim(ref.offset) > 0
            ncfg = n_ro.narrow(cfg, plant, ref, params)  # as rollout() runs it
            if generic_m:
                ncfg = ncfg.replace(ctd_m=None)
            tref = n_ro.trim_reference(ref)

            def old_loop(r):
                return o_ro.closed_loop(ctrl, ocfg, params, plant, r, x0)

            def new_loop(r):
                return n_ro.closed_loop(ctrl, ncfg, params, plant, r, x0)

            def pair(r, c, k):
                _, ostep = old_loop(r)
                nc0, nstep = new_loop(r)
                oc, oo = ostep(params, c, k)
                # the same carry in the current types (without the disturbances the narrowed loop leaves out)
                same = c if ncfg.plant_structure.disturbance else c._replace(dist=None)
                cur = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(nc0), jax.tree_util.tree_leaves(same))
                nc, no = nstep(params, cur, k)
                return oc, oo, nc, no

            if batched:
                init = jax.jit(jax.vmap(lambda r: old_loop(r)[0]))
                both = jax.jit(jax.vmap(pair, in_axes=(0, 0, None)))
            else:
                init = jax.jit(lambda r: old_loop(r)[0])
                both = jax.jit(pair)
            c = init(tref)
            w_carry = w_out = (0.0, "")
            for k in range(cfg.n_steps):
                oc, oo, nc, no = both(tref, c, jnp.asarray(k))
                strip = lambda carry: carry._replace(dist=None)
                w_carry = max(w_carry, _worst(strip(oc), strip(nc)) + (k,))
                w_out = max(w_out, _worst(oo, no) + (k,))
                c = oc
            one[f"{ctrl} {name}"] = {"carry": w_carry[0], "outputs": w_out[0], "carry_leaf": w_carry[1],
                                     "carry_sample": w_carry[2] if len(w_carry) > 2 else None,
                                     "outputs_leaf": w_out[1]}
            if not batched:
                args = (ctrl, params, plant, ref, P.spec)
                ro_ = o_ro.rollout(*args, ocfg)
                rj = o_ro.rollout(*args, ocfg, jit=False)
                rn = n_ro.rollout(*args, cfg)
                f = lambda r: (r.record.x, r.record.u, r.record.e, r.x_final)
                runs.append({"controller": ctrl, "case": name,
                             "current_vs_original": max(_rel(p, q) for p, q in zip(f(ro_), f(rn))),
                             "original_jit_vs_nojit": max(_rel(p, q) for p, q in zip(f(ro_), f(rj))),
                             "metrics": max(_rel(ro_.metrics[k], rn.metrics[k])
                                            for k in ("max_abs_e1", "rms_e1", "peak_abs_u"))})
    return {"commit": commit, "horizon": horizon, "dtype": "float64", "one_sample": one, "runs": runs}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--commit", default=DEFAULT_COMMIT)
    ap.add_argument("--horizon", type=float, default=2.0)
    ap.add_argument("--out", help="also write the figures to this JSON file")
    a = ap.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)  # an entry point: the one place that sets the precision
    if not commit_available(a.commit):
        print(f"skipped: commit {a.commit} is not in the local git history (an sdist or a shallow clone); "
              f"`git fetch --unshallow` brings it", file=sys.stderr)
        return 0
    res = compare(a.commit, a.horizon)
    print(f"original step: commit {a.commit}; float64; default preset; {a.horizon} s")
    print("1. one sample, same carry (max difference relative to the largest element of each array):")
    for k, v in res["one_sample"].items():
        where = f"  (carry{v['carry_leaf']} at sample {v['carry_sample']})" if v["carry"] else ""
        print(f"   {k:16s} carry {v['carry']:.1e}   outputs {v['outputs']:.1e}{where}")
    worst = max(max(v["carry"], v["outputs"]) for v in res["one_sample"].values())
    print(f"   worst {worst:.1e} ({'ok' if worst <= 1e-15 else 'ABOVE'} 1e-15)")
    print("2. whole runs (x, u, e, x_final; relative to the largest element):")
    for r in res["runs"]:
        print(f"   {r['controller']} {r['case']}: current vs original {r['current_vs_original']:.1e} | original jit vs "
              f"no-jit {r['original_jit_vs_nojit']:.1e} | metrics (max|e1|, RMS e1, peak |u|) {r['metrics']:.1e}")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0

if __name__ == "__main__":
    sys.exit(main())
