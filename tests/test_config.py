"""The one configuration schema: every field checked with one message, TOML out and back in.

Bad values of every kind in every table must give one ValueError naming the field and the
value; every built-in preset (and presets with awkward strings and random valid values) must
round-trip through the TOML writer to an equal preset.
"""
import dataclasses
import os
import tomllib

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings

from anfc_jax.config import presets, run, schema
from anfc_jax.config.fields import check_names
from anfc_jax.config.spec import Preset, SensorSpec
from anfc_jax.sim import controllers, references
from anfc_jax.sim.params import PIDParams

# ------------------------------------------------------------------------- hand-written messages


@pytest.mark.parametrize("d,message", [
    ({"plant": {"J_l": -0.2}}, "plant.J_l must be > 0, got -0.2"),
    ({"plant": {"J_m": 0}}, "plant.J_m must be > 0, got 0"),
    ({"plant": {"b_m": float("nan")}}, "plant.b_m must be finite, got nan"),
    ({"plant": {"k": "stiff"}}, "plant.k must be a number > 0, got 'stiff'"),
    ({"plant": {"k": {"value": 1000.0}}}, "plant.k must be a number > 0, got {'value': 1000.0}"),
    ({"plant": {"deadzone": 1.5}}, "plant.deadzone must be in [0, 1] (0 = smooth backlash, 1 = hard dead zone), "
                                   "got 1.5"),
    ({"plant": {"alpha": 0.01, "r": 250.0}}, "plant.r must be <= 2/alpha = 200 (negative stiffness inside "
                                             "the backlash gap otherwise), got 250.0"),
    ({"sim": {"substeps": 1.5}}, "sim.substeps must be an integer in [1, 256] (unrolled in the compiled step), got 1.5"),
    ({"sim": {"substeps": 1000000}}, "sim.substeps must be an integer in [1, 256] (unrolled in the compiled step), got 1000000"),
    ({"sim": {"horizon": 1e308}}, "sim.horizon must be at most 1e+07 samples"),
    ({"sim": {"recovery": 1}}, "sim.recovery must be true or false, got 1"),
    ({"sim": {"gain_form": "fast"}}, "sim.gain_form must be one of ['paper', 'derived'], got 'fast'"),
    ({"sim": {"horizon": 5.0, "transient": 5.0}}, "sim.transient must be in [0, horizon=5.0), got 5.0"),
    ({"model": {"alpha": 0.02, "r": 150.0}}, "model.r must be <= 2/alpha = 100 (negative stiffness inside "
                                             "the backlash gap otherwise), got 150.0"),
    ({"model": {"r": 0.0}}, "model.r must be > 0, got 0.0"),
    ({"anfc": {"adapt_gate": 0.0}}, "anfc.inner_floor must be 0 where anfc.adapt_gate = 0 (without the adaptation "
                                   "gate the floor's large-signal law winds the weights up"),
    ({"sim": {"horizon": 4e-4}}, "sim.horizon must be at least one sample h=0.001, got 0.0004"),
    ({"sim": {"ramp": -1.0}}, "sim.ramp must be >= 0 (0 = raw references), got -1.0"),
    ({"anfc": {"k": []}}, "anfc.k must be a number or a list of 4 numbers, got []"),
    ({"anfc": {"k": [1.0, float("inf"), 1.0, 1.0]}}, "anfc.k[1] must be finite, got inf"),
    ({"anfc": {"m": 1.5}}, "anfc.m must be in (0, 1), got 1.5"),
    ({"anc": {"m": [0.5, 0.5, 0.0, 0.5]}}, "anc.m[2] must be in (0, 1), got 0.0"),
    ({"anfc": {"lam": [[1.0] * 4] * 3}}, "anfc.lam must be a number, a list of 4 numbers (every row) or 4 rows "
                                          "of 4 numbers, got [[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0], "
                                          "[1.0, 1.0, 1.0, 1.0]]"),
    ({"anfc": {"lam": [[1.0] * 4] * 3 + [[1.0, 1.0, -2.0, 1.0]]}}, "anfc.lam[3][2] must be > 0, got -2.0"),
    ({"esn": {"rho": 1.2}}, "esn.rho must be in [0, 1) (echo-state property), got 1.2"),
    ({"esn": {"n": 0}}, "esn.n must be an integer in [1, 1024] (reservoir size), got 0"),
    ({"sensor": {"speed": "magic"}}, "sensor.speed must be one of ['exact', 'difference', 'filter', 'observer'], "
                                     "got 'magic'"),
    ({"sensor": {"encoder_counts_load": 1.5}}, "sensor.encoder_counts_load must be an integer in [0, 2147483647] (0 = exact), "
                                               "got 1.5"),
    ({"sensor": {"speed_tau": 0.0}}, "sensor.speed_tau must be > 0, got 0.0"),
    ({"plant": {"Jl": 0.2}}, "unknown key plant.Jl in preset; allowed keys of [plant]: "
                             + str(sorted(schema.SECTIONS["plant"]))),
    ({"anc": {"phiinf": 1.0}}, "unknown key anc.phiinf in preset; allowed keys of [anc]: "
                               "['adapt_gate', 'aw', 'gamma', 'k', 'lam', 'm', 'ref_ff', 'sigma']"),
    ({"plant": 3.0}, "[plant] must be a table, got 3.0"),
    ({"base": "nosuch"}, "base: unknown preset 'nosuch'"),
])
def test_bad_value_message(d, message):
    with pytest.raises(ValueError) as exc:
        presets.from_dict(d)
    assert str(exc.value).startswith(message), str(exc.value)


