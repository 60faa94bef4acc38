"""The one configuration schema: every field of a preset, its kind, its range and its message.

Field lists come from the classes (``SimConfig``, ``PlantParams``, ``PIDParams``,
``ModelParams``, ``ESNSpec``, ``DSCSpec``, ``SensorSpec``); ``RULES`` adds one line per field
(kind, range, unit). Adding a field to a class needs one line in ``RULES`` (a class field with
no rule fails at import); a rule for a field the class does not have is skipped. The tables
of controllers come from the registry (``anfc_jax.sim.controllers``, ``Entry.section``); a
controller without funnels of its own (``own_funnel=False``) has no funnel fields.

API (presets, ``anfc simulate``'s [run], sweeps and compare call these; the field rules and
constructors are also the ones for any other command's options):

    SECTIONS                   {section: {field: Field}}: the tables of a preset file, in order
    TOP                        {key: Field} of the top level (name, description, base)
    field(section, name)       the Field of ``section.name`` (ValueError for an unknown key)
    parse_path("anfc.lam[1][2]") -> ("anfc", "lam", (1, 2))   (a sweep parameter name)
    check(path, value)         one value checked and converted: check("plant.alpha", 0.02) -> 0.02,
                               check("anfc.k", 3) -> (3.0,)*4, check("anfc.k[0]", 3) -> 3.0
    check_section(section, obj, where=None) -> obj   every field of a section object (a
                               PlantParams, a SimConfig, ...) and its cross-field checks; ``where``
                               replaces the section in messages ("plant draw 3 (perturbed)")
    cross_check(section, values, where=None)   r <= 2/alpha, horizon >= h, transient < horizon,
                                               anfc: inner_floor = 0 where adapt_gate = 0
    parse_preset(d, base) -> Preset            a TOML dict over the preset ``base`` (its ``base`` key is
                               resolved by ``presets.from_dict``); unknown keys, wrong kinds and ranges raise
    with_values(preset, {path: value}) -> Preset   paths as in check(), entries of vectors
                               included; validated (a sweep point without a TOML round trip)
    validate(preset) -> preset, to_dict(preset) -> plain dict (TOML and JSON)
    check_keys, check_table, check_names       the shared messages (``fields.py``)
    number, integer, flag, choice, string, vector, matrix   Field constructors for options that
                               are not preset fields: integer(">= 1").check("--steps", v) raises
                               "--steps must be an integer >= 1, got 0"
"""
from __future__ import annotations

import dataclasses
import re
import typing

from ..sim import controllers, sensor
from ..sim.params import GAIN_FORMS, REF_FF, ModelParams, PIDParams, PlantParams, SimConfig
from .fields import (Field, check_keys, check_names, check_table, choice, flag, integer, matrix, number,
                     string, vector)
from .spec import DSCSpec, ESNSpec, Preset, SensorSpec

SPEED_ESTIMATES = sensor.SPEED_ESTIMATES
MAX_STEPS = 1e7  # samples of one run (the recorded trajectory of a longer one would not fit in memory)

