"""The frozen configuration objects a preset is made of (the schema in ``schema.py`` checks them).

``Preset`` holds everything a run needs: the static config, the truth plant, each registered
controller's table, the reservoir, the nominal model, the sensor and the reference ramp-in.
The sections of the simulator's own classes (``SimConfig``, ``PlantParams``, ``PIDParams``,
``ModelParams``) are used as they are; the ones below exist only in the configuration layer.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..sim import sensor as sensor_mod
from ..sim import controllers
from ..sim.params import FunnelParams, ModelParams, PIDParams, PlantParams, SimConfig


@dataclasses.dataclass(frozen=True)
class ESNSpec:
    """How the reservoir is drawn (``esn.make_esn``) and scaled."""

    n: int = 6  # reservoir neurons
    seed: int = 0  # draw of W and W_in
    rho: float = 0.9  # spectral radius of W, in [0, 1)
    input_gain: float = 1.0  # multiplies W_in
    input_scale: tuple = (0.1, 0.1, 10.0, 0.1)  # scales (x1, x2, x3 - x1, x4) before W_in
    C: float = 50.0  # 1/s, time-scale
    leak: float = 1.0  # leak rate a


@dataclasses.dataclass(frozen=True)
class DSCSpec:
    """The table of a DSC controller (ANFC, ANC); vectors are per stage i = 1..4."""

    k: tuple  # gains k_i
    lam: tuple  # 4 rows of CTD (λ1, λ2, λ3, λ4), row i = stage i
    m: tuple = (0.5, 0.5, 0.5, 0.5)  # CTD exponents in (0, 1)
    phi0: tuple = (0.12,) * 4  # funnel φ0_i (units of e_i)
    phiinf: tuple = (0.028,) * 4  # funnel φ∞_i (units of e_i)
    a: tuple = (1.5,) * 4  # 1/s, funnel decay a_i
    gamma: tuple = (100.0, 100.0)  # adaptation gains Γ1, Γ2
    sigma: tuple = (0.01, 0.01)  # σ-modification σ1, σ2
    rec_eps: float = 0.1  # funnel recovery margin ε
    rec_tau: float = 0.2  # s, funnel recovery relaxation time τ
    aw: float = 1.0  # saturation compensation (docs/derivation.md §4b): 1 = on, 0 = off (the print)
    adapt_gate: float = 0.0  # adaptation only inside (1 − ε)·F_i (derivation §4d): 1 = on, 0 = off (the print)
    brake: float = 0.0  # share of u_max/(J_m + J_l) of the braking curve beyond the funnel (§4f); 0 = off (the print)
    brake_gate: float = 0.0  # no adaptation while the braking curve sets v1 (derivation §4f): 1 = on, 0 = off; ANFC only (ANC has no braking curve)
    adapt_leak: float = 0.0  # Ŵ_j relaxes with 1/rec_tau where the adaptation gate closes (derivation §4f): 1 = on; ANC takes ANFC's (funnel field) and leaks where its own gate closes
    brake_ahead: float = 0.0  # s: where the reference is at rest this far ahead, the braking curve's budget is the rest budget (derivation §4f); 0 = off (the print); ANFC only
    inner_floor: float = 0.0  # beyond (1 − ε)·F_i, i = 2..4, at least the linear law at the nominal gain (derivation §4f): 1 = on, 0 = off (the print); ANFC only
    ref_ff: str = "ctd"  # reference feed-forward (docs/derivation.md §4e): "ctd" (the print) or "exact"


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """What the controllers measure (issue 9): the defaults are the ideal sensor."""

    encoder_counts_load: int = 0  # counts per revolution of the load encoder (0 = exact angle)
    encoder_counts_motor: int = 0  # counts per revolution of the motor encoder (0 = exact angle)
    noise_load: float = 0.0  # rad, standard deviation of additive noise on the load angle
    noise_motor: float = 0.0  # rad, standard deviation of additive noise on the motor angle
    speed: str = "exact"  # speed estimate: exact | difference | filter | observer
    speed_tau: float = 0.001  # s, time constant of the "filter" speed estimate
    observer_bw: float = 300.0  # rad/s, bandwidth of the "observer" speed estimate
    delay: int = 0  # samples of computation delay
    seed: int = 0  # noise seed (per run, folded with the batch index)


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    description: str
    sim: SimConfig
    plant: PlantParams
    anfc: DSCSpec
    anc: DSCSpec
    pid: PIDParams
    esn: ESNSpec
    model: ModelParams
    ramp: float = 1.0  # s, reference ramp-in (0 = raw references); written in [sim]
    sensor: SensorSpec = SensorSpec()

    def __post_init__(self):
        # the static part of the sensor (quantisers on/off, speed estimate, delay) is structure of
        # the compiled loop: it lives in sim.sensor, always derived from the [sensor] table
        scfg = sensor_mod.from_spec(self.sensor)[0]
        if getattr(self.sim, "sensor", None) != scfg:
            object.__setattr__(self, "sim", self.sim.replace(sensor=scfg))

    def sensor_params(self):
        """The numbers of the sensor (``sim.sensor.SensorParams``; per-run seeds are set by batches)."""
        return sensor_mod.from_spec(self.sensor)[1]

    def params(self, controller: str):
        """The parameter pytree of a registered controller."""
        return controllers.get(controller).from_preset(self)

    @property
    def spec(self) -> FunnelParams:
        """The tracking specification funnel (ANFC's), used for violations of every controller."""
        return FunnelParams(np.array(self.anfc.phi0, float), np.array(self.anfc.phiinf, float),
                            np.array(self.anfc.a, float))

    def replace(self, **kw) -> "Preset":
        return dataclasses.replace(self, **kw)

    def validate(self) -> "Preset":
        """This preset if every field passes the schema, else ValueError naming the field.

        Transitional: call ``schema.validate(preset)``. This method is the one import from
        ``spec`` back up to ``schema`` (at call time only) and stays until ``tuning/study.py``
        no longer calls it; ``tests/test_imports.py`` allows exactly this edge."""
        from . import schema

        schema.validate(self)
        return self