# ------------------------------------------------------------------------- every field, every kind
# Bad values by kind, written here independently of the schema's range text.
_OUT_OF_RANGE = {"> 0": [0.0, -1.0], ">= 0": [-1e-9, -3.0], ">= 1": [0, -2], "in (0, 1)": [0.0, 1.0],
                 "in [0, 1)": [1.0, -0.1], "in [0, 1]": [1.5, -0.1], "": [],
                 "in [1, 256]": [0, 257], "in [1, 64]": [0, 65], "in [1, 1024]": [0, 1025],
                 "in [0, 10000]": [-1, 10001], "in [0, 2147483647]": [-1, 2 ** 31],
                 "in [0, 4294967295]": [-1, 2 ** 32]}
_NOT_A_NUMBER = ["x", True, {"nested": 1.0}, [], [1.0, 2.0]]


def _bad_values(f):
    """[(value written, the part of it the message must show)] for one Field."""
    if f.kind == "number":
        return [(v, v) for v in _NOT_A_NUMBER + [float("nan"), float("inf"), -float("inf")]
                + _OUT_OF_RANGE[f.range]]
    if f.kind == "integer":
        return [(v, v) for v in [1.5, True, "3", float("nan"), {"n": 1}, []] + _OUT_OF_RANGE[f.range]]
    if f.kind == "bool":
        return [(v, v) for v in (1, "true", 0.0, {"on": True})]
    if f.kind == "choice":
        return [(v, v) for v in ("nosuch", 3, ["exact"], {"k": "v"})]
    if f.kind == "vector":
        n = f.n
        bad = [([], []), ([1.0] * (n + 1), [1.0] * (n + 1)), ("x", "x"), ({"a": 1.0}, {"a": 1.0}),
               ([0.5] * (n - 1) + [float("nan")], float("nan")), ([0.5] * (n - 1) + ["x"], "x")]
        bad += [([0.5] * (n - 1) + [v], v) for v in _OUT_OF_RANGE[f.elem.range]]
        return bad + [(v, v) for v in _OUT_OF_RANGE[f.elem.range]]
    if f.kind == "matrix":
        row = [1.0] * f.n
        return [([], []), ([row] * (f.n - 1), [row] * (f.n - 1)), ([row[:-1]] * f.n, row[:-1]),
                ([row] * (f.n - 1) + [row[:-1] + [float("inf")]], float("inf")),
                ([row] * (f.n - 1) + [row[:-1] + [-1.0]], -1.0), ({"row": row}, {"row": row})]
    raise AssertionError(f"no bad values for kind {f.kind}")


