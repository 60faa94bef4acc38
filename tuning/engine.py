"""The one tuning engine behind ``anfc-tune`` and ``anfc study``.

Stages, each on the preset's own servo (cases scaled to it, ``data.py``):

    prepare  : the validation set; the preset as given scored on it (it sets the effort budget,
               ``select.effort_budget``); every start candidate scored on it: the preset as
               given and the model-based starts (``starts.model_starts``: PID with rigid-body
               feed-forward, the DSC bandwidth cascade, at a few bandwidth scales); the best
               by the selection order (``select.key``) is the start
    global   : CMA-ES over the log box (σ = 2) on fresh minibatches when the start diverges or
               saturates on the validation set (``auto``), always (``cmaes``) or never (``none``);
               its validated points compete with the start
    local    : Adam on fresh minibatches (``adam``), CMA-ES (``cmaes``) or both from the same
               start with half the steps each (``both``), validated every few steps, early
               stopping on validation
    result   : the best validated point (start included): never worse than the start, and so
               never worse than the preset as given, on the validation set

Every validated point is kept in ``validations`` (where, summary, constraint verdict); the
returned one says which constraints were active. The engine's ``state`` (start record, Adam
state, validations, best, CMA-ES results) is what a checkpoint stores: a resumed job repeats
exactly the same cases and validations, so it ends bit-identical to an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Any, Callable, Optional

import jax.numpy as jnp
import numpy as np

from anfc_jax.sim import controllers
from anfc_jax.sim.rollout import narrow

from . import data, optimize, problem, select, starts
from .loss import LossConfig
from .space import ParamSpace

OPTIMIZERS = ("adam", "cmaes", "both")
GLOBAL_MODES = ("auto", "none", "cmaes")
INITS = ("auto", "start", "model")
GLOBAL_STEP = 10_000_000  # training minibatches of the global stage start at this step (disjoint from Adam's)
CMAES_STEP = 20_000_000  # ... of a local CMA-ES stage
FLOOR_SHARE = 0.02  # per-run effort budget floor: this share of u_max per second of horizon
GLOBAL_SIGMA = 2.0  # log-units


@dataclasses.dataclass(frozen=True)
class Settings:
    """What one tuning job does (``anfc-tune``'s options or one controller of a study)."""

    controller: str
    space: ParamSpace
    lc: LossConfig
    constraints: select.Constraints
    adam: optimize.AdamConfig  # steps = Adam steps of the local stage
    optimizer: str = "adam"
    cmaes_generations: int = 10  # local CMA-ES generations ("cmaes", "both")
    popsize: int = 16
    cmaes_sigma: float = 0.5
    global_stage: str = "auto"
    global_generations: int = 20
    init: str = "auto"
    batch: int = 16
    horizon: float = 6.0  # s, training
    val_n: int = 64
    val_horizon: float = 20.0  # s
    seed: int = 0
    fixed: bool = False  # the same training minibatch at every step
    families: tuple = data.families.FAMILIES
    kinds: tuple = data.plant_draws.PLANT_KINDS
    variation_pct: float = 20.0
    segment: int = 0
    truncate: bool = False
    table: Any = dataclasses.field(default=None, compare=False, repr=False)  # --reference-file (ref_table.TableRef)

    @property
    def own_funnel(self) -> bool:
        return controllers.get(self.controller).own_funnel


@dataclasses.dataclass(frozen=True)
class Start:
    """The chosen start point with its objectives (training and validation horizon)."""

    name: str
    base: Any  # controller params (entries not tuned keep these values)
    gain_form: str
    u0: np.ndarray
    train: problem.Objective
    val: problem.Objective


class Engine:
    """One tuning job on one preset; see the module docstring."""

    def __init__(self, preset, s: Settings, log: Callable = print, progress: bool = True):
        self.preset, self.s, self.log, self.progress = preset, s, log, progress
        kw = dict(families=s.families, kinds=s.kinds, variation_pct=s.variation_pct, table=s.table)
        self.stream = data.training_stream(preset, s.seed, s.horizon, fixed=s.fixed, **kw)
        self.val_cases = data.validation_set(preset, s.seed, s.val_n, s.val_horizon, **kw)
        sim = preset.sim.replace(record=False, remat=False)
        self.cfg_train = data.structure(sim.replace(horizon=float(s.horizon)), self.stream)
        self.cfg_val = narrow(sim.replace(horizon=float(s.val_horizon)), self.val_cases.plants, self.val_cases.refs,
                              model=preset.model, switches=controllers.dsc_switches(preset))
        self.val_cost = s.val_n * s.val_horizon / s.horizon  # one validation, in training-horizon rollouts
        self.state: dict = {"validations": [], "best": None, "rollouts": {}}
        self._budget = (math.inf, 0.0)  # (ratio, floor per second) of the per-run effort budgets

    # --------------------------------------------------------------------- objectives and cases
    def objective(self, base, gain_form: str, validation: bool, space: Optional[ParamSpace] = None):
        cfg = (self.cfg_val if validation else self.cfg_train).replace(gain_form=gain_form)
        return problem.make_objective(space or self.s.space, cfg, self.s.lc, base, self.preset.spec,
                                      self.s.segment, self.s.truncate)

    def _with_budget(self, cases: data.Cases, horizon: float) -> data.Cases:
        ratio, floor = self._budget
        return cases.with_budget(ratio, floor * horizon)

    def train_batch(self, step: int) -> data.Cases:
        return self._with_budget(self.stream.batch(step, self.s.batch), self.s.horizon)

    def _spend(self, what: str, rollouts: float) -> None:
        r = self.state["rollouts"]
        r[what] = r.get(what, 0.0) + float(rollouts)

    def spent(self) -> float:
        """Forward-equivalent training-horizon rollouts spent so far (Adam steps at ρ = 1; the
        study re-charges them at its measured ρ)."""
        return float(sum(self.state["rollouts"].values()))

    # --------------------------------------------------------------------- validation
    def validate(self, obj: problem.Objective, u, where: str, keep: bool = True) -> dict:
        """Score u on the validation set; keep the record and the best one."""
        loss, runs = obj.evaluate(jnp.asarray(u), self._with_budget(self.val_cases, self.s.val_horizon))
        summ = select.summarize(loss, runs, self.s.own_funnel)
        verdict = select.assess(summ, self.s.constraints, self.state["start"]["effort_budget"]) \
            if "start" in self.state else select.assess(summ, self.s.constraints, math.inf)
        rec = {"where": where, "u": [float(v) for v in np.asarray(u)], "summary": summ,
               "verdict": {k: verdict[k] for k in ("feasible", "violated", "active", "excess")},
               "key": list(select.key(summ, verdict))}
        self._spend("validation", self.val_cost)
        if keep:
            self.state["validations"].append({k: v for k, v in rec.items() if k != "u"})
            if select.better(rec, self.state["best"]):
                self.state["best"] = rec
                return rec | {"improved": True}
        return rec | {"improved": False}

    # --------------------------------------------------------------------- prepare: the start
    def candidates(self) -> list:
        """[(name, params, gain_form)] of the start candidates (``Settings.init``)."""
        pre, ctl = self.preset, self.s.controller
        out = []
        if self.s.init in ("auto", "start"):
            out.append(("preset", pre.params(ctl), pre.sim.gain_form))
        if self.s.init in ("auto", "model"):
            out += [(name, p, gf) for name, p, gf, _ in starts.model_starts(pre, ctl)]
        return out

    def prepare(self) -> Start:
        """Effort budget from the preset as given; every candidate validated; the best is the start."""
        pre, ctl, s = self.preset, self.s.controller, self.s
        given = pre.params(ctl)
        try:
            u_given, space_given = s.space.encode(given), s.space
        except ValueError:  # outside the bounds: scored with nothing tuned
            u_given, space_given = np.zeros(0), dataclasses.replace(s.space, entries=())
        obj_given = self.objective(given, pre.sim.gain_form, True, space_given)
        loss, runs = obj_given.evaluate(jnp.asarray(u_given), self.val_cases)  # no budget yet
        self._spend("validation", self.val_cost)
        summ0 = select.summarize(loss, runs, s.own_funnel)
        budget, basis = select.effort_budget(summ0, s.constraints)
        self._set_budget(budget)
        self.state["start"] = {"effort_budget": budget, "effort_basis": basis}
        given_rec = self.validate(obj_given, u_given, "given", keep=False)
        records, found, notes = {}, {}, {}
        for name, params, gf in self.candidates():
            if name == "preset" and space_given is s.space:  # the same objective, point and cases:
                records[name] = given_rec | {"where": "start:preset"}  # its record, not a second run
                found[name] = (params, gf, u_given)
                continue
            try:
                u = s.space.encode(params)
            except ValueError as exc:
                notes[name] = str(exc)
                continue
            obj = self.objective(params, gf, True)
            rec = self.validate(obj, u, f"start:{name}", keep=False)
            records[name] = rec
            found[name] = (params, gf, u)
        if not found:
            raise ValueError(f"{ctl}: no start candidate lies inside the bounds: {notes}")
        name = min(found, key=lambda n: tuple(records[n]["key"]))
        params, gf, u = found[name]
        self.state["validations"].append({k: v for k, v in records[name].items() if k not in ("u", "improved")})
        self.state["best"] = {k: v for k, v in records[name].items() if k != "improved"}
        self.state["start"].update({
            "name": name, "gain_form": gf, "u0": [float(v) for v in u], "notes": notes,
            "given": {k: given_rec[k] for k in ("summary", "verdict", "key")},
            "candidates": {n: {k: r[k] for k in ("summary", "verdict", "key")} for n, r in records.items()},
            "ratio_floor": list(self._budget)})
        v = records[name]["verdict"]
        self.log(f"start point: {name} (validation loss {records[name]['summary']['loss']:.4g}"
                 f"{'' if v['feasible'] else '; violates ' + ', '.join(v['violated'])}); "
                 f"effort budget {budget:.4g} N·m ({basis})")
        return self.start_from_record()

    def _set_budget(self, budget: float) -> None:
        tv_ref = float(np.mean(self.val_cases.tv_ref))
        u_max = float(self.preset.plant.u_max)
        floor = FLOOR_SHARE * u_max  # per second
        if not (math.isfinite(budget) and tv_ref > 0):
            self._budget = (math.inf, 0.0)
            return
        per_run = max(budget - floor * self.s.val_horizon, 0.5 * budget)
        self._budget = (per_run / tv_ref, floor)

    def start_from_record(self) -> Start:
        """The Start of ``state['start']`` (also after a resume)."""
        st = self.state["start"]
        self._budget = tuple(st["ratio_floor"])
        params, gf = {n: (p, g) for n, p, g in self.candidates()}[st["name"]]
        return Start(st["name"], params, gf, np.asarray(st["u0"], float), self.objective(params, gf, False),
                     self.objective(params, gf, True))

    # --------------------------------------------------------------------- global stage
    def needs_global(self) -> bool:
        mode = self.s.global_stage
        if mode == "none" or not self.s.global_generations:
            return False
        if mode == "cmaes":
            return True
        v = self.state["best"]["verdict"]
        return bool({"diverged", "saturation"} & set(v["violated"]))

    def global_stage(self, start: Start) -> Start:
        """CMA-ES (σ = 2 log-units) over the box from the start; a better validated point
        replaces u0."""
        if "global" in self.state["start"] or not self.needs_global():
            return dataclasses.replace(start, u0=np.asarray(self.state["start"]["u0"], float))
        s, sp = self.s, self.s.space
        before = self.state["best"]
        self.log(f"global CMA-ES stage ({s.global_generations} generations of {s.popsize}): the start "
                 f"violates {', '.join(before['verdict']['violated'])}")
        res = self._cmaes(start, start.u0, GLOBAL_SIGMA, s.global_generations, GLOBAL_STEP, "global")
        best = self.state["best"]
        moved = best is not before and best["where"].startswith("global")
        u0 = np.asarray(best["u"], float) if moved else start.u0
        self.state["start"]["u0"] = [float(v) for v in u0]
        self.state["start"]["global"] = {"generations": s.global_generations, "popsize": s.popsize,
                                         "improved": moved, "history": res["history"]}
        return dataclasses.replace(start, u0=u0)

    def _cmaes(self, start: Start, u0, sigma: float, generations: int, first_step: int, prefix: str) -> dict:
        from tqdm import tqdm

        s = self.s
        bar = tqdm(total=generations, desc=f"{s.controller} {prefix} cma-es", unit="gen",
                   disable=not self.progress, file=sys.stderr, dynamic_ncols=True)

        def pop(U, g):
            self._spend(prefix, U.shape[0] * s.batch)
            return start.train.population_value(U, self.train_batch(first_step + g))

        def on_gen(rec):
            bar.update(1)
            bar.set_postfix_str(f"best={rec['gen_best']:.4g}")

        res = optimize.run_cmaes(pop, np.asarray(u0), s.space.lower(), s.space.upper(), sigma, s.popsize,
                                 generations, s.seed, validate=lambda w, u: self.validate(start.val, u, w),
                                 val_every=s.adam.val_every, on_gen=on_gen, prefix=prefix)
        bar.close()
        return res

    # --------------------------------------------------------------------- local stage
    def adam_config(self) -> optimize.AdamConfig:
        return self.s.adam

    def adam(self, start: Start, adam_state: Optional[dict], stop_after=None, checkpoint=None,
             checkpoint_every: int = 10) -> dict:
        from tqdm import tqdm

        c = self.adam_config()
        st = adam_state or optimize.init_state(jnp.asarray(start.u0), c)
        bar = tqdm(total=c.steps, initial=st["step"], disable=not self.progress, desc=f"tune {self.s.controller}",
                   dynamic_ncols=True, file=sys.stderr)

        def vg(u, step):
            self._spend("adam", self.s.batch)
            return start.train.value_and_grad(u, self.train_batch(step))

        def on_step(rec):
            bar.update(1)
            b = self.state["best"]["summary"]
            bar.set_postfix_str(f"loss={rec['loss']:.4g} |g|={rec['grad_norm']:.2g} "
                                f"val={b['loss']:.4g}")

        st = optimize.run_adam(vg, st, c, validate=lambda w, u: self._adam_verdict(start, u, w),
                               stop_after=stop_after, on_step=on_step, checkpoint=checkpoint,
                               checkpoint_every=checkpoint_every)
        bar.close()
        return st

    BACKOFF = ("diverged", "saturation", "effort")  # constraints whose breach sends Adam back

    def _adam_verdict(self, start: Start, u, where: str) -> dict:
        """Validate an Adam iterate; back off to the best point when the iterate breaks one of
        ``BACKOFF`` that the best point meets (it crossed into divergence, saturation or chatter)."""
        rec = self.validate(start.val, u, where)
        best = self.state["best"]
        broken = set(rec["verdict"]["violated"]) & set(self.BACKOFF)
        back = bool(broken - set(best["verdict"]["violated"])) and not rec["improved"]
        return {"improved": rec["improved"], "backoff": best["u"] if back else None}

    def local_cmaes(self, start: Start) -> dict:
        if "cmaes" not in self.state:
            r = self._cmaes(start, start.u0, self.s.cmaes_sigma, self.s.cmaes_generations, CMAES_STEP, "cmaes")
            self.state["cmaes"] = {"generations": self.s.cmaes_generations, "popsize": self.s.popsize,
                                   "history": r["history"]}
        return self.state["cmaes"]

    # --------------------------------------------------------------------- result
    def result(self) -> dict:
        """The selected point: its record and a one-line account of the selection."""
        best = self.state["best"]
        st = self.state["start"]
        v = best["verdict"]
        unchanged = best["where"] == f"start:{st['name']}"
        beat_given = tuple(best["key"]) < tuple(st["given"]["key"])
        if st["name"] == "preset" and unchanged:
            line = "no validated point beat the preset as given: it is returned unchanged"
        elif unchanged:
            line = f"no validated iterate beat the start ({st['name']}): the start is returned"
        else:
            line = f"selected {best['where']}"
        line += (f"; validation loss {best['summary']['loss']:.4g} (preset as given "
                 f"{st['given']['summary']['loss']:.4g})")
        line += "; constraints met" if v["feasible"] else f"; still violates {', '.join(v['violated'])}"
        if v["active"]:
            line += f" (active: {', '.join(v['active'])})"
        if not beat_given and not (st["name"] == "preset" and unchanged):
            line += "; not better than the preset as given, which is returned instead"
        is_given = st["name"] == "preset" and unchanged
        return {"where": best["where"], "u": best["u"], "summary": best["summary"], "verdict": v,
                "key": best["key"], "line": line, "is_given": is_given, "beats_given": beat_given}


def start_params(start: Start, u) -> Any:
    """Controller params of u around the start."""
    return start.train.params(u)