RULES: dict = {
    SimConfig: {
        "h": number("> 0", "s", doc="control sample time"),
        "substeps": integer("in [1, 256]", note="unrolled in the compiled step"),
        "ctd_substeps": integer("in [1, 256]"),
        "horizon": number("> 0", "s"),
        "transient": number(">= 0", "s"),
        "gain_form": choice(GAIN_FORMS),
        "recovery": flag(),
        "div_bound": number("> 0", "rad, rad/s"),
        "div_error": number("> 0", "rad"),
        "record": flag(stored=False),
        "remat": flag(stored=False),
        "unroll": integer("in [1, 64]", stored=False),
        "sensor": flag(stored=False, doc="derived from the [sensor] table (Preset.__post_init__)"),
        "plant_structure": flag(stored=False, doc="derived from the plant by rollout (static structure)"),
        "chirp": flag(stored=False, doc="derived from the reference by rollout (static structure)"),
        "ctd_m": flag(stored=False, doc="derived from the controller's CTD exponents by rollout (static structure)"),
        "model_damping": flag(stored=False, doc="derived from the controller's model c_s by rollout (static structure)"),
        "model_backlash": flag(stored=False, doc="derived from the controller's model alpha by rollout (static structure)"),
        "ref_ff": flag(stored=False, doc="derived from the DSC controller's ref_ff by rollout (static structure)"),
        "inner_floor": flag(stored=False, doc="derived from the DSC controller's inner_floor by rollout (static structure)"),
        "brake_ahead": flag(stored=False, doc="derived from the DSC controller's brake_ahead by rollout (static structure)"),
        "adapt_gate": flag(stored=False, doc="derived from the DSC controllers' adapt_gate by rollout (static structure)"),
        "brake": flag(stored=False, doc="derived from the DSC controller's brake by rollout (static structure)"),
        "aw": flag(stored=False, doc="derived from the DSC controllers' aw by rollout (static structure)"),
        "demand": flag(stored=False, doc="set by `anfc compare --demand` (over-limit metrics; static structure)"),
        "ctd_grad": choice(("stable", "exact"), stored=False,
                           doc="the CTDs' derivative: 'stable' (smoothed near δ = 0) or 'exact' (tests, checks)"),
    },
    PlantParams: {
        **{f: number("> 0", u) for f, u in (("J_m", "kg·m²"), ("J_l", "kg·m²"), ("k", "N·m/rad"),
                                            ("u_max", "N·m"), ("omega_s", "rad/s"), ("omega_c", "rad/s"))},
        **{f: number(">= 0", u) for f, u in (("b_m", "N·m·s/rad"), ("b_l", "N·m·s/rad"), ("alpha", "rad"),
                                             ("r", "1/rad"), ("Fc_m", "N·m"), ("Fc_l", "N·m"),
                                             ("Fs_m", "N·m"), ("Fs_l", "N·m"))},
        "c_s": number(">= 0", "N·m·s/rad", doc="shaft damping, on the twist rate θ̇m − θ̇l"),
        "deadzone": number("in [0, 1]", note="0 = smooth backlash, 1 = hard dead zone"),
        **{f"{s}_{f}": number(rng, u) for s in ("dl", "dm") for f, rng, u in (
            ("const", "", "N·m"), ("amp", "", "N·m"), ("freq", ">= 0", "Hz"), ("step", "", "N·m"),
            ("t_step", ">= 0", "s"))},
    },
    ModelParams: {**{f: number("> 0") for f in ("J_m", "J_l", "b_m", "b_l", "k")},
                  "c_s": number(">= 0", "N·m·s/rad", doc="shaft damping of the model"),
                  "alpha": number(">= 0", "rad", note="the backlash half-gap the DSC laws invert; 0 = none, the paper's model"),
                  "r": number("> 0", "1/rad", doc="shape of the model's smooth backlash, as plant.r")},
    PIDParams: {
        "kp": number(">= 0", "N·m/rad"),
        "ki": number(">= 0", "N·m/(rad·s)"),
        "kd": number(">= 0", "N·m·s/rad"),
        "kv": number(">= 0", "N·m·s/rad", doc="velocity feed-forward"),
        "ka": number(">= 0", "N·m·s²/rad", doc="acceleration feed-forward"),
        "tau_d": number(">= 0", "s", note="0 = no derivative filter"),
    },
    ESNSpec: {
        "n": integer("in [1, 1024]", note="reservoir size"),
        "seed": integer("in [0, 4294967295]"),
        "rho": number("in [0, 1)", note="echo-state property"),
        "input_gain": number(),
        "input_scale": vector(4),
        "C": number("> 0", "1/s"),
        "leak": number("> 0"),
    },
    DSCSpec: {
        "k": vector(4, "> 0"),
        "lam": matrix(4, "> 0"),
        "m": vector(4, "in (0, 1)"),
        "phi0": vector(4, ">= 0", funnel=True),
        "phiinf": vector(4, "> 0", funnel=True),
        "a": vector(4, ">= 0", "1/s", funnel=True),
        "gamma": vector(2, ">= 0"),
        "sigma": vector(2, ">= 0"),
        "rec_eps": number("in (0, 1)", funnel=True),
        "rec_tau": number("> 0", "s", funnel=True),
        "aw": number("in [0, 1]", note="saturation compensation: 1 = on, 0 = off (the print)"),
        "adapt_gate": number("in [0, 1]", note="adaptation only inside (1 - rec_eps)·F_i: 1 = on, 0 = off"),
        "brake": number("in [0, 1]", funnel=True,
                        note="share of u_max the braking curve beyond the funnel uses; 0 = off"),
        "brake_gate": number("in [0, 1]", funnel=True,
                             note="no adaptation while the braking curve sets v1: 1 = on, 0 = off; ANFC only, ANC has "
                                  "no braking curve"),
        "adapt_leak": number("in [0, 1]", funnel=True,
                             note="the weights relax with 1/rec_tau where adapt_gate closes: 1 = on, 0 = off; ANC takes "
                                  "this one and leaks where its own gate closes"),
        "brake_ahead": number("in [0, 1]", "s", funnel=True,
                              note="the braking curve's budget is that of the reference at rest where the reference is "
                                   "at rest this far ahead (a trajectory known in advance); 0 = off; ANFC only"),
        "inner_floor": number("in [0, 1]", funnel=True,
                              note="beyond (1 - rec_eps)·F_i of surfaces 2-4 at least the linear law at the nominal "
                                   "gain: 1 = on, 0 = off; ANFC only"),
        "ref_ff": choice(REF_FF, doc="reference feed-forward: ctd = through the CTDs (the print), exact = the "
                                     "reference's own derivatives"),
    },
    SensorSpec: sensor.RULES,  # written once, beside the sensor model (sim/sensor.py)
}
# fields of ``Preset`` itself that a preset file writes inside a section
EXTRA = {"sim": {"ramp": number(">= 0", "s", note="0 = raw references")}}
TOP = {"name": string(), "description": string(), "base": string()}


