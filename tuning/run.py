"""The tuning pipeline behind ``anfc-tune``: start point, optional global stage, Adam, report.

    start  : "start" (the preset as given), "cascade" (model-based bandwidth cascade,
             derived gain form; see cascade.py) or "auto": the cascade whenever none of
             its training runs diverges (ANFC/ANC), else the start with the lower loss
    global : optional CMA-ES stage over u before the gradient stage
    local  : optax Adam (default) or CMA-ES (``optimizer="cmaes"``) at the same rollouts
    report : tuned preset, held-out scores before/after, the paper's two cases, figures

Checkpoints (``DIR/checkpoint.npz``, written atomically) hold the chosen start, the
optimiser state and the history; ``resume`` continues from the last one and refuses a
checkpoint written by a different configuration.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax import io
from anfc_jax.config import presets
from anfc_jax.sim import references
from anfc_jax.sim.params import FunnelParams, PIDParams

from . import cascade, optimize, problem, space as space_mod
from .loss import LossConfig, parse_weights

from anfc_jax.sim import rollout as _rollout

CHECKPOINT = "checkpoint.npz"


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    preset: str = "paper"
    controller: str = "anfc"
    params: Optional[str] = None  # None: space.DEFAULT_PARAMS[controller]
    bounds: str = ""
    steps: int = 150
    batch: int = 8
    horizon: float = 4.0  # s, training horizon
    lr: Optional[float] = None  # None: DEFAULT_LR[controller]
    schedule: str = "cosine"
    clip: float = 1.0
    patience: int = 40
    seed: int = 0
    dtype: str = "float64"
    init: str = "auto"  # auto | start | cascade
    global_stage: str = "none"  # none | cmaes
    global_generations: int = 20
    optimizer: str = "adam"  # adam | cmaes
    popsize: int = 16
    cmaes_sigma: float = 0.5  # log-units (local); the global stage uses 2
    weights: str = ""
    tracking: str = "rms"
    aggregate: str = "mean"
    cvar_alpha: float = 0.25
    perturb: float = 0.1  # ± fraction of the plant draws
    segment: int = 0  # samples per checkpoint segment (0 = one level)
    truncate: float = 0.0  # s, truncated-backprop window (0 = full horizon)
    # not part of the fingerprint (they do not change the optimisation):
    checkpoint_every: int = 10
    holdout: int = 256
    holdout_horizon: float = 10.0
    baseline: bool = False
    tighten: bool = False
    tighten_factor: float = 0.85
    tighten_steps: int = 30
    figures: bool = True

    def replace(self, **kw) -> "TuneConfig":
        return dataclasses.replace(self, **kw)


# Adam rate in log-units per controller, measured (docs/tuning.md): ANFC's stiff cascade
# needs small relative steps (0.05 left the funnels on held-out runs); PID needs large moves.
DEFAULT_LR = {"anfc": 0.02, "anc": 0.05, "pid": 0.1}

REPORT_ONLY = ("checkpoint_every", "holdout", "holdout_horizon", "baseline", "tighten", "tighten_factor",
               "tighten_steps", "figures")


# --------------------------------------------------------------------------- set-up

@dataclasses.dataclass
class Setup:
    cfg: TuneConfig
    preset: presets.Preset
    space: space_mod.ParamSpace
    lc: LossConfig
    adam: optimize.AdamConfig


def validate(c: TuneConfig) -> Setup:
    """All checks of the user's input; raises ValueError naming field, value and what is allowed."""
    for name in ("steps", "batch", "popsize", "checkpoint_every", "holdout"):
        v = getattr(c, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
    if c.controller not in ("anfc", "anc", "pid"):
        raise ValueError(f"--controller must be one of ['anc', 'anfc', 'pid'], got {c.controller!r}")
    lr = DEFAULT_LR[c.controller] if c.lr is None else c.lr
    for name in ("horizon", "lr", "clip", "holdout_horizon", "cmaes_sigma"):
        v = lr if name == "lr" else getattr(c, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number > 0, got {v!r}")
    if not 0 <= c.perturb < 1:
        raise ValueError(f"--perturb must be in [0, 1), got {c.perturb!r}")
    if not 0 < c.cvar_alpha <= 1:
        raise ValueError(f"--cvar-alpha must be in (0, 1], got {c.cvar_alpha!r}")
    if not 0 < c.tighten_factor < 1:
        raise ValueError(f"--tighten-factor must be in (0, 1), got {c.tighten_factor!r}")
    choices = {"init": ("auto", "start", "cascade"), "global_stage": ("none", "cmaes"),
               "optimizer": ("adam", "cmaes"), "tracking": ("rms", "iae"),
               "aggregate": ("mean", "cvar", "worst"), "schedule": ("cosine", "constant"),
               "dtype": ("float64", "float32")}
    for name, allowed in choices.items():
        if getattr(c, name) not in allowed:
            raise ValueError(f"--{name.replace('_', '-').replace('-stage', '')} must be one of {list(allowed)}, "
                             f"got {getattr(c, name)!r}")
    if c.segment < 0 or c.patience < 0 or c.global_generations < 0 or c.tighten_steps < 0:
        raise ValueError("--segment, --patience, --global-generations and --tighten-steps must be >= 0")
    if c.truncate < 0:
        raise ValueError(f"--truncate must be >= 0 s, got {c.truncate!r}")
    if c.init == "cascade" and c.controller == "pid":
        raise ValueError("--init cascade is defined for anfc and anc; use --init start for pid")
    pre = presets.load(c.preset)
    sim = pre.sim.replace(horizon=float(c.horizon))
    if sim.n_steps < 1:
        raise ValueError(f"--horizon must be at least one sample ({pre.sim.h} s), got {c.horizon!r}")
    if c.truncate and c.truncate < pre.sim.h:
        raise ValueError(f"--truncate must be >= one sample h = {pre.sim.h} s, got {c.truncate!r}")
    sp = space_mod.make_space(c.controller, c.params, space_mod.parse_bounds(c.bounds))
    lc = parse_weights(c.weights, LossConfig())
    surfaces = (1.0, 1.0, 1.0, 1.0) if c.controller == "anfc" else (1.0, 0.0, 0.0, 0.0)
    lc = lc.replace(tracking=c.tracking, aggregate=c.aggregate, cvar_alpha=float(c.cvar_alpha), surfaces=surfaces)
    if c.init == "start":
        sp.encode(pre.params(c.controller))  # the start point must lie inside the bounds
    adam = optimize.AdamConfig(steps=c.steps, lr=float(lr), schedule=c.schedule, clip=float(c.clip),
                               patience=c.patience)
    return Setup(c, pre, sp, lc, adam)


def fingerprint(s: Setup) -> dict:
    d = {k: v for k, v in dataclasses.asdict(s.cfg).items() if k not in REPORT_ONLY}
    d["preset"] = json.loads(json.dumps(presets.to_dict(s.preset), default=float))
    d["params"] = s.space.names
    d["lr"] = s.adam.lr
    return d


def _diff(a: dict, b: dict, prefix="") -> Optional[str]:
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            return f"{prefix}{k}"
        if isinstance(a[k], dict) and isinstance(b[k], dict):
            d = _diff(a[k], b[k], f"{prefix}{k}.")
            if d:
                return d
        elif a[k] != b[k]:
            return f"{prefix}{k}"
    return None


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return "<absent>"
        d = d[part]
    return d


# --------------------------------------------------------------------------- pieces

def start_candidates(s: Setup) -> dict:
    """name -> (controller params, gain_form)."""
    pre, ctrl = s.preset, s.cfg.controller
    out = {}
    if s.cfg.init in ("auto", "start"):
        out["start"] = (pre.params(ctrl), pre.sim.gain_form)
    if s.cfg.init in ("auto", "cascade") and ctrl in ("anfc", "anc"):
        out["cascade"] = (cascade.cascade_params(pre, ctrl), "derived")
    return out


def make_objective(s: Setup, base, gain_form: str, plants, refs, spec: FunnelParams,
                   phiinf_start) -> problem.Objective:
    cfg = s.preset.sim.replace(horizon=float(s.cfg.horizon), gain_form=gain_form, record=False, remat=False)
    seg = int(round(s.cfg.truncate / cfg.h)) if s.cfg.truncate else s.cfg.segment
    st = problem.Static(s.space, cfg, s.lc, seg, bool(s.cfg.truncate))
    return problem.Objective(st, base, plants, refs, spec, np.asarray(phiinf_start, float))


def eval_spec(controller: str, params, spec: FunnelParams) -> FunnelParams:
    """Funnels violations are counted against: F1 = spec; F2..F4 = the ANFC's own (tuned) ones."""
    if controller != "anfc":
        return spec
    phi0 = np.asarray(params.phi0, float).copy()
    phiinf = np.asarray(params.phiinf, float).copy()
    a = np.asarray(params.a, float).copy()
    phi0[0], phiinf[0], a[0] = (float(np.asarray(x)[0]) for x in (spec.phi0, spec.phiinf, spec.a))
    return FunnelParams(phi0, phiinf, a)


@functools.lru_cache(maxsize=16)
def _batched_rollout(controller: str, cfg):
    return jax.jit(jax.vmap(_rollout.make_rollout(controller, cfg), in_axes=(None, 0, 0, None, None)))


def evaluate(controller, params, sim_cfg, plants, refs, spec, horizon) -> dict:
    cfg = sim_cfg.replace(horizon=float(horizon), record=False, remat=False)
    f = _batched_rollout(controller, cfg)
    x0 = jnp.zeros((4,))
    res = f(params, plants, refs, spec, x0)
    return problem.summarise(res.metrics, float(horizon))


def to_preset(pre: presets.Preset, controller: str, params, gain_form: str, name: str, desc: str) -> presets.Preset:
    """A complete preset with the tuned controller's parameters (round-tripped through TOML)."""
    def t(x):
        return tuple(float(v) for v in np.asarray(x, float).reshape(-1))

    kw = {}
    if controller == "pid":
        kw["pid"] = PIDParams(*(float(np.asarray(getattr(params, f))) for f in PIDParams._fields))
    else:
        lam = tuple(t(r) for r in np.asarray(params.lam, float))
        old = pre.anfc if controller == "anfc" else pre.anc
        spec = dataclasses.replace(old, k=t(params.k), lam=lam, m=t(params.m), gamma=t(params.gamma),
                                   sigma=t(params.sigma))
        if controller == "anfc":
            spec = dataclasses.replace(spec, phi0=t(params.phi0), phiinf=t(params.phiinf), a=t(params.a))
        kw[controller] = spec
        kw["esn"] = dataclasses.replace(pre.esn, input_gain=float(np.asarray(params.esn.input_gain)),
                                        leak=float(np.asarray(params.esn.leak)))
    kw["sim"] = pre.sim.replace(gain_form=gain_form)
    p = pre.replace(name=name, description=desc, **kw)
    return presets.from_toml(presets.to_toml(p), "<tuned preset>")


# --------------------------------------------------------------------------- checkpoints

def save_checkpoint(path: str, fp: dict, start: dict, state: dict) -> None:
    meta = {"fingerprint": fp, "start": start, "step": state["step"], "best_loss": state["best_loss"],
            "since_best": state["since_best"], "history": state["history"], "elapsed": state["elapsed"],
            "stopped": state["stopped"]}
    arrays = optimize.state_to_arrays(state)
    arrays["meta"] = np.array(json.dumps(meta, default=float))
    io.write_npz(path, **arrays)


def load_checkpoint(path: str):
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"--resume: cannot read checkpoint {path!r}: {exc}") from None
    return arrays, meta


# --------------------------------------------------------------------------- pipeline

def _np_tree(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x), tree)


