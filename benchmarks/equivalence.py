"""The restructured core computes the same loop as the core before the performance work.

    python benchmarks/equivalence.py [--commit d27640b]

Extracts ``anfc_jax`` at the given commit (``git archive``) as the package ``anfc_orig``, then,
in float64 with the current default preset on both paper cases over 2 s:

1. one sample at a time: drives the ORIGINAL loop and, at every sample, applies the original
   and the current controller step, plant step and reference to the same state; prints the
   largest difference relative to the largest element of each array;
2. whole runs: the current rollout against the original one, next to the original's own
   jit-vs-no-jit difference (the rounding noise floor of this loop, which amplifies ulp-level
   differences by ≈ 1e8 over 2 s), and the run metrics.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from common import commit_available, extract_commit  # noqa: E402


def _rel(a, b):
    import numpy as np
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(a))), 1e-300)) if a.size else 0.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--commit", default="d27640b")
    ap.add_argument("--horizon", type=float, default=2.0)
    a = ap.parse_args(argv)
    if not commit_available(a.commit):
        print(f"skipped: commit {a.commit} (the original core) is not in the local git history (an sdist or a "
              f"shallow clone); `git fetch --unshallow` brings it", file=sys.stderr)
        return 0
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    sys.path.insert(0, extract_commit(a.commit))
    o_ctrl = importlib.import_module("anfc_orig.controllers")
    o_plant = importlib.import_module("anfc_orig.plant")
    o_ref = importlib.import_module("anfc_orig.references")
    o_ro = importlib.import_module("anfc_orig.rollout")
    from anfc_jax.config import presets
    from anfc_jax.sim import controllers as n_ctrl, plant as n_plant, references as n_ref
    n_ro = importlib.import_module("anfc_jax.sim.rollout")
    P = presets.get("default")
    cfg = P.sim.replace(horizon=a.horizon)
    worst = {}

    def upd(name, x, y):
        for u, v in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)):
            worst[name] = max(worst.get(name, 0.0), _rel(u, v))

    print(f"original core: commit {a.commit}; float64; default preset; {a.horizon} s; both paper cases")
    for ctrl in ("anfc", "anc", "pid"):
        co, cn = o_ctrl.get_controller(ctrl), n_ctrl.get_controller(ctrl)
        params, plant = P.params(ctrl), P.plant
        for case in ("case1", "case2"):
            ref = n_ref.paper_case(case, P.ramp)
            rc = n_ref.split(n_ro.trim_reference(ref))
            ostep = jax.jit(lambda cs, m: co.step(params, cs, m, cfg))
            nstep = jax.jit(lambda cs, m: cn.step(params, cs, m, cfg))
            oplant = jax.jit(lambda x, u, t: o_plant.step(x, u, t, cfg.h, cfg.substeps, plant))
            nplant = jax.jit(lambda x, u, t: n_plant.step(x, u, t, cfg.h, cfg.substeps, plant,
                                                          n_plant.disturbances(t, cfg.h, cfg.substeps, plant)))
            oref = jax.jit(lambda t: o_ref.value_and_derivative(ref, t))
            nref = jax.jit(lambda t: n_ref.split_value_and_derivative(rc, t))
            x, t0 = jnp.zeros(4), jnp.zeros(())
            xd, xdd = oref(t0)
            cs = co.init(params, o_ctrl.Measurement(t0, x, xd, xdd, plant.u_max), cfg)
            for k in range(cfg.n_steps):
                t = jnp.asarray(k, jnp.float64) * cfg.h
                r_o = oref(t)
                upd("reference", r_o, nref(t))
                m = o_ctrl.Measurement(t, x, r_o[0], r_o[1], plant.u_max)
                so, uo, io = ostep(cs, m)
                upd(f"{ctrl} controller step", (so, uo, io), nstep(cs, m))
                u = jnp.clip(uo, -plant.u_max, plant.u_max)
                xo = oplant(x, u, t)
                upd("plant step", xo, nplant(x, u, t))
                x, cs = xo, so
    print("1. one sample, same state (max difference relative to the largest element):")
    for k, v in worst.items():
        print(f"   {k:22s} {v:.1e}")
    print("2. whole runs (x, u, e, x_final; relative to the largest element):")
    for ctrl in ("anfc", "anc", "pid"):
        for case in ("case1", "case2"):
            ref = n_ref.paper_case(case, P.ramp)
            args = (ctrl, P.params(ctrl), P.plant, ref, P.spec, cfg)
            ro_, rj = o_ro.rollout(*args), o_ro.rollout(*args, jit=False)
            rn = n_ro.rollout(*args)
            f = lambda r: (r.record.x, r.record.u, r.record.e, r.x_final)
            d_new = max(_rel(p, q) for p, q in zip(f(ro_), f(rn)))
            d_jit = max(_rel(p, q) for p, q in zip(f(ro_), f(rj)))
            d_m = max(_rel(ro_.metrics[k], rn.metrics[k]) for k in ("max_abs_e1", "rms_e1", "peak_abs_u"))
            print(f"   {ctrl} {case}: current vs original {d_new:.1e} | original jit vs no-jit {d_jit:.1e} | "
                  f"metrics (max|e1|, RMS e1, peak |u|) {d_m:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