def _class_fields(cls) -> tuple:
    return cls._fields if hasattr(cls, "_fields") else tuple(f.name for f in dataclasses.fields(cls))


def _build_sections() -> dict:
    hints = typing.get_type_hints(Preset)
    own_funnel = {e.section: e.own_funnel for e in controllers.REGISTRY.values()}
    sections = {}
    for attr in _class_fields(Preset):
        cls = hints[attr]
        if cls not in RULES:
            if attr not in TOP and not any(attr in x for x in EXTRA.values()):
                raise TypeError(f"schema: Preset.{attr} ({cls}) has no rules in anfc_jax/config/schema.py")
            continue
        rules = RULES[cls]
        missing = [f for f in _class_fields(cls) if f not in rules]
        if missing:
            raise TypeError(f"schema: {cls.__name__}.{missing[0]} has no rule; add one line to RULES "
                            "in anfc_jax/config/schema.py")
        keep_funnel = own_funnel.get(attr, True)
        sections[attr] = {f: rules[f] for f in _class_fields(cls)
                          if rules[f].stored and (keep_funnel or not rules[f].funnel)}
        sections[attr].update(EXTRA.get(attr, {}))
    absent = sorted(set(own_funnel) - set(sections))
    if absent:
        raise TypeError(f"schema: controller table(s) {absent} of the registry are not fields of Preset")
    return sections


SECTIONS: dict = _build_sections()
_PATH = re.compile(r"^([A-Za-z_]+)\.([A-Za-z_0-9]+)((?:\[\d+\])*)$")


