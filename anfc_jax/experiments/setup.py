"""What the batch jobs of ``compare`` and ``sweep`` set up alike: every controller's preset,
the one ``[sim]`` they share and the one sensor they all see (the ANFC preset's); and the checked
reference file of ``compare``/``anfc-tune --reference-file``."""
from __future__ import annotations

from ..config import presets, schema
from ..sim import controllers, ref_table
from ..sim.rollout import check_initial_errors

CONTROLLERS = controllers.names()


def load_presets(sources, label: str, horizon, transient, where: str):
    """(presets, SimConfigs, horizon) of the three controllers. All share the ANFC preset's
    sample time, substeps, horizon and divergence rule; each keeps its own gain form and
    recovery switch. label names a source in errors ("{ctl}" is replaced)."""
    loaded = {}
    for ctl, src in zip(CONTROLLERS, sources):
        try:
            loaded[ctl] = presets.load(src)
        except ValueError as exc:
            raise ValueError(f"{label.format(ctl=ctl)}: {exc}") from None
    a = loaded["anfc"]
    horizon = float(a.sim.horizon if horizon is None else horizon)
    transient = min(a.sim.transient, horizon / 2) if transient is None else float(transient)
    base = a.sim.replace(horizon=horizon, transient=transient, record=False)
    schema.check_section("sim", base, where)
    sims = {ctl: base.replace(gain_form=loaded[ctl].sim.gain_form, recovery=loaded[ctl].sim.recovery)
            for ctl in CONTROLLERS}
    return loaded, sims, horizon


def shared_sensor(anfc: presets.Preset):
    """The ANFC preset's sensor numbers, used by every controller (None when ideal)."""
    return None if anfc.sim.sensor.ideal else anfc.sensor_params()


def load_for_runs(path: str, where: str, horizons, params=None, sim=None, who: str = "anfc") -> ref_table.TableRef:
    """A reference file for batches of runs (``anfc compare``/``anfc-tune --reference-file``): loaded,
    covering every ``(name, horizon)`` of ``horizons``, and, given a funnel law's ``params`` and
    ``sim``, with x_d(0) inside its funnels for the plant at rest; ValueError naming ``where``."""
    table = ref_table.load(path, where)
    for name, T in horizons:
        ref_table.check_covers(table, float(T), f"{where} {path!r}", name, f"shorten {name.split()[0]} or extend the file")
    if params is not None:
        try:
            check_initial_errors(params, table, sim, where=who)
        except ValueError as exc:
            raise ValueError(f"{where} {path!r}: x_d(0) = {float(table.x[0]):g} rad with the plant at rest: "
                             f"{exc}") from None
    return table
