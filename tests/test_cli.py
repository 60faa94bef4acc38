"""The anfc CLI: reproduce / simulate / presets, and bad input -> one line, exit status 2."""
import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from anfc_jax import cli
from anfc_jax.config import presets


@pytest.mark.slow
def test_reproduce_writes_figures_and_table(tmp_path, capsys):
    out = tmp_path / "rep"
    assert cli.main(["reproduce", "--preset", "default", "--out", str(out), "--horizon", "3"]) == 0
    for f in ("metrics.json", "metrics.md", "case1.png", "case2.png", "preset.toml"):
        assert (out / f).stat().st_size > 0, f
    m = json.loads((out / "metrics.json").read_text())
    assert sorted(m) == ["case1", "case2"]
    for case in m.values():
        assert sorted(case) == ["anc", "anfc", "pid"]
        for row in case.values():
            for k in ("max_abs_e1_after_2s", "rms_e1", "violation_fraction", "max_violation_depth",
                      "peak_abs_u", "diverged"):
                assert k in row
        assert len(case["anfc"]["violation_fraction_per_surface"]) == 4
        assert case["anfc"]["violation_fraction"] == 0.0 and not case["anfc"]["diverged"]
        assert case["anfc"]["max_abs_e1_after_2s"] < 0.01
        # the default PID has rigid-body feed-forward (derivation §4c): it tracks inside F1 too
        assert case["pid"]["violation_fraction"] == 0.0 and case["pid"]["max_abs_e1_after_2s"] < 0.01
    assert "| case1 | ANFC |" in (out / "metrics.md").read_text()
    # the preset written next to the results reloads to the same preset (horizon included)
    again = presets.load(str(out / "preset.toml"))
    assert again.sim.horizon == 3.0 and again.anfc == presets.get("default").anfc