_ALL = [(s, n) for s, fields in schema.SECTIONS.items() for n in fields]


@pytest.mark.parametrize("section,name", _ALL, ids=[f"{s}.{n}" for s, n in _ALL])
def test_every_field_rejects_bad_values_with_one_message(section, name):
    f = schema.SECTIONS[section][name]
    cases = _bad_values(f)
    assert cases
    for value, shown in cases:
        with pytest.raises(ValueError) as exc:
            presets.from_dict({section: {name: value}})
        msg = str(exc.value)
        assert msg.startswith(f"{section}.{name}") and "\n" not in msg, (value, msg)
        assert msg.endswith(f"got {shown!r}"), (value, msg)
    with pytest.raises(ValueError, match=rf"unknown key {section}\.{name}_x in preset"):
        presets.from_dict({section: {f"{name}_x": 1.0}})


def test_check_one_value_and_paths():
    assert schema.check("plant.alpha", 0.02) == 0.02
    assert schema.check("anfc.k", 3) == (3.0,) * 4
    assert schema.check("anfc.k[2]", 7) == 7.0 and isinstance(schema.check("anfc.k[2]", 7), float)
    assert schema.check("anfc.lam", [1, 2, 3, 4]) == ((1.0, 2.0, 3.0, 4.0),) * 4
    assert schema.check("anfc.lam[1]", [1, 2, 3, 4]) == (1.0, 2.0, 3.0, 4.0)
    assert schema.check("esn.n", np.int64(8)) == 8 and type(schema.check("esn.n", np.int64(8))) is int
    assert schema.parse_path("anfc.lam[1][2]") == ("anfc", "lam", (1, 2))
    for path, value, message in [
        ("anfc.k[1]", -1.0, "anfc.k[1] must be > 0, got -1.0"),
        ("anfc.lam[1]", 2.0, "anfc.lam[1] must be a list of 4 numbers, got 2.0"),
        ("anfc.k[4]", 1.0, "'anfc.k[4]': index 4 out of range for anfc.k of shape (4,)"),
        ("anfc.lam[0][0][0]", 1.0, "'anfc.lam[0][0][0]': anfc.lam has shape (4, 4) and takes at most 2"),
        ("plant.alpha[0]", 1.0, "'plant.alpha[0]': plant.alpha is a scalar and takes no index"),
        ("anc.phi0", 1.0, "unknown key anc.phi0"),
        ("foo.k", 1.0, "unknown section [foo]"),
        ("plant", 1.0, "'plant' is not a parameter name"),
    ]:
        with pytest.raises(ValueError) as exc:
            schema.check(path, value)
        assert str(exc.value).startswith(message), str(exc.value)


def test_check_section_names_the_caller():
    p = presets.get("default").plant._replace(J_l=-1.0)
    with pytest.raises(ValueError, match=r"^plant draw 3 \(perturbed\)\.J_l must be > 0, got -1\.0$"):
        schema.check_section("plant", p, "plant draw 3 (perturbed)")
    c = presets.get("default").sim.replace(transient=30.0)
    with pytest.raises(ValueError, match=r"^sim \(--horizon\)\.transient must be in \[0, horizon=20\.0\)"):
        schema.check_section("sim", c, "sim (--horizon)")
    with pytest.raises(ValueError, match=r"^pid\.kd must be >= 0, got -3\.0$"):
        schema.validate(presets.get("default").replace(pid=PIDParams(100.0, 2.0, -3.0)))


# ------------------------------------------------------------------------- where the field lists come from

