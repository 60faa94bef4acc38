"""The cases a tuning job sees: a fresh training stream, a validation set and a held-out set.

Every case is a (reference, truth-plant draw, sensor-noise path) triple drawn by the shared
generators of ``anfc_jax.experiments`` (the ones ``anfc compare`` uses): reference families
scaled to what the servo's model and torque limit can deliver (``families.limits_of``), plant
draws (nominal, perturbed, dead zone, load step as a share of u_max) of the preset's plant.
Case i of a stream is a pure function of (stream seed, i), so a batch, a resumed run and a
chunked evaluation all see the same cases:

* **training** (seed = the job's seed): step s of the optimiser (an Adam step or a CMA-ES
  generation: every candidate of a generation sees the same cases) uses cases
  s·B .. s·B + B − 1, a fresh minibatch per step; with ``fixed`` every step uses cases 0..B−1;
* **validation** (seed + ``VAL_SEED_OFFSET``): N_val cases over the validation horizon; it
  chooses (start point, early stopping, the returned iterate) and is never trained on;
* **held-out** (seed + ``HOLDOUT_SEED_OFFSET``): only reports.

Sensor noise paths are disjoint between the three: the noise of a run is a pure function of
(the sensor's seed, the run's index), and the indices are training ``TRAIN_NOISE + i``,
validation ``VAL_NOISE + i``, held-out ``i`` (the batch engine's, as ``anfc compare``).

With a reference file (``anfc-tune --reference-file``, ``Stream.table``) every case of the three
sets runs that one reference (``ref_table.batch``); the cases then differ in their plant draws
(the kinds cycle with i) and noise paths, the seeds and offsets as above.

Each case also carries its effort reference: ``tv_ref``, the total variation of the torque the
rigid-body model needs for the reference, Σ_k |u_ff(t_k+1) − u_ff(t_k)| with
u_ff = (J_m + J_l)·ẍ_d + (b_m + b_l)·ẋ_d of the preset's [model], and ``tv_budget``, the run's
effort budget (set by the engine from the effort constraint; ``select.py``).
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.experiments import families, plant_draws
from anfc_jax.experiments.engine import run_sensors
from anfc_jax.sim import controllers, ref_table, references
from anfc_jax.sim.rollout import narrow
from anfc_jax.sim.trees import batch_size, pad_rows

VAL_SEED_OFFSET = 500_009
HOLDOUT_SEED_OFFSET = 100_003
TRAIN_NOISE = 2 ** 31  # sensor-noise run indices of the training stream (up to 2^30 runs)
VAL_NOISE = 2 ** 31 + 2 ** 30  # ... of the validation set; the held-out set uses 0..N−1
MAX_TRAIN_CASES = 2 ** 30


class Cases(NamedTuple):
    """A batch of runs (leading axis B on every leaf): what the objective takes as data."""

    plants: Any  # PlantParams
    refs: Any  # RefParams
    sensors: Any  # SensorParams with per-run noise seeds, or None (ideal sensor)
    tv_ref: Any  # (B,) N·m, the rigid-body reference torque's total variation
    tv_budget: Any  # (B,) N·m, the effort budget of each run (inf: none)

    @property
    def size(self) -> int:
        return int(np.shape(self.tv_ref)[0])

    def with_budget(self, ratio: float, floor: float) -> "Cases":
        """Budgets ratio·tv_ref + floor (ratio = inf: no budget)."""
        b = np.full_like(np.asarray(self.tv_ref, float), np.inf) if not np.isfinite(ratio) else \
            ratio * np.asarray(self.tv_ref, float) + floor
        return self._replace(tv_budget=b)


def limits_of(preset):
    """The servo's reference limits (speed and acceleration within its torque)."""
    return families.limits_of(preset)


def _tv_ref_one(ref, J, b, ts):
    v, a = families.derivatives(ref, ts)
    return jnp.sum(jnp.abs(jnp.diff(J * a + b * v)))


@jax.jit
def _tv_ref_block(refs, J, b, ts):
    return jax.vmap(lambda r: _tv_ref_one(r, J, b, ts))(refs)


