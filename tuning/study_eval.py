"""Held-out stage of ``anfc study``: every tuned controller on one set of N new cases, run by
the batch engine (chunked, sharded, resumable), then held-out statistics and paired tables.

Case i of the held-out set is reference ``families.generate`` case i (scaled to the servo,
``families.limits_of``) and plant draw ``plant_draws.generate`` case i of the held-out seed (the
training seed + HELDOUT_OFFSET), so no training or validation case reappears; its sensor noise is
run index i (the training and validation streams use disjoint indices, ``data.py``). The chunks live in ``DIR/heldout/`` (``config.json``, ``parts/``,
``runs.csv``), exactly as ``anfc compare`` stores them; ``--resume`` recomputes only the chunks
that are missing.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Sequence

from anfc_jax import __version__
from anfc_jax.config import presets
from anfc_jax.experiments import batch, families, plant_draws
from anfc_jax.sim import controllers

HELDOUT_OFFSET = 1_000_003
HELDOUT_KEYS = ("violation_rate_runs", "violation_share_samples", "max_abs_e1_p50", "max_abs_e1_p95",
                "rms_e1_mean", "tv_u_mean", "diverged")
META_COLUMNS = ("case", "family", "plant_kind")


@dataclasses.dataclass(frozen=True)
class HeldOut:
    n: int
    seed: int  # the held-out seed (never the training seed)
    horizon: float  # s
    transient: float  # s
    ramp: float  # s
    variation_pct: float
    families: tuple = families.FAMILIES
    plants: tuple = plant_draws.PLANT_KINDS


def loop_config(preset, sim):
    """The SimConfig of every closed loop the study runs, training and held-out alike.

    The sensor's structure is already in ``sim.sensor`` (derived from the preset's [sensor]
    table); its numbers travel as a pytree (``make_job`` here, ``study_tune`` via the engine).
    """
    return sim.replace(sensor=preset.sim.sensor)


def sim_configs(base, tuned: dict, ho: HeldOut) -> dict:
    """SimConfig per controller: the base preset's sample time, substeps and divergence rule for
    all; each keeps its tuned gain form and recovery switch (as ``anfc compare`` does)."""
    sim = loop_config(base, base.sim.replace(horizon=float(ho.horizon), transient=float(ho.transient),
                                             record=False))
    return {ctl: sim.replace(gain_form=p.sim.gain_form, recovery=p.sim.recovery) for ctl, p in tuned.items()}


def cases(base, ho: HeldOut, idx):
    """(stacked refs, stacked plants, meta rows) of held-out case indices idx."""
    refs, fams = families.generate(idx, ho.families, ho.seed, ho.horizon, ho.ramp, limits=families.limits_of(base))
    plants, kinds = plant_draws.generate(idx, ho.plants, base.plant, ho.variation_pct, ho.seed, ho.horizon,
                                         n_families=len(ho.families))
    meta = [{"case": int(i), "family": f, "plant_kind": k} for i, f, k in zip(idx, fams, kinds)]
    return refs, plant_draws.stack(plants), meta


def make_job(base, tuned: dict, ho: HeldOut) -> batch.Job:
    """The batch-engine study of the tuned presets (violations against the study's F1)."""
    sims = sim_configs(base, tuned, ho)
    cached = batch.chunk_cache(lambda idx: cases(base, ho, idx))

    def inputs(ctl, idx):
        refs, plants, _ = cached(idx)
        return batch.tile(tuned[ctl].params(ctl), len(idx)), plants, refs

    own = [c for c in tuned if controllers.get(c).own_funnel]
    spec = tuned[own[0]].spec if own else base.spec  # F1 of the base (untouched); ANFC's tuned F2..F4
    sensor = None if base.sim.sensor.ideal else base.sensor_params()  # the same sensor for every controller
    return batch.Job(n_cases=ho.n, controllers=tuple(tuned), cfgs=sims, spec=spec, inputs=inputs,
                       meta=lambda idx: cached(idx)[2], meta_columns=META_COLUMNS, sensor=sensor)


def config_dict(base, tuned: dict, ho: HeldOut, dtype: str) -> dict:
    """Everything the held-out rows depend on (the resume fingerprint of DIR/heldout)."""
    sims = sim_configs(base, tuned, ho)
    return {"version": __version__, "heldout": dataclasses.asdict(ho), "dtype": dtype,
            "sims": {k: dataclasses.asdict(v) for k, v in sims.items()},
            "presets": {k: presets.to_dict(p) for k, p in tuned.items()}}


def run(base, tuned: dict, ho: HeldOut, out: str, dtype: str, chunk, resume: bool, progress: bool, log):
    """Run (or continue) the held-out chunks; return the rows of DIR/heldout/runs.csv."""
    d = os.path.join(out, "heldout")
    ch = batch.prepare(d, "study-heldout", config_dict(base, tuned, ho, dtype), chunk, ho.n, resume)
    return batch.run_job(make_job(base, tuned, ho), d, ch, progress=progress, log=log)


# ------------------------------------------------------------------------------ statistics

def heldout_summary(rows: Sequence[dict], controller: str) -> dict:
    """The held-out statistics of one controller (``HELDOUT_KEYS``), from the one statistics
    module of the experiments (``anfc_jax.experiments.stats``): violation_rate_runs and
    violation_share_samples over all runs, percentiles and means over the non-diverged ones
    (None if none is left), diverged: the count."""
    from anfc_jax.experiments import stats

    s = stats.summarize_rows(rows, [controller]).get(controller, {})
    return {k: s.get(k) for k in HELDOUT_KEYS}