def test_sections_derive_from_classes_and_registry():
    for e in controllers.REGISTRY.values():  # ANFC's table has the funnel fields, ANC's and PID's not
        assert ("phiinf" in schema.SECTIONS[e.section]) == (e.own_funnel and e.dsc), e.name
    assert set(schema.SECTIONS["pid"]) == set(PIDParams._fields)  # kv, ka, tau_d only once the class has them
    assert {"kv", "ka", "tau_d"} <= set(schema.RULES[PIDParams])
    assert set(schema.SECTIONS["sensor"]) == {f.name for f in dataclasses.fields(SensorSpec)}
    assert "record" not in schema.SECTIONS["sim"] and "ramp" in schema.SECTIONS["sim"]


def test_a_class_field_without_rule_or_a_table_without_preset_field_fails(monkeypatch):
    rules = dict(schema.RULES)
    rules[PIDParams] = {k: v for k, v in rules[PIDParams].items() if k != "kp"}
    monkeypatch.setattr(schema, "RULES", rules)
    with pytest.raises(TypeError, match="PIDParams.kp has no rule"):
        schema._build_sections()
    monkeypatch.undo()
    fake = dataclasses.replace(controllers.REGISTRY["pid"], name="lqr", section="lqr")
    monkeypatch.setitem(controllers.REGISTRY, "lqr", fake)
    with pytest.raises(TypeError, match=r"\['lqr'\] of the registry are not fields of Preset"):
        schema._build_sections()


def test_sensor_defaults_are_the_ideal_sensor():
    s = SensorSpec()
    assert (s.encoder_counts_load, s.encoder_counts_motor, s.noise_load, s.noise_motor, s.speed, s.speed_tau,
            s.observer_bw, s.delay, s.seed) == (0, 0, 0.0, 0.0, "exact", 0.001, 300.0, 0, 0)
    assert presets.get("default").sensor == s
    q = presets.from_dict({"sensor": {"encoder_counts_load": 64000, "speed": "filter", "delay": 1,
                                      "noise_motor": 1e-5}})
    assert q.sensor == SensorSpec(encoder_counts_load=64000, speed="filter", delay=1, noise_motor=1e-5)
    assert presets.from_toml(presets.to_toml(q)) == q


def test_check_names():
    assert check_names("families", "family", ["a", "b"], ("a", "b", "c")) == ("a", "b")
    for names, message in [([], "families: give at least one of ['a', 'b']"),
                           (["a", "z"], "unknown family 'z'; choose from ['a', 'b']"),
                           (["a", "a"], "families: each family at most once, got ['a', 'a']")]:
        with pytest.raises(ValueError) as exc:
            check_names("families", "family", names, ("a", "b"))
        assert str(exc.value) == message


# ------------------------------------------------------------------------- TOML out and back in

def _round_trip(p: Preset, tmp_path) -> Preset:
    path = tmp_path / "p.toml"
    presets.save(p, str(path))
    assert tomllib.loads(path.read_text())  # valid TOML
    return presets.load(str(path))


@pytest.mark.parametrize("name", presets.names())
def test_every_builtin_preset_round_trips(name, tmp_path):
    p = presets.get(name)
    q = _round_trip(p, tmp_path)
    assert q == p and presets.to_dict(q) == presets.to_dict(p)


def test_awkward_description_and_unequal_lam_rows_round_trip(tmp_path):
    p = presets.get("paper")
    lam = ((1.5, 12.0, 15.0, 8.0), (2.0, 12.0, 15.0, 8.0), (1.5, 12.0, 15.0, 8.0), (1.5, 12.0, 15.0, 8.5))
    p = p.replace(name='odd "name"', description='first line\nsecond "quoted" line with a back\\slash\tand a tab',
                  anfc=dataclasses.replace(p.anfc, lam=lam), ramp=0.0,
                  sensor=SensorSpec(encoder_counts_motor=4096, speed="observer", observer_bw=250.0, seed=7))
    text = presets.to_toml(p)
    d = tomllib.loads(text)
    assert d["description"].count("\n") == 1 and d["description"].endswith("back\\slash\tand a tab")
    assert d["anfc"]["lam"] == [list(r) for r in lam]  # rows differ: all four written
    assert d["anc"]["lam"] == [1.5, 12.0, 15.0, 8.0]  # identical rows collapse to one row
    assert "lam = [1.5, 12.0, 15.0, 8.0]\n" in text  # and numbers stay on one line
    assert _round_trip(p, tmp_path) == p