def field(section: str, name: str) -> Field:
    """The rule of ``section.name``; ValueError naming the allowed keys for an unknown one."""
    if section not in SECTIONS:
        raise ValueError(f"unknown section [{section}]; sections of a preset: {list(SECTIONS)}")
    if name not in SECTIONS[section]:
        check_keys(section, [name], SECTIONS[section])
    return SECTIONS[section][name]


def parse_path(path: str) -> tuple:
    """("section", "field", index) of "section.field" or "section.field[i]" / "[i][j]"."""
    m = _PATH.match(path) if isinstance(path, str) else None
    if not m:
        raise ValueError(f"{path!r} is not a parameter name: write section.field, section.field[i] "
                         f"or section.field[i][j] (sections: {list(SECTIONS)})")
    section, name = m.group(1), m.group(2)
    f = field(section, name)
    index = tuple(int(i) for i in re.findall(r"\[(\d+)\]", m.group(3)))
    shape = f.shape()
    if len(index) > len(shape):
        raise ValueError(f"{path!r}: {section}.{name} is a scalar and takes no index" if not shape else
                         f"{path!r}: {section}.{name} has shape {shape} and takes at most {len(shape)} index(es)")
    for i, n in zip(index, shape):
        if i >= n:
            raise ValueError(f"{path!r}: index {i} out of range for {section}.{name} of shape {shape}")
    return section, name, index


def check(path: str, value):
    """``value`` for the parameter ``path`` in its stored form, or ValueError naming ``path``."""
    section, name, index = parse_path(path)
    f = field(section, name)
    for _ in index:
        f = f.element()
    return f.check(path, value)


def section_values(preset: Preset, section: str) -> dict:
    """{field: value} of a preset's table as the file writes it (extras such as sim.ramp included)."""
    obj = getattr(preset, section)
    return {name: getattr(preset, name) if name in EXTRA.get(section, {}) else getattr(obj, name)
            for name in SECTIONS[section]}


def cross_check(section: str, v: dict, where: str | None = None) -> None:
    """The checks that involve two fields of one table (``v``: its checked values)."""
    w = where or section
    if section in ("plant", "model") and v["alpha"] > 0 and v["r"] > 2.0 / v["alpha"] * (1 + 1e-12):
        raise ValueError(f"{w}.r must be <= 2/alpha = {2.0 / v['alpha']:g} (negative stiffness inside the "
                         f"backlash gap otherwise), got {v['r']!r}")
    if section == "anfc" and v["inner_floor"] > 0 and v["adapt_gate"] == 0:
        raise ValueError(f"{w}.inner_floor must be 0 where {w}.adapt_gate = 0 (without the adaptation gate the "
                         f"floor's large-signal law winds the weights up: docs/derivation.md §4f); set "
                         f"{w}.adapt_gate = 1 or {w}.inner_floor = 0, got inner_floor = {v['inner_floor']!r}")
    if section == "sim":
        n = v["horizon"] / v["h"]
        if not n <= MAX_STEPS:  # also catches an overflow to inf
            raise ValueError(f"{w}.horizon must be at most {MAX_STEPS:g} samples of h = {v['h']:g} s "
                             f"({MAX_STEPS * v['h']:g} s), got {v['horizon']!r}")
        if int(round(n)) < 1:
            raise ValueError(f"{w}.horizon must be at least one sample h={v['h']}, got {v['horizon']!r}")
        if not v["transient"] < v["horizon"]:
            raise ValueError(f"{w}.transient must be in [0, horizon={v['horizon']}), got {v['transient']!r}")


def check_section(section: str, obj, where: str | None = None):
    """``obj`` (the section's class) if every stored field and the cross checks pass."""
    w = where or section
    rules = {n: f for n, f in SECTIONS[section].items() if n not in EXTRA.get(section, {})}
    values = {n: f.check(f"{w}.{n}", getattr(obj, n)) for n, f in rules.items()}
    cross_check(section, values, where)
    return obj