def _start_phiinf(params, spec) -> np.ndarray:
    p = np.asarray(params.phiinf, float).copy() if hasattr(params, "phiinf") else np.asarray(spec.phiinf, float).copy()
    p[0] = float(np.asarray(spec.phiinf)[0])
    return p


def paper_cases(controller, params, sim_cfg, plant, spec, ramp) -> dict:
    """Records and metrics of the paper's two cases on the nominal plant."""
    cfg = sim_cfg.replace(record=True, remat=False)
    f = _rollout.make_rollout(controller, cfg)
    out = {}
    for case in references.PAPER_CASES:
        res = f(params, plant, references.paper_case(case, ramp=ramp), spec, jnp.zeros((4,)))
        m = problem.summarise(jax.tree_util.tree_map(lambda x: np.asarray(x)[None], res.metrics), cfg.horizon)
        rec = res.record
        out[case] = {"metrics": m, "t": np.asarray(rec.t), "e": np.asarray(rec.e), "F": np.asarray(rec.F),
                     "diverged": bool(res.diverged)}
    return out


def _strip(cases: dict) -> dict:
    return {k: v["metrics"] for k, v in cases.items()}


def tune(c: TuneConfig, out: str, resume: bool = False, overwrite: bool = False,
         stop_after: Optional[int] = None, progress: bool = True, log=print) -> dict:
    """Run (or resume) a tuning job writing into ``out``; returns the history dict."""
    t_wall = time.perf_counter()
    s = validate(c)
    fp = fingerprint(s)
    ck_path = os.path.join(out, CHECKPOINT)
    meta = arrays = None
    if resume:
        if not os.path.exists(ck_path):
            raise ValueError(f"--resume: no checkpoint in --out {out!r} ({CHECKPOINT} not found)")
        arrays, meta = load_checkpoint(ck_path)
        d = _diff(meta["fingerprint"], fp)
        if d:
            raise ValueError(f"--resume: checkpoint {ck_path} was written by a different configuration: "
                             f"{d} = {_get(meta['fingerprint'], d)!r} there, {_get(fp, d)!r} now; "
                             f"resume with the same options or choose another --out")
    elif os.path.exists(ck_path) and not overwrite:
        raise ValueError(f"--out {out!r} already holds a checkpoint; pass --resume to continue it or "
                         f"--overwrite to start again")
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} exists and is not a directory")
    os.makedirs(out, exist_ok=True)

    pre, ctrl = s.preset, c.controller
    plants, refs = problem.training_set(pre, c.batch, c.perturb, c.seed)
    spec = pre.spec
    cands = start_candidates(s)

    # ---- start point (and optional global stage)
    if meta is not None:
        start = meta["start"]
        base, gain_form = cands[start["name"]]
        obj = make_objective(s, base, gain_form, plants, refs, spec, _start_phiinf(base, spec))
        u0 = np.asarray(start["u0"], float)
    else:
        scores, notes, objs, diverging = {}, {}, {}, {}
        for name, (params, gf) in cands.items():
            try:
                u = s.space.encode(params)
            except ValueError as exc:
                if c.init != "auto":
                    raise
                notes[name] = str(exc)
                continue
            o = make_objective(s, params, gf, plants, refs, spec, _start_phiinf(params, spec))
            val, parts = o.value(jnp.asarray(u))
            scores[name] = float(val)
            diverging[name] = float(parts["diverged_runs"]) > 0
            objs[name] = (o, u)
        if not scores:
            raise ValueError(f"no start point lies inside the bounds: {notes}")
        if "cascade" in scores and math.isfinite(scores["cascade"]) and not diverging["cascade"]:
            name = "cascade"  # measured: it generalises where other starts over-fit (docs/tuning.md)
        else:
            name = min(scores, key=lambda k: scores[k] if math.isfinite(scores[k]) else math.inf)
        obj, u0 = objs[name]
        base, gain_form = cands[name]
        start = {"name": name, "gain_form": gain_form, "scores": scores, "diverging": diverging, "notes": notes}
        log(f"start point: {name} (loss {scores[name]:.4g}; candidates {scores})")
        if c.global_stage == "cmaes" and c.global_generations:
            g = optimize.run_cmaes(obj.population_value, u0, s.space.lower(), s.space.upper(), sigma=2.0,
                                   popsize=c.popsize, generations=c.global_generations, seed=c.seed)
            start["global"] = {"best_loss": g["loss"], "history": g["history"],
                               "rollouts": c.global_generations * c.popsize * c.batch}
            log(f"global CMA-ES stage: best loss {g['loss']:.4g}")
            if g["loss"] < scores[name]:
                u0 = g["u"]
        start["u0"] = [float(v) for v in u0]

    # ---- local stage
    def write_history(state, extra=None):
        h = {"config": fp, "start": start, "steps": state["history"], "stopped": state["stopped"],
             "wall_s": state["elapsed"]}
        if extra:
            h.update(extra)
        io.write_json(os.path.join(out, "history.json"), h)
        return h

    def checkpoint(state):
        save_checkpoint(ck_path, fp, start, state)
        write_history(state)

    if meta is not None:
        state = optimize.state_from_arrays(arrays, meta, s.adam)
    else:
        state = optimize.init_state(jnp.asarray(u0), s.adam)
    if c.optimizer == "adam":
        from tqdm import tqdm

        bar = tqdm(total=c.steps, initial=state["step"], disable=not progress, desc=f"tune {ctrl}",
                   dynamic_ncols=True, file=sys.stderr)

        def on_step(rec):
            bar.update(1)
            bar.set_postfix_str(f"loss={rec['loss']:.4g} bar={rec['barrier']:.3g} trk={rec['track']:.3g} "
                                f"eff={rec['effort']:.2g} div={rec['diverged']:.2g} |g|={rec['grad_norm']:.2g}")

        state = optimize.run_adam(obj.value_and_grad, state, s.adam, stop_after=stop_after, on_step=on_step,
                                  checkpoint=checkpoint, checkpoint_every=c.checkpoint_every)
        bar.close()
        rollouts = state["step"] * c.batch
    else:
        if state["step"] < c.steps:
            gens = max(1, c.steps // c.popsize)
            r = optimize.run_cmaes(obj.population_value, np.asarray(state["u"]), s.space.lower(), s.space.upper(),
                                   c.cmaes_sigma, c.popsize, gens, c.seed)
            state["best_u"], state["best_loss"], state["step"] = jnp.asarray(r["u"]), r["loss"], c.steps
            state["history"] = [{"step": h["generation"], "loss": h["best_loss"], "gen_median": h["gen_median"],
                                 "wall_s": h["wall_s"], "rollouts": (h["generation"] + 1) * c.popsize * c.batch}
                                for h in r["history"]]
            state["stopped"] = "cmaes: generations done"
            checkpoint(state)
        rollouts = max(1, c.steps // c.popsize) * c.popsize * c.batch
    if state["step"] < c.steps and not state["stopped"]:
        log(f"stopped after step {state['step']} of {c.steps} (--stop-after); continue with --resume")
        return write_history(state)

    # ---- report
    best_u = jnp.asarray(state["best_u"])
    tuned = _np_tree(s.space.apply(best_u, base))
    desc = (f"tuned by anfc-tune from preset {pre.name!r} ({ctrl}, start {start['name']}, "
            f"gain_form {gain_form}, {state['step']} {c.optimizer} steps, batch {c.batch})")
    tuned_preset = to_preset(pre, ctrl, tuned, gain_form, f"{pre.name}-tuned-{ctrl}", desc)
    presets.save(tuned_preset, os.path.join(out, "tuned.toml"))
    sim_eval = pre.sim
    h_plants, h_refs = problem.holdout_set(pre, c.holdout, c.perturb, c.seed)
    before_params = pre.params(ctrl)
    after_params = tuned_preset.params(ctrl)
    ev = {}
    ev["before"] = evaluate(ctrl, before_params, sim_eval, h_plants, h_refs,
                            eval_spec(ctrl, before_params, spec), c.holdout_horizon)
    ev["after"] = evaluate(ctrl, after_params, tuned_preset.sim, h_plants, h_refs,
                           eval_spec(ctrl, after_params, spec), c.holdout_horizon)
    cases_before = paper_cases(ctrl, before_params, pre.sim, pre.plant, eval_spec(ctrl, before_params, spec), pre.ramp)
    cases_after = paper_cases(ctrl, after_params, tuned_preset.sim, pre.plant,
                              eval_spec(ctrl, after_params, spec), pre.ramp)
    extra = {"tuned": s.space.describe(best_u), "best_train_loss": state["best_loss"],
             "rollouts": rollouts, "holdout": ev,
             "paper_cases": {"before": _strip(cases_before), "after": _strip(cases_after)},
             "tuned_preset": "tuned.toml"}
    log(f"held-out ({c.holdout} runs, {c.holdout_horizon:g} s): violation rate "
        f"{ev['before']['violation_rate']:.4f} -> {ev['after']['violation_rate']:.4f}, max|e1| after transient "
        f"{ev['before']['max_abs_e1_after']} -> {ev['after']['max_abs_e1_after']}, diverged "
        f"{ev['before']['n_diverged']} -> {ev['after']['n_diverged']}")

    baseline = None
    if c.baseline:
        gens = max(1, (state["step"] * c.batch) // (c.popsize * c.batch))
        b = optimize.run_cmaes(obj.population_value, u0, s.space.lower(), s.space.upper(), c.cmaes_sigma,
                               c.popsize, gens, c.seed)
        b_params = _np_tree(s.space.apply(jnp.asarray(b["u"]), base))
        b_preset = to_preset(pre, ctrl, b_params, gain_form, f"{pre.name}-cmaes-{ctrl}", "CMA-ES baseline")
        presets.save(b_preset, os.path.join(out, "baseline_cmaes.toml"))
        baseline = {"optimizer": "cmaes", "generations": gens, "popsize": c.popsize,
                    "rollouts": gens * c.popsize * c.batch, "best_train_loss": b["loss"], "history": b["history"],
                    "holdout": evaluate(ctrl, b_preset.params(ctrl), b_preset.sim, h_plants, h_refs,
                                        eval_spec(ctrl, b_preset.params(ctrl), spec), c.holdout_horizon)}
        extra["baseline"] = baseline
        log(f"CMA-ES baseline at {baseline['rollouts']} rollouts: train loss {b['loss']:.4g} (Adam "
            f"{state['best_loss']:.4g}); held-out violation rate {baseline['holdout']['violation_rate']:.4f}, "
            f"max|e1| {baseline['holdout']['max_abs_e1_after']}")

    if c.tighten:
        extra["tighten"] = tighten(s, tuned_preset, gain_form, plants, refs, h_plants, h_refs, out, log)

    if c.figures:
        from . import report
        report.loss_curve(state["history"], baseline, os.path.join(out, "loss.png"), c.batch)
        report.before_after(cases_before, cases_after, ctrl, os.path.join(out, "before_after.png"),
                            (pre.name, tuned_preset.name))
    extra["total_wall_s"] = time.perf_counter() - t_wall
    return write_history(state, extra)


def tighten(s: Setup, tuned_preset, gain_form, plants, refs, h_plants, h_refs, out, log) -> dict:
    """Shrink φ∞1 (and φ0_1, same factor) while the re-tuned controller keeps the held-out
    violation rate ≤ 1 %; re-tune ``tighten_steps`` Adam steps at each level."""
    c, ctrl = s.cfg, s.cfg.controller
    spec0 = tuned_preset.spec
    params = tuned_preset.params(ctrl)
    levels = []
    best = None
    f = 1.0
    for level in range(40):
        f *= c.tighten_factor
        spec = FunnelParams(np.asarray(spec0.phi0) * np.array([f, 1, 1, 1]),
                            np.asarray(spec0.phiinf) * np.array([f, 1, 1, 1]), np.asarray(spec0.a))
        base = params
        if ctrl == "anfc":
            base = params._replace(phi0=np.r_[float(spec.phi0[0]), np.asarray(params.phi0)[1:]],
                                   phiinf=np.r_[float(spec.phiinf[0]), np.asarray(params.phiinf)[1:]])
        try:
            u = s.space.encode(base)
        except ValueError as exc:
            levels.append({"phiinf1": float(spec.phiinf[0]), "error": str(exc)})
            break
        obj = make_objective(s, base, gain_form, plants, refs, spec, _start_phiinf(base, spec))
        st = optimize.init_state(jnp.asarray(u), dataclasses.replace(s.adam, steps=c.tighten_steps, patience=0))
        st = optimize.run_adam(obj.value_and_grad, st, dataclasses.replace(s.adam, steps=c.tighten_steps, patience=0))
        cand = _np_tree(s.space.apply(jnp.asarray(st["best_u"]), base))
        ev = evaluate(ctrl, cand, tuned_preset.sim, h_plants, h_refs, eval_spec(ctrl, cand, spec), c.holdout_horizon)
        ok = ev["violation_rate"] <= 0.01 and ev["n_diverged"] == 0
        levels.append({"phiinf1": float(spec.phiinf[0]), "violation_rate": ev["violation_rate"],
                       "n_diverged": ev["n_diverged"], "max_abs_e1_after": ev["max_abs_e1_after"], "ok": ok})
        log(f"tighten: phiinf1 = {float(spec.phiinf[0]):.4g}: held-out violation rate {ev['violation_rate']:.4f}"
            f"{'' if ok else ' > 1 %: stop'}")
        if not ok:
            break
        params = cand
        best = (float(spec.phiinf[0]), cand, spec)
    res = {"levels": levels, "paper_phiinf1": 0.028, "start_phiinf1": float(np.asarray(spec0.phiinf)[0])}
    if best is not None:
        phi, cand, spec = best
        tp = to_preset(tuned_preset, ctrl, cand, gain_form, f"{tuned_preset.name}-tight",
                       f"{tuned_preset.description}; tightened to phiinf1 = {phi:.4g}")
        if ctrl != "anfc":  # the spec funnel lives in [anfc]: carry the tightened F1 there
            tp = presets.from_toml(presets.to_toml(tp.replace(anfc=dataclasses.replace(
                tp.anfc, phi0=tuple(float(v) for v in np.r_[spec.phi0[0], np.asarray(tp.anfc.phi0)[1:]]),
                phiinf=tuple(float(v) for v in np.r_[spec.phiinf[0], np.asarray(tp.anfc.phiinf)[1:]])))))
        presets.save(tp, os.path.join(out, "tightened.toml"))
        res["smallest_phiinf1"] = phi
        res["preset"] = "tightened.toml"
    return res