def test_a_preset_file_as_base_is_found_next_to_the_file_that_names_it(tmp_path, monkeypatch):
    """base = "my_servo.toml" is read relative to the including file (not the working folder),
    files may chain, and a file that includes itself through others is refused."""
    (tmp_path / "servos").mkdir()
    (tmp_path / "servos" / "my_servo.toml").write_text('base = "paper"\n[plant]\nJ_l = 0.3\n')
    (tmp_path / "servos" / "tuned.toml").write_text('base = "my_servo.toml"\n[pid]\nkp = 50.0\n')
    monkeypatch.chdir(tmp_path)  # the working folder holds no my_servo.toml
    p = presets.load(str(tmp_path / "servos" / "tuned.toml"))
    want = presets.get("paper")
    assert p.plant == want.plant._replace(J_l=0.3) and p.pid == want.pid._replace(kp=50.0)
    assert p.anfc == want.anfc and p.sim == want.sim
    d = {"base": "servos/my_servo.toml", "pid": {"kp": 7.0}}  # a dict without a file: the working folder
    assert presets.from_dict(d).plant.J_l == 0.3
    (tmp_path / "servos" / "a.toml").write_text('base = "b.toml"\n')
    (tmp_path / "servos" / "b.toml").write_text('base = "a.toml"\n')
    (tmp_path / "servos" / "self.toml").write_text('base = "self.toml"\n')
    for name, chain in (("a.toml", ("a.toml", "b.toml", "a.toml")), ("self.toml", ("self.toml", "self.toml"))):
        with pytest.raises(ValueError) as exc:
            presets.load(str(tmp_path / "servos" / name))
        msg = str(exc.value)
        assert msg.startswith("base: preset files include each other in a cycle: "), msg
        assert [os.path.basename(f) for f in msg.split(": ")[-1].split(" -> ")] == list(chain), msg
    (tmp_path / "servos" / "m.toml").write_text('base = "missing.toml"\n')
    with pytest.raises(ValueError, match=r"^base 'missing.toml': cannot read preset file .*servos/missing.toml"):
        presets.load(str(tmp_path / "servos" / "m.toml"))
    (tmp_path / "servos" / "bad.toml").write_text('[plant]\nJ_l = -1.0\n')
    (tmp_path / "servos" / "on_bad.toml").write_text('base = "bad.toml"\n')
    with pytest.raises(ValueError, match=r"^base 'bad.toml': plant.J_l must be > 0, got -1.0$"):
        presets.load(str(tmp_path / "servos" / "on_bad.toml"))


def test_tuned_values_as_numpy_scalars_are_written_as_plain_numbers():
    p = presets.get("default")
    p = p.replace(pid=PIDParams(*(np.float32(v) for v in p.pid)),
                  esn=dataclasses.replace(p.esn, n=np.int64(8), input_scale=np.array([0.2, 0.1, 10.0, 0.1])))
    q = presets.from_toml(presets.to_toml(schema.validate(p)))
    assert q.esn.n == 8 and q.esn.input_scale == (0.2, 0.1, 10.0, 0.1)
    assert q.pid.kp == float(np.float32(p.pid.kp))


