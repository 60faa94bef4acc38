"""Fuzzing with hypothesis: hostile configurations get exit 2 with one line naming the field
and nothing written; valid random ones run to finite outputs."""
import json
import math
import os

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, event, given, settings, strategies as st

from anfc_jax import cli
from anfc_jax.config import presets, run

SHORT = {"horizon": 0.03, "transient": 0.01}  # s: the point is the validation and finiteness, not the dynamics
BASE = presets.to_dict(presets.get("default"))
SECTIONS = [s for s, v in BASE.items() if isinstance(v, dict)]
# a bad value of a field that a cross-field rule reads may be reported as the rule's other field
RELATED = {"plant.alpha": ("plant.r",), "model.alpha": ("model.r",), "anfc.adapt_gate": ("anfc.inner_floor",),
           "sim.h": ("sim.horizon",), "sim.horizon": ("sim.transient",)}
FUNNEL = "initial error e"  # a valid value that makes the start infeasible (sim.ramp = 0: raw reference)

# hostile replacements of one value
HOSTILE = st.one_of(
    st.just(float("nan")), st.just(float("inf")), st.just(float("-inf")), st.just(-1.0), st.just(0.0),
    st.just(1e308), st.just(-1e308), st.just([]), st.just({"x": 1.0}), st.just("fast"), st.just(True),
    st.just([1.0, 2.0]), st.just([[1.0]]), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
)


def _keys():
    return [(s, k) for s in SECTIONS for k in BASE[s]]


def _snapshot(d):
    return {f: open(os.path.join(d, f), "rb").read() for f in sorted(os.listdir(d))}


def _run(tmp_path, doc: dict, capsys):
    cfg = tmp_path / "fuzz.toml"
    sim = doc.get("sim")
    doc = {**doc, "sim": {**SHORT, **sim} if isinstance(sim, dict) else sim if "sim" in doc else SHORT}
    cfg.write_bytes(tomli_w.dumps(doc).encode())
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    (out / "keep.txt").write_text("earlier result")
    before = _snapshot(out)
    rc = cli.main(["simulate", "--config", str(cfg), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err, out, before


def _check_outcome(rc, err, out, before, starts):
    """Exit 2 with one line that begins with one of ``starts`` (after "anfc: error: ") and nothing
    written, or exit 0 with finite outputs; ``starts=None``: exit 0 is the only right outcome."""
    assert rc in ((0,) if starts is None else (0, 2)), (rc, err)
    event(f"exit {rc}")
    if rc == 2:
        assert len(err) == 1 and err[0].startswith("anfc: error: "), err
        assert err[0][len("anfc: error: "):].startswith(tuple(starts)), (starts, err[0])
        assert _snapshot(out) == before  # nothing written or removed
    else:
        z = np.load(out / "trajectory.npz")
        for k in z.files:
            assert np.all(np.isfinite(np.asarray(z[k], dtype=float))), k
        m = json.load(open(out / "metrics.json"))
        for k, v in m.items():
            vals = v if isinstance(v, list) else [v]
            assert all(x is None or isinstance(x, bool) or math.isfinite(x) for x in vals), (k, v)


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(_keys()), value=HOSTILE)
def test_mutated_preset_value(tmp_path, capsys, key, value):
    section, name = key
    path = f"{section}.{name}"
    rc, err, out, before = _run(tmp_path, {section: {name: value}}, capsys)
    # the message names the field itself (an entry "anfc.k[1]" included), the other field of a
    # cross-field rule, or a valid value whose start is infeasible (the funnel message)
    _check_outcome(rc, err, out, before, [f"{p}{end}" for p in (path, *RELATED.get(path, ())) for end in " ["]
                   + [FUNNEL])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(section=st.sampled_from(SECTIONS + ["run", "nonsense"]),
       name=st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12), value=HOSTILE)
def test_unknown_keys_and_tables(tmp_path, capsys, section, name, value):
    if section in BASE and name in BASE[section]:
        return
    rc, err, out, before = _run(tmp_path, {section: {name: value}}, capsys)
    assert rc == 2
    if section == "run" and name in run.run_fields():  # a known key of [run] with a hostile value
        starts = [f"run.{name} ", f"run.{name}[", f"[run.{name}]"]
    else:
        starts = [f"unknown key {'preset' if section == 'nonsense' else section}.{section if section == 'nonsense' else name} "]
    _check_outcome(rc, err, out, before, starts)


@pytest.mark.slow
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(J_l=st.floats(0.02, 2.0), k=st.floats(100.0, 5000.0), alpha=st.floats(0.0, 0.05),
       kscale=st.floats(0.3, 3.0), amp=st.floats(0.0, 9.0), period=st.floats(0.5, 10.0),
       controller=st.sampled_from(["anfc", "anc", "pid"]), deadzone=st.sampled_from([0.0, 1.0]))
def test_random_valid_presets_run_finite(tmp_path, capsys, J_l, k, alpha, kscale, amp, period, controller, deadzone):
    r = 200.0 if alpha == 0 else min(200.0, 2.0 / alpha)
    doc = {"plant": {"J_l": J_l, "k": k, "alpha": alpha, "r": r, "deadzone": deadzone},
           "anc": {"k": [float(v) * kscale for v in BASE["anc"]["k"]]},
           "pid": {"kp": 100.0 * kscale},
           "run": {"controller": controller, "reference": {"kind": "sine", "amplitude": amp, "period": period}}}
    rc, err, out, before = _run(tmp_path, doc, capsys)
    # every such configuration is valid and starts inside its funnels (ramped reference from rest:
    # e(0) = 0), so the only right outcome is a run with finite outputs
    _check_outcome(rc, err, out, before, None)


def test_one_value_documents_are_refused_exactly_when_the_value_is_bad(tmp_path, capsys):
    """Through the CLI (``anfc presets show FILE``, no simulation): for every field of a preset,
    a document that sets it to NaN exits 2 with one line naming that field, and one that sets it
    to its own value exits 0 and prints the same preset. (The fuzzers above report their
    outcome counts with ``pytest --hypothesis-show-statistics``.)"""
    default = presets.get("default")
    for section, name in _keys():
        for value, good in ((BASE[section][name], True), (float("nan"), False)):
            f = tmp_path / "one.toml"
            f.write_bytes(tomli_w.dumps({section: {name: value}}).encode())
            rc = cli.main(["presets", "show", str(f)])
            cap = capsys.readouterr()
            if good:
                assert rc == 0 and presets.from_toml(cap.out) == default, (section, name, cap.err)
            else:
                err = cap.err.strip().splitlines()
                assert rc == 2 and len(err) == 1 and cap.out == "", (section, name, err)
                assert err[0].startswith(f"anfc: error: {section}.{name} must be ") and err[0].endswith(
                    "got nan"), err[0]
