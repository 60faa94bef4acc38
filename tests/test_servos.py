"""Cases that scale with the servo (reference limits, load steps) and the built-in servos."""
import math
import os
import sys

import pytest

from anfc_jax.config import presets
from anfc_jax.sim.params import ModelParams

SERVOS = ("light", "heavy", "soft")
PAPER_SERVO = ("default", "paper", "realistic")  # the paper's plant and model


# ------------------------------------------------------------------------------ the built-in servos

@pytest.mark.parametrize("name", SERVOS)
def test_servo_presets_have_a_lightly_damped_shaft_in_plant_and_model(name):
    p = presets.get(name)
    for m in (p.plant, p.model):
        zeta = m.c_s / (2.0 * math.sqrt(m.k * m.J_m * m.J_l / (m.J_m + m.J_l)))
        assert 0.018 <= zeta <= 0.022, zeta
    assert all(getattr(p.model, f) == getattr(p.plant, f) for f in ModelParams._fields)  # model = plant


def test_paper_presets_have_no_shaft_damping():
    for name in PAPER_SERVO:
        p = presets.get(name)
        assert p.plant.c_s == 0.0 and p.model.c_s == 0.0, name


@pytest.mark.parametrize("name", SERVOS)
def test_servo_plants_are_integrated_accurately_at_their_substeps(name):
    """RK4 at the preset's substeps against DOP853 over 1 s, driven at the resonance and the
    anti-resonance (friction off: its switching limits every preset alike, docs/servos.md): every
    state within 1e-3 of its peak (heavy or light at 2 substeps miss by 10×)."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
    import servo_accuracy as sa

    p = presets.get(name)
    plant = p.plant._replace(Fc_m=0.0, Fc_l=0.0, Fs_m=0.0, Fs_l=0.0)
    u = sa.torque(plant, p.sim.h, 1000)
    e = sa.errors(sa.rk4(plant, u, p.sim.h, p.sim.substeps), sa.reference(plant, u, p.sim.h))
    assert e["angle_rel"] <= 1e-3 and e["speed_rel"] <= 1e-3, e