def tv_reference(refs, model, h: float, n_steps: int) -> np.ndarray:
    """(B,) total variation (N·m) of the rigid-body torque of each stacked reference on the
    sample grid t_k = k·h, k < n_steps. In blocks of ``families.PEAK_BLOCK`` references (the last
    padded), so one compiled program per grid length serves every batch size."""
    ts = jnp.arange(n_steps) * h
    B, k = batch_size(refs), families.PEAK_BLOCK
    padded = pad_rows(refs, -(-B // k) * k)
    J, b = float(model.J_m + model.J_l), float(model.b_m + model.b_l)
    return np.concatenate([np.asarray(_tv_ref_block(jax.tree_util.tree_map(lambda x: x[i:i + k], padded), J, b, ts))
                           for i in range(0, B, k)])[:B]


@dataclasses.dataclass(frozen=True)
class Stream:
    """A seeded source of cases of one preset's servo (see the module docstring)."""

    preset: Any  # the job's preset: plant draws from its [plant], limits and effort from [model]
    seed: int
    horizon: float  # s
    noise_base: int  # sensor-noise run index of case 0
    families: tuple = families.FAMILIES
    kinds: tuple = plant_draws.PLANT_KINDS
    variation_pct: float = 20.0
    fixed: bool = False  # every step gets the same batch (cases 0..B−1)
    table: Any = dataclasses.field(default=None, compare=False, repr=False)  # ref_table.TableRef: every
    # case runs it instead of the families (None: the families)

    @property
    def n_families(self) -> int:
        return 1 if self.table is not None else len(self.families)

    def cases(self, indices) -> Cases:
        """The cases ``indices`` (host arrays, budgets unset)."""
        idx = [int(i) for i in indices]
        pre = self.preset
        if self.table is not None:
            refs = ref_table.batch(self.table, len(idx), self.horizon)
        else:
            refs, _ = families.generate(idx, self.families, self.seed, self.horizon, pre.ramp, limits=limits_of(pre))
        plants, _ = plant_draws.generate(idx, self.kinds, pre.plant, self.variation_pct, self.seed, self.horizon,
                                         n_families=self.n_families)
        sens = None if pre.sim.sensor.ideal else run_sensors(pre.sensor_params(), self.noise_base + np.asarray(idx))
        n = int(round(self.horizon / pre.sim.h))
        tv = tv_reference(refs, pre.model, pre.sim.h, n)
        return Cases(plant_draws.stack(plants), refs, sens, tv, np.full(len(idx), np.inf))

    def batch(self, step: int, size: int) -> Cases:
        """The minibatch of optimiser step ``step``."""
        first = 0 if self.fixed else int(step) * int(size)
        if first + size > MAX_TRAIN_CASES:
            raise ValueError(f"the training stream has {MAX_TRAIN_CASES} cases; step {step} of batch {size} "
                             f"is past them")
        return self.cases(range(first, first + size))

    def probe(self) -> Cases:
        """One case of every (family, plant kind) pair: the widest static structure of the stream."""
        return self.cases(range(self.n_families * len(self.kinds)))


def structure(cfg, stream: Stream):
    """``cfg`` narrowed to the static structure every case of ``stream`` fits (plant terms, chirp)
    and to the preset's [model] (the DSC law's shaft-damping terms; every start candidate keeps
    that model): fixed once, so every fresh batch reuses one compiled program. A plant's
    structure depends only on its kind and a reference's chirp only on its family, so the
    probe covers them all."""
    p = stream.probe()
    return narrow(cfg, p.plants, p.refs, model=stream.preset.model, switches=controllers.dsc_switches(stream.preset))


def training_stream(preset, seed: int, horizon: float, fixed: bool = False, **kw) -> Stream:
    return Stream(preset, int(seed), float(horizon), TRAIN_NOISE, fixed=fixed, **kw)


def validation_set(preset, seed: int, n: int, horizon: float, **kw) -> Cases:
    return Stream(preset, int(seed) + VAL_SEED_OFFSET, float(horizon), VAL_NOISE, **kw).cases(range(n))


def holdout_stream(preset, seed: int, horizon: float, **kw) -> Stream:
    return Stream(preset, int(seed) + HOLDOUT_SEED_OFFSET, float(horizon), 0, **kw)


def paper_case_set(preset, horizon: Optional[float] = None) -> Cases:
    """The paper's two cases on the nominal plant (for reports)."""
    refs = references.stack([references.paper_case(c, ramp=preset.ramp) for c in references.PAPER_CASES])
    plants = plant_draws.stack([preset.plant] * len(references.PAPER_CASES))
    sens = None if preset.sim.sensor.ideal else run_sensors(preset.sensor_params(), np.arange(2))
    T = float(preset.sim.horizon if horizon is None else horizon)
    tv = tv_reference(refs, preset.model, preset.sim.h, int(round(T / preset.sim.h)))
    return Cases(plants, refs, sens, tv, np.full(2, np.inf))