def _strategy(f):
    """Valid values of one Field (the ranges written out independently of the range text)."""
    lo, hi = {"> 0": (1e-6, 1e6), ">= 0": (0.0, 1e6), "in (0, 1)": (1e-6, 1 - 1e-6), "in [0, 1)": (0.0, 0.999),
              "in [0, 1]": (0.0, 1.0), ">= 1": (1, 50), "": (-1e6, 1e6), "in [1, 256]": (1, 256),
              "in [1, 64]": (1, 64), "in [1, 1024]": (1, 1024), "in [0, 10000]": (0, 10000),
              "in [0, 2147483647]": (0, 2 ** 31 - 1), "in [0, 4294967295]": (0, 2 ** 32 - 1)}[
        f.range or (f.elem.range if f.elem is not None else "")]
    if f.kind == "number":
        return st.floats(lo, hi, allow_nan=False)
    if f.kind == "integer":
        return st.integers(int(lo), 10**9 if hi == 1e6 else int(hi))
    if f.kind == "bool":
        return st.booleans()
    if f.kind == "choice":
        return st.sampled_from(f.choices)
    x = st.floats(lo, hi, allow_nan=False)
    if f.kind == "vector":
        return st.lists(x, min_size=f.n, max_size=f.n)
    return st.lists(st.lists(x, min_size=f.n, max_size=f.n), min_size=f.n, max_size=f.n)


@st.composite
def _table_values(draw):
    section, name = draw(st.sampled_from(_ALL))
    return section, name, draw(_strategy(schema.SECTIONS[section][name]))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(values=st.lists(_table_values(), min_size=1, max_size=6), text=st.text(max_size=40))
def test_random_valid_presets_round_trip_exactly(values, text):
    d = {"description": text}
    for section, name, v in values:
        d.setdefault(section, {})[name] = v
    try:
        p = presets.from_dict(d)
    except ValueError as exc:  # only the cross-field checks may reject values each valid on its own
        assert str(exc).startswith(("plant.r must be <= 2/alpha", "model.r must be <= 2/alpha", "sim.transient", "sim.horizon must be at least",
                                       "sim.horizon must be at most", "anfc.inner_floor must be 0 where")), exc
        assume(False)
    q = presets.from_toml(presets.to_toml(p))
    assert q == p
    for section, name, v in values:  # the value given is the value stored (last one wins)
        if d[section][name] is v:
            got = schema.section_values(q, section)[name]
            assert schema.SECTIONS[section][name].plain(got) == schema.SECTIONS[section][name].plain(
                schema.SECTIONS[section][name].check(name, v))


# ------------------------------------------------------------------------- [run]

def test_run_table_builds_the_reference_the_library_would():
    def same(a, b):
        return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))

    spec = run.parse_run({"controller": "pid", "reference": {"kind": "sine", "amplitude": 2.0, "period": 3.0}})
    assert spec.controller == "pid" and same(spec.ref(0.5), references.sine(2.0, 3.0, 0.0, ramp=0.5))
    spec = run.parse_run({"reference": {"kind": "multisine", "amplitudes": [1.0, 0.5], "periods": [4.0, 1.0],
                                        "ramp": 0.0}})
    assert spec.controller == "anfc" and same(spec.ref(1.0), references.multisine([1.0, 0.5], [4.0, 1.0], ramp=0.0))
    spec = run.parse_run({"reference": {"kind": "chirp", "T": 5.0}})
    assert same(spec.ref(1.0), references.chirp(1.0, 0.1, 2.0, 5.0, ramp=1.0))
    spec = run.parse_run({"reference": {"kind": "p2p", "moves": [[0.2, 0.8, 2.0]], "offset": 1.0}, "x0": [1, 0, 1, 0]})
    assert same(spec.ref(1.0), references.point_to_point([(0.2, 0.8, 2.0)], 1.0)) and spec.x0 == (1.0, 0.0, 1.0, 0.0)
    assert same(run.parse_run({}).ref(1.0), references.paper_case("case1", 1.0))
    # command-line options win over the table
    spec = run.parse_run({"controller": "pid", "reference": {"kind": "chirp"}}, controller="anc", case="case2")
    assert spec.controller == "anc" and spec.reference is None and same(spec.ref(1.0), references.paper_case("case2"))