def validate(preset: Preset) -> Preset:
    """``preset`` if every field of every table passes, else the first ValueError."""
    for key in ("name", "description"):
        TOP[key].check(key, getattr(preset, key))
    for section in SECTIONS:
        check_section(section, getattr(preset, section))
        for name, f in EXTRA.get(section, {}).items():
            f.check(f"{section}.{name}", getattr(preset, name))
    return preset


def _replace(obj, kw: dict):
    return obj._replace(**kw) if hasattr(obj, "_replace") and hasattr(obj, "_fields") else \
        dataclasses.replace(obj, **kw)


def parse_preset(d: dict, base: Preset) -> Preset:
    """A validated preset from a TOML dict; missing keys come from ``base``. A ``base`` key of
    ``d`` names the preset the caller resolved into ``base`` (``presets.from_dict`` does that:
    built-in names and preset files), so only its kind is checked here."""
    check_table("preset", d)
    check_keys("preset", d, (*TOP, *SECTIONS))
    if "base" in d:
        TOP["base"].check("base", d["base"])
    kw = {key: TOP[key].check(key, d[key]) for key in ("name", "description") if key in d}
    for section, rules in SECTIONS.items():
        if section not in d:
            continue
        table = check_table(section, d[section])
        check_keys(section, table, rules)
        attrs = {}
        for name, v in table.items():
            value = rules[name].check(f"{section}.{name}", v)
            (kw if name in EXTRA.get(section, {}) else attrs)[name] = value
        kw[section] = _replace(getattr(base, section), attrs)
    return validate(_share_funnel(base.replace(**kw)))


def _share_funnel(p: Preset) -> Preset:
    """Tables without funnels of their own carry the funnel fields of the first one that has them
    (ANC those of ANFC, as ``controllers.dsc_params`` uses them), so a file round-trips exactly."""
    owners = [e.section for e in controllers.REGISTRY.values() if e.own_funnel]
    if not owners:
        return p
    rules = RULES[type(getattr(p, owners[0]))]
    funnel = {n: getattr(getattr(p, owners[0]), n) for n, f in rules.items() if f.funnel}
    kw = {e.section: _replace(getattr(p, e.section), funnel) for e in controllers.REGISTRY.values()
          if not e.own_funnel and type(getattr(p, e.section)) is type(getattr(p, owners[0]))}
    return p.replace(**kw)


def _set_entry(cur, index: tuple, value):
    if not index:
        return value
    entries = list(cur)
    entries[index[0]] = _set_entry(entries[index[0]], index[1:], value)
    return tuple(entries)


def with_values(preset: Preset, values: dict) -> Preset:
    """``preset`` with each parameter path set ({"plant.alpha": 0.02, "anfc.k[0]": 30.0,
    "anfc.lam[1][2]": 900.0, "anc.k": 5.0}), validated (a sweep point, a tuned set)."""
    tables = {}
    for path, v in values.items():
        section, name, index = parse_path(path)
        table = tables.setdefault(section, {})
        cur = table.get(name, section_values(preset, section)[name])
        table[name] = _set_entry(cur, index, check(path, v))
    kw = {}
    for section, table in tables.items():
        extra = {n: table.pop(n) for n in list(table) if n in EXTRA.get(section, {})}
        kw.update(extra)
        kw[section] = _replace(getattr(preset, section), table)
    return validate(_share_funnel(preset.replace(**kw)))


def to_dict(preset: Preset) -> dict:
    """The preset as plain Python (floats, ints, lists): what TOML and JSON write."""
    d = {"name": preset.name, "description": preset.description}
    for section, rules in SECTIONS.items():
        d[section] = {n: rules[n].plain(v) for n, v in section_values(preset, section).items()}
    return d


__all__ = ["EXTRA", "Field", "RULES", "SECTIONS", "SPEED_ESTIMATES", "TOP", "check", "check_keys", "check_names",
           "check_section", "check_table", "choice", "cross_check", "field", "flag", "integer", "matrix", "number",
           "parse_path", "parse_preset", "section_values", "string", "to_dict", "validate", "vector", "with_values"]