def test_simulate_config_with_reference(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('base = "default"\n[sim]\nhorizon = 1.5\ntransient = 0.5\n[plant]\nalpha = 0.02\nr = 100.0\n'
                   '[run]\ncontroller = "anc"\nreference = { kind = "p2p", moves = [[0.2, 0.8, 2.0]] }\n')
    out = tmp_path / "sim"
    assert cli.main(["simulate", "--config", str(cfg), "--out", str(out)]) == 0
    z = np.load(out / "trajectory.npz")
    assert z["x"].shape == (1500, 4) and z["e"].shape == (1500, 4) and z["F"].shape == (1500, 4)
    assert z["t"][1] == pytest.approx(1e-3)
    assert abs(z["x_d"][-1] - 2.0) < 1e-12 and abs(z["x"][-1, 0] - 2.0) < 0.05
    assert np.max(np.abs(z["u"])) <= 30.0
    np.testing.assert_allclose(z["e"][:, 0], z["x"][:, 0] - z["x_d"], atol=1e-12)
    m = json.loads((out / "metrics.json").read_text())
    assert m["max_abs_e1"] == pytest.approx(float(np.max(np.abs(z["e"][:, 0]))), rel=1e-12)
    assert presets.load(str(out / "preset.toml")).plant.alpha == 0.02


def test_presets_listing_and_show(capsys):
    assert cli.main(["presets"]) == 0
    listing = capsys.readouterr().out
    assert "default" in listing and "paper" in listing
    assert cli.main(["presets", "show", "paper"]) == 0
    d = tomllib.loads(capsys.readouterr().out)
    assert d["anfc"]["k"] == [2.0, 4.0, 8.0, 3.0] and d["sim"]["gain_form"] == "paper"
    assert d["anfc"]["lam"] == [1.5, 12.0, 15.0, 8.0] and d["sensor"]["speed"] == "exact"
    assert cli.main(["presets", "show", "default"]) == 0  # the feed-forward as written: J_m + J_l = 0.01 + 0.2
    text = capsys.readouterr().out
    assert "\nka = 0.21\n" in text and "\nkv = 1.0\n" in text, text


def test_simulate_run_table_chirp_and_command_line_override(tmp_path):
    from anfc_jax.sim import references

    cfg = tmp_path / "run.toml"
    cfg.write_text('[sim]\nhorizon = 0.25\ntransient = 0.1\n'
                   '[run]\ncontroller = "anfc"\nreference = { kind = "chirp", amplitude = 0.5, f0 = 1.0, '
                   'f1 = 3.0, T = 0.25, ramp = 0.1 }\n')
    out = tmp_path / "sim"
    assert cli.main(["simulate", "--config", str(cfg), "--controller", "pid", "--out", str(out)]) == 0
    z = np.load(out / "trajectory.npz")
    ref = references.chirp(0.5, 1.0, 3.0, 0.25, ramp=0.1)
    want = np.array([float(references.value(ref, t)) for t in z["t"]])
    np.testing.assert_allclose(z["x_d"], want, atol=1e-12)
    assert "violation_fraction_per_surface" not in json.loads((out / "metrics.json").read_text())  # PID ran


@pytest.mark.parametrize("argv_tail,toml,needle", [
    ([], "[plant]\nJ_l = -0.2\n", "plant.J_l"),
    ([], "[plant]\nalpha = 0.01\nr = 500.0\n", "plant.r"),
    ([], "[anfc]\nm = 1.5\n", "anfc.m"),
    ([], "[sim]\nh = 0.0\n", "sim.h"),
    ([], "[plant]\nstiffness = 3.0\n", "plant.stiffness"),
    ([], "[run]\nreference = { kind = \"sine\", amplitude = 7.0, period = 4.0, ramp = 0.0 }\n", "e2(0)"),
    ([], "[run]\nx0 = [0.0, 0.0]\n", "run.x0 must be a list of 4 numbers"),
    ([], "[run]\ncontroller = \"lqr\"\n", "run.controller must be one of"),
    ([], "[run]\nreference = { kind = \"sine\", amp = 7.0 }\n", "unknown key run.reference.amp"),
    ([], "[sensor]\nspeed = \"magic\"\n", "sensor.speed must be one of"),
    ([], "[anfc]\nk = []\n", "anfc.k must be a number or a list of 4 numbers, got []"),
    (["--horizon", "-1"], "", "--horizon"),
    ([], "[anfc\n", "not valid TOML"),
])
def test_bad_input_exits_2_with_one_line_and_keeps_results(tmp_path, capsys, argv_tail, toml, needle):
    out = tmp_path / "keep"
    out.mkdir()
    (out / "metrics.json").write_text('{"earlier": 1}')
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    rc = cli.main(["simulate", "--config", str(cfg), "--out", str(out), *argv_tail])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("anfc: error:") and needle in err, err
    assert (out / "metrics.json").read_text() == '{"earlier": 1}'
    assert sorted(os.listdir(out)) == ["metrics.json"]


@pytest.mark.slow
def test_console_script_exit_status(tmp_path):
    r = subprocess.run([sys.executable, "-m", "anfc_jax.cli", "reproduce", "--preset", "nosuch",
                        "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "unknown preset 'nosuch'" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "anfc_jax.cli", "frobnicate"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_plugins_are_imported_only_for_their_command_and_help_is_plain_text():
    """A built-in command imports no plugin (``anfc study`` would import tuning and optax); the
    top-level help still lists the plugins, and shows no RST markup."""
    code = ("import sys; from anfc_jax import cli\n"
            "try:\n    rc = cli.main(sys.argv[1:])\nexcept SystemExit as exc:\n    rc = exc.code\n"
            "print('loaded', rc, 'tuning.study_cli' in sys.modules, 'optax' in sys.modules)")
    runs = {args[0]: subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300)
            for args in (["presets"], ["--help"])}
    assert runs["presets"].stdout.strip().splitlines()[-1] == "loaded 0 False False", runs["presets"].stderr[-2000:]
    out = runs["--help"].stdout
    assert out.strip().splitlines()[-1] == "loaded 0 True True" and "study" in out, out
    assert "The anfc command:" in out and "``" not in out, out
