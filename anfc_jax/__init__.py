"""anfc-jax: differentiable simulation of adaptive neural funnel control for two-inertia servos."""
from . import controllers, ctd, esn, funnel, metrics, plant, presets, references
from .params import (DSCParams, ESNParams, FunnelParams, ModelParams, PIDParams, PlantParams,
                     SimConfig)
from . import rollout  # the module: use anfc_jax.rollout.rollout(...)
from .rollout import Record, Result, batch_rollout, check_initial_errors, make_rollout

__version__ = "0.1.0"