@pytest.mark.parametrize("d,message", [
    ({"controller": "lqr"}, f"run.controller must be one of {list(controllers.names())}, got 'lqr'"),
    ({"case": "case3"}, "run.case must be one of ['case1', 'case2'], got 'case3'"),
    ({"x0": [0.0, 0.0, 0.0]}, "run.x0 must be a list of 4 numbers [θl, θ̇l, θm, θ̇m], got [0.0, 0.0, 0.0]"),
    ({"x0": [0.0, float("nan"), 0.0, 0.0]}, "run.x0[1] must be finite, got nan"),
    ({"speed": 1}, "unknown key run.speed in --config; allowed keys of [run]: "
                   "['case', 'controller', 'reference', 'x0']"),
    ({"case": "case1", "reference": {"kind": "sine"}}, "[run] takes either case or reference, not both"),
    ({"reference": 3}, "[run.reference] must be a table, got 3"),
    ({"reference": {"kind": "square"}}, "run.reference.kind must be one of ['sine', 'multisine', 'chirp', 'p2p', 'file'], "
                                        "got 'square'"),
    ({"reference": {"kind": "sine", "period": 0.0}}, "run.reference.period must be > 0, got 0.0"),
    ({"reference": {"kind": "sine", "amplitude": {"a": 1}}}, "run.reference.amplitude must be a number, got {'a': 1}"),
    ({"reference": {"kind": "sine", "ramp": -1.0}}, "run.reference.ramp must be >= 0 (0 = raw), got -1.0"),
    ({"reference": {"kind": "p2p", "ramp": 1.0, "moves": [[0, 1, 1]]}}, "unknown key run.reference.ramp in a p2p"),
    ({"reference": {"kind": "p2p"}}, "run.reference.moves is required for kind 'p2p'"),
    ({"reference": {"kind": "file"}}, "run.reference.path is required for kind 'file'"),
    ({"reference": {"kind": "file", "path": 3}}, "run.reference.path must be a string, got 3"),
    ({"reference": {"kind": "p2p", "moves": []}}, "run.reference.moves must be a list of 1 to 8 rows "
                                                   "[t0, duration, dx], got []"),
    ({"reference": {"kind": "p2p", "moves": [[0.0, -1.0, 1.0]]}}, "run.reference.moves[0][1] must be > 0, got -1.0"),
    ({"reference": {"kind": "multisine", "amplitudes": [1.0], "periods": [1.0, 2.0]}},
     "run.reference.periods must have as many entries as amplitudes (1), got [1.0, 2.0]"),
    ({"reference": {"kind": "multisine", "amplitudes": [], "periods": []}},
     "run.reference.amplitudes must be a list of 1 to 8 numbers, got []"),
    ({"reference": {"kind": "chirp", "f1": -2.0}}, "run.reference.f1 must be >= 0, got -2.0"),
])
def test_bad_run_table(d, message):
    with pytest.raises(ValueError) as exc:
        run.parse_run(d)
    assert str(exc.value).startswith(message), str(exc.value)


def test_with_values_sets_entries_like_a_toml_table():
    p = presets.get("default")
    q = schema.with_values(p, {"anfc.k[0]": 30, "anfc.lam[1][2]": 900.0, "anc.k": 5.0, "plant.alpha": 0.02,
                               "plant.r": 100.0, "sim.ramp": 0.5, "sensor.delay": 2})
    lam = [list(r) for r in p.anfc.lam]
    lam[1][2] = 900.0
    want = presets.from_dict({"anfc": {"k": [30.0, *p.anfc.k[1:]], "lam": lam}, "anc": {"k": [5.0] * 4},
                              "plant": {"alpha": 0.02, "r": 100.0}, "sim": {"ramp": 0.5}, "sensor": {"delay": 2}},
                             base=p)
    assert q == want and q.anfc.k[1:] == p.anfc.k[1:] and q.ramp == 0.5
    assert p == presets.get("default")  # the base is not touched
    with pytest.raises(ValueError, match=r"^anfc\.k\[0\] must be > 0, got -1$"):
        schema.with_values(p, {"anfc.k[0]": -1})
    with pytest.raises(ValueError, match=r"^plant\.r must be <= 2/alpha = 100"):
        schema.with_values(p, {"plant.alpha": 0.02})  # r = 200 is now beyond the smooth dead zone
