"""Seeded truth-plant draws for batch comparisons (the controllers keep their nominal model).

Kinds (``PLANT_KINDS``):

- ``nominal``: the base plant;
- ``perturbed``: J_m, J_l, b_m, b_l, k, α, the Coulomb/static friction levels and the shaft
  damping c_s each multiplied by an independent factor uniform in [1 − p, 1 + p]
  (p = ``variation_pct``/100; c_s's factor is drawn after the others, so a plant's other
  factors do not depend on it); r is rescaled with α so that r·α, the shape of the backlash,
  is kept (and r ≤ 2/α holds);
- ``deadzone``: the hard dead-zone backlash T_s = k·dz_α(Δ) instead of the smooth Eq. (2);
- ``disturbance``: a load torque step of ±[1/30, 5/30]·u_max of the base plant (±[1, 5] N·m
  for the paper's 30 N·m) at a time uniform in [0.3, 0.7]·horizon.

Case i draws from ``numpy.random.default_rng([seed, 1, i])`` (independent of chunking).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .names import check_names
from ..config import schema
from ..sim import trees
from ..sim.params import PlantParams

PLANT_KINDS = ("nominal", "perturbed", "deadzone", "disturbance")
PERTURBED_FIELDS = ("J_m", "J_l", "b_m", "b_l", "k", "alpha", "Fc_m", "Fc_l")  # then c_s, drawn last
DIST_RANGE = (1.0, 5.0)  # N·m, |load torque step| for a plant with u_max = DIST_U_MAX
DIST_U_MAX = 30.0  # N·m: the step scales with u_max/DIST_U_MAX (a share of the torque limit)
DIST_TIME = (0.3, 0.7)  # fraction of the horizon


def check_kinds(kinds: Sequence[str]) -> tuple:
    return check_names("plants", "plant draw", kinds, PLANT_KINDS)


def check_variation(pct: float) -> float:
    if not (isinstance(pct, (int, float)) and np.isfinite(pct) and 0 <= pct < 100):
        raise ValueError(f"--plant-variation must be a percentage in [0, 100), got {pct!r}")
    return float(pct)


def kind_of(i: int, kinds: Sequence[str], n_families: int = 1) -> str:
    """Case i -> plant kind, crossed with the family cycle: every (family, kind) pair occurs
    equally often in each block of n_families·len(kinds) cases."""
    return kinds[(i // n_families) % len(kinds)]


def draw(kind: str, rng: np.random.Generator, base: PlantParams, variation_pct: float,
         horizon: float) -> PlantParams:
    if kind == "nominal":
        return base
    if kind == "perturbed":
        p = variation_pct / 100.0
        f = dict(zip(PERTURBED_FIELDS, rng.uniform(1.0 - p, 1.0 + p, len(PERTURBED_FIELDS))))
        kw = {name: getattr(base, name) * f[name] for name in PERTURBED_FIELDS}
        kw["Fs_m"] = base.Fs_m * f["Fc_m"]
        kw["Fs_l"] = base.Fs_l * f["Fc_l"]
        kw["r"] = base.r / f["alpha"]
        kw["c_s"] = base.c_s * rng.uniform(1.0 - p, 1.0 + p)
        return base._replace(**kw)
    if kind == "deadzone":
        return base._replace(deadzone=1.0)
    if kind == "disturbance":
        share = float(base.u_max) / DIST_U_MAX  # 1.0 exactly for 30 N·m: the paper servo's draws
        amp = rng.choice([-1.0, 1.0]) * rng.uniform(DIST_RANGE[0] * share, DIST_RANGE[1] * share)
        return base._replace(dl_step=float(amp), dl_t_step=float(rng.uniform(*DIST_TIME) * horizon))
    raise ValueError(f"unknown plant draw {kind!r}; choose from {list(PLANT_KINDS)}")


def generate(indices, kinds: Sequence[str], base: PlantParams, variation_pct: float, seed: int,
             horizon: float, n_families: int = 1) -> tuple[list, list]:
    """(plants, kind names) for case indices; every plant is validated."""
    kinds = check_kinds(kinds)
    out, names = [], []
    for i in indices:
        i = int(i)
        k = kind_of(i, kinds, n_families)
        p = draw(k, np.random.default_rng([int(seed), 1, i]), base, variation_pct, horizon)
        schema.check_section("plant", p, f"plant draw {i} ({k})")
        out.append(p)
        names.append(k)
    return out, names


def stack(plants: Sequence[PlantParams]) -> PlantParams:
    return trees.stack(plants)
