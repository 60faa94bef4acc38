"""Model-based starts (tuning/starts.py): today's cascade kept where it applies, a matched ANC, starts
that read only [model], u_max, h, the sensor and F1, PID starts whose discrete loops are stable
(checked apart from the module's own loop builder) and starts that run without diverging or
saturating on every test servo."""
import dataclasses
import math

import jax
import numpy as np
import pytest
import scipy.linalg

from anfc_jax.config import presets
from anfc_jax.config.builtins import matched_anc
from anfc_jax.config.spec import DSCSpec
from anfc_jax.experiments import families
from anfc_jax.experiments.engine import run_sensors
from anfc_jax.sim import references, rollout, trees
from anfc_jax.sim.params import PIDParams
from tuning import cascade, starts
from tuning.evaluate import eval_spec

SERVOS = ("default", "realistic", "light", "heavy", "soft")
DSC_FIELDS = ("k", "lam", "m", "phi0", "phiinf", "a", "gamma", "sigma")


def _eq(a, b):
    return jax.tree_util.tree_all(jax.tree_util.tree_map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)),
                                                         a, b))


# ----------------------------------------------------------------------------- today's cascade, matched ANC

def test_default_scale1_is_todays_cascade_exactly():
    pre = presets.get("default")
    p, info = starts.cascade_start(pre, "anfc")
    assert _eq(p, cascade.cascade_params(pre, "anfc"))
    assert info["omega"] == [20.0, 60.0, 150.0, 400.0]
    np.testing.assert_allclose(info["phiinf"], [0.028, 2.0, 0.2, 20.0], rtol=1e-14)
    np.testing.assert_array_equal(p.lam[0], [15.0, 120.0, 1500.0, 800.0])
    assert info["widening_inner_funnels"]


def test_anc_start_is_matched_anc_of_the_anfc_start():
    for name in ("default", "light", "realistic"):
        pre = presets.get(name)
        f, _ = starts.cascade_start(pre, "anfc")
        a, _ = starts.cascade_start(pre, "anc")
        spec = DSCSpec(k=tuple(f.k), lam=tuple(map(tuple, f.lam)), m=tuple(f.m), phi0=tuple(f.phi0),
                       phiinf=tuple(f.phiinf), a=tuple(f.a), gamma=tuple(f.gamma), sigma=tuple(f.sigma))
        want = matched_anc(spec, "derived")
        for fld in DSC_FIELDS:
            np.testing.assert_allclose(getattr(a, fld), np.asarray(getattr(want, fld)), rtol=1e-15, err_msg=fld)
        assert _eq(a.esn, f.esn) and a.model == f.model
    # on default: ANC k = 3ω, Γ = (25, 0.25), σ = (0.04, 4), as the default preset's matched ANC
    a, _ = starts.cascade_start(presets.get("default"), "anc")
    np.testing.assert_allclose(a.k, [60.0, 180.0, 450.0, 1200.0])
    np.testing.assert_allclose(a.gamma, presets.get("default").anc.gamma)
    np.testing.assert_allclose(a.sigma, presets.get("default").anc.sigma)


def test_model_starts_stack_and_are_named():
    for c in ("anfc", "anc", "pid"):
        for name in ("default", "heavy"):
            pre = presets.get(name)
            cands = starts.model_starts(pre, c)
            assert cands[0][0] == "model@1" and starts.SCALES[0] == 1.0
            assert len(cands) >= len(starts.SCALES)
            struct = jax.tree_util.tree_structure(cands[0][1])
            shapes = [np.shape(x) for x in jax.tree_util.tree_leaves(cands[0][1])]
            for nm, p, form, info in cands:
                assert jax.tree_util.tree_structure(p) == struct
                assert [np.shape(x) for x in jax.tree_util.tree_leaves(p)] == shapes
                assert form == ("derived" if c != "pid" else pre.sim.gain_form)
            trees.stack([x[1] for x in cands])  # one structure: they stack into one batch
    # the widening twin exists exactly where scale 1 is today's cascade
    names = [x[0] for x in starts.model_starts(presets.get("default"), "anfc")]
    assert names[:2] == ["model@1", "model@1/const"]
    assert "model@1/const" not in [x[0] for x in starts.model_starts(presets.get("heavy"), "anfc")]


def test_bandwidths_follow_the_servo_and_the_sensor():
    """The rules that make the starts differ from today's: the sensor slows the speed loops, the
    backlash-gap rule raises the motor-angle loop, the torque limit slows the outer loops."""
    _, real = starts.cascade_start(presets.get("realistic"), "anfc")
    assert real["omega"][3] < 100.0 < real["omega"][2] < 150.0  # observer 320 rad/s and one sample delay
    _, light = starts.cascade_start(presets.get("light"), "anfc")
    assert light["omega"][2] > 800.0 and light["gap_margin"] >= 1.0 - 1e-9
    _, heavy = starts.cascade_start(presets.get("heavy"), "anfc")
    assert heavy["torque_factor"] < 1.0 and heavy["omega"][1] < 60.0
    _, soft = starts.cascade_start(presets.get("soft"), "anfc")
    assert soft["omega"][3] == 400.0  # today's ω4 = 1.234·ω_r = 135 rad/s is not kept
    p, info = starts.cascade_start(presets.get("default"), "anfc", 0.5)
    assert info["omega"][0] == 10.0 and not info["widening_inner_funnels"] and np.all(p.phi0[1:] == 0)


# ----------------------------------------------------------------------------- what a start may read

def _all_starts(pre):
    out = {c: starts.model_starts(pre, c) for c in ("anfc", "anc", "pid")}
    return {c: [(nm, p, form, info) for nm, p, form, info in v] for c, v in out.items()}


def _same(a, b):
    for c in a:
        assert [x[0] for x in a[c]] == [x[0] for x in b[c]]
        for (_, p, f, i), (_, q, g, j) in zip(a[c], b[c]):
            assert f == g and i == j and _eq(p, q), c


@pytest.mark.parametrize("name", ["light", "realistic"])
def test_starts_read_only_model_umax_h_sensor_and_f1(name):
    pre = presets.get(name)
    ref = _all_starts(pre)
    # every [plant] field but u_max changed: the starts do not move (they must not read the truth)
    pl = pre.plant
    moved = {f: float(getattr(pl, f)) * 1.7 + 0.3 for f in pl._fields if f != "u_max"}
    moved["r"] = 1.0 / moved["alpha"]  # keep the plant valid (r <= 2/α)
    _same(ref, _all_starts(pre.replace(plant=pl._replace(**moved))))
    # nor do the ANFC/ANC/PID tables' gains or the inner funnels of the [anfc] table (only F1 is read)
    f = pre.anfc
    other = pre.replace(anfc=dataclasses.replace(f, k=(1.0, 2.0, 3.0, 4.0), lam=((1.0, 2.0, 3.0, 4.0),) * 4,
                                                 phiinf=(f.phiinf[0], 9.0, 9.0, 9.0), phi0=(f.phi0[0], 1.0, 1.0, 1.0)),
                        anc=dataclasses.replace(pre.anc, k=(1.0, 2.0, 3.0, 4.0)), pid=PIDParams(1.0, 2.0, 3.0))
    _same(ref, _all_starts(other))
    # what they do read moves them: u_max, the model, h, the sensor, F1
    for changed in (pre.replace(plant=pl._replace(u_max=pl.u_max * 0.2)),
                    pre.replace(model=pre.model._replace(k=pre.model.k * 0.5)),
                    pre.replace(sim=pre.sim.replace(h=5e-4)),
                    pre.replace(sensor=presets.get("realistic" if name == "light" else "default").sensor),
                    pre.replace(anfc=dataclasses.replace(f, phiinf=(0.01,) + tuple(f.phiinf[1:])))):
        new = _all_starts(changed)
        assert any(not (_eq(p, q) and i == j) for c in new for (_, p, _, i), (_, q, _, j) in zip(new[c], ref[c]))


def test_model_shaft_damping_enters_the_pid_check():
    """c_s (getattr(model, "c_s", 0)) damps the resonance the PID check sees."""
    sv = starts.servo_of(presets.get("soft"))
    assert sv.c_s == presets.get("soft").model.c_s > 0  # read from [model]
    z0 = starts.resonance_damping(sv._replace(c_s=0.0))
    assert starts.resonance_damping(sv) > z0
    assert starts.resonance_damping(sv._replace(c_s=2.0)) > 2 * z0


# ----------------------------------------------------------------------------- the PID check, independently

def _closed_loop_matrix(sv, sens, p: PIDParams):
    """The PID's discrete closed loop at zero reference, built apart from starts.pid_loop: scipy's
    matrix exponential for the hold, and one sample of the simulator's sensor.measure / pid.py law /
    sensor.actuate applied to each basis state."""
    k, c = sv.k, sv.c_s
    A = np.array([[0, 1, 0, 0], [-k / sv.J_l, -(sv.b_l + c) / sv.J_l, k / sv.J_l, c / sv.J_l], [0, 0, 0, 1],
                  [k / sv.J_m, c / sv.J_m, -k / sv.J_m, -(sv.b_m + c) / sv.J_m]], float)
    M = np.zeros((5, 5))
    M[:4, :4], M[3, 4] = A, 1.0 / sv.J_m
    E = scipy.linalg.expm(M * sv.h)
    Ad, Bd = E[:4, :4], E[:4, 4]
    d, h = sens.delay, sv.h
    names = ["x0", "x1", "x2", "x3"] + [f"buf{i}" for i in range(d)] + ["th", "w", "prev", "integ", "ef"]

    def step(s):
        y = s["x0"]
        if sens.speed == "exact":
            w, new = s["x1"], {}
        elif sens.speed == "difference":
            w, new = (y - s["prev"]) / h, {"prev": y}
        elif sens.speed == "filter":
            a = math.exp(-h / sens.speed_tau)
            w = a * s["w"] + (1 - a) * (y - s["prev"]) / h
            new = {"prev": y, "w": w}
        else:
            pp = math.exp(-sens.observer_bw * h)
            r = y - (s["th"] + h * s["w"])
            w = s["w"] + (1 - pp) ** 2 / h * r
            new = {"th": s["th"] + h * s["w"] + (1 - pp * pp) * r, "w": w}
        e, ed = -y, -w
        ef = s["ef"] + h / (p.tau_d + h) * (ed - s["ef"]) if p.tau_d > 0 else ed
        u = p.kp * e + p.ki * s["integ"] + p.kd * ef
        new.update(integ=s["integ"] + h * e, ef=ef)
        if d:
            u_app = s["buf0"]
            for i in range(d - 1):
                new[f"buf{i}"] = s[f"buf{i + 1}"]
            new[f"buf{d - 1}"] = u
        else:
            u_app = u
        x = np.array([s[f"x{i}"] for i in range(4)])
        xn = Ad @ x + Bd * u_app
        new.update({f"x{i}": xn[i] for i in range(4)})
        return np.array([new.get(n, 0.0) for n in names])

    cols = [step({n: float(i == j) for j, n in enumerate(names)}) for i in range(len(names))]
    return np.array(cols).T


def _linear_plant(pre):
    """The nominal plant made linear (no backlash, no friction): what the PID check models."""
    return pre.plant._replace(alpha=0.0, Fc_m=0.0, Fc_l=0.0, Fs_m=0.0, Fs_l=0.0)


def _decays(cases, horizon=3.0):
    """For each (preset name, PID gains): (max|θl|, diverged, saturated share) over the last 0.5 s of
    a rollout from a 0.01 rad offset of both shafts, zero reference, the preset's sensor, on the
    linear nominal plant: the simulator's own verdict on the loop (an unstable loop ends diverged or
    in a limit cycle at the torque limit). Cases of one [sim] and sensor run as one batch (plant,
    gains and sensor per run): one compiled program."""
    pres = [presets.get(n) for n, _ in cases]
    cfgs = {pre.sim.replace(horizon=horizon, record=True) for pre in pres}
    assert len(cfgs) == 1, cfgs
    cfg = cfgs.pop()
    sens = None if cfg.sensor.ideal else trees.stack([pre.sensor_params() for pre in pres])
    assert sens is None or len({pre.sensor for pre in pres}) == 1
    res = rollout.batch_rollout("pid", cfg, trees.stack([p for _, p in cases]),
                                trees.stack([_linear_plant(pre) for pre in pres]), references.make_ref(),
                                trees.stack([pre.spec for pre in pres]), x0=np.array([0.01, 0.0, 0.01, 0.0]),
                                axes=(0, 0, None, 0, 0 if sens is not None else None), sensor=sens)
    xs, us, divs = np.asarray(res.record.x), np.asarray(res.record.u_cmd), np.asarray(res.diverged)
    assert xs.shape[0] == us.shape[0] == divs.shape[0] == len(cases)
    n = int(0.5 / cfg.h)
    out = []
    for pre, x, u, div in zip(pres, xs, us, divs):
        sat = float(np.mean(np.abs(u[-n:]) >= pre.plant.u_max))
        out.append(((float(np.max(np.abs(x[-n:, 0]))) if np.all(np.isfinite(x)) else math.inf), bool(div), sat))
    return out


# the PID loops the simulator checks, by [sim] and sensor (one batch each): (preset, ω of a
# too-fast rigid-body PID, or None for the start)
DECAY_GROUPS = ((("default", None), ("soft", None), ("default", 45.0), ("soft", 20.0)),
                (("light", None), ("heavy", None)), (("realistic", None),))


def _pid_of(name, omega):
    pre = presets.get(name)
    return starts.pid_start(pre)[0] if omega is None else starts.pid_gains(starts.servo_of(pre), omega)


@pytest.fixture(scope="module")
def decay():
    """(name, ω or None) -> (the PID gains, _decays' verdict on them), one group at a time."""
    done = {}

    def get(name, omega=None):
        if (name, omega) not in done:
            group = next(g for g in DECAY_GROUPS if (name, omega) in g)
            cases = [(n, _pid_of(n, w)) for n, w in group]
            for key, (_, p), v in zip(group, cases, _decays([(n, p) for n, p in cases])):
                done[key] = (p, v)
        return done[(name, omega)]

    return get


@pytest.mark.parametrize("name", SERVOS)
def test_pid_start_is_stable_with_margin_checked_independently(name, decay):
    pre = presets.get(name)
    p, info = starts.pid_start(pre)
    m = info["margins"]
    assert info["verified"] and m["stable"] and m["ms"] <= starts.PID_MS_MAX
    assert p.kv == pytest.approx(pre.model.b_m + pre.model.b_l) and p.ka == pytest.approx(pre.model.J_m + pre.model.J_l)
    sv, sens = starts.servo_of(pre), starts.sensing_of(pre)
    rho = float(np.max(np.abs(np.linalg.eigvals(_closed_loop_matrix(sv, sens, p)))))
    assert rho < 1.0 and rho == pytest.approx(m["rho"], rel=1e-9)
    # the simulator agrees: the offset dies out (to within a few encoder counts where quantised)
    q, (tail, div, sat) = decay(name)
    assert _eq(q, p)
    counts = pre.sensor.encoder_counts_load
    assert not div and sat == 0.0 and tail < max(0.01 * 0.05, 10 * 2 * math.pi / counts if counts else 0.0)


@pytest.mark.parametrize("name,omega", [("default", 45.0), ("soft", 20.0)])
def test_too_fast_pid_is_rejected_and_does_diverge(name, omega, decay):
    """A rigid-body PID above what the two-mass loop allows (here: the non-collocated derivative
    violates SPEC §1's b_l + ρ²b_m > ρ·k_d): the check rejects it, and the simulator shows why."""
    pre = presets.get(name)
    sv, sens = starts.servo_of(pre), starts.sensing_of(pre)
    p = starts.pid_gains(sv, omega)
    rho_m = sv.J_l / sv.J_m
    assert sv.b_l + rho_m ** 2 * sv.b_m < rho_m * p.kd  # SPEC §1's condition fails
    chk = starts.pid_check(sv, sens, p)
    assert not chk["ok"] and not chk["stable"]
    rho = float(np.max(np.abs(np.linalg.eigvals(_closed_loop_matrix(sv, sens, p)))))
    assert rho > 1.0
    q, (tail, div, sat) = decay(name, omega)
    assert _eq(q, p)
    assert div or sat > 0.3 or tail > 0.01
    # and the start for the same servo is below it and passes
    _, info = starts.pid_start(pre)
    assert info["omega"] < omega and info["verified"]


def test_pid_info_names_the_binding_cap():
    _, d = starts.pid_start(presets.get("default"))
    assert d["bound"] == "anti-resonance" and d["omega"] == pytest.approx(math.sqrt(1000 / 0.2) / 4)
    _, s = starts.pid_start(presets.get("soft"))
    assert s["bound"] == "discrete margins" and s["omega"] < s["caps"]["anti-resonance"]
    _, r = starts.pid_start(presets.get("realistic"))
    assert {"speed estimate", "delay"} <= set(r["caps"])
    _, h = starts.pid_start(presets.get("default"), 0.5)
    assert h["omega"] == pytest.approx(0.5 * d["omega"]) and h["verified"]


# ----------------------------------------------------------------------------- closed loop, every servo

def _cases(pre, n_seeds=2, horizon=4.0):
    """Family references (5 families × n_seeds), scaled to the servo: the acceleration its torque
    delivers, (u_max/J)/(30 N·m/0.21 kg·m²), relative to the paper servo's for which the families
    are sized (the acceleration part of families.servo_limits; these cases predate it and are kept, so
    that the start verdicts stay the ones measured)."""
    refs = [families.generate(range(5), families.FAMILIES, seed, horizon, pre.ramp)[0] for seed in range(n_seeds)]
    refs = _cat(refs)
    s = (pre.plant.u_max / (pre.model.J_m + pre.model.J_l)) / (30.0 / 0.21)
    return refs._replace(amp=refs.amp * s, chirp_amp=refs.chirp_amp * s, move_dx=refs.move_dx * s,
                         offset=refs.offset * s)


def _cat(trees_):
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *trees_)


def _run(pres, controller, cands_of, horizon=4.0):
    """(diverged, worst saturated share) per candidate of every servo of ``pres``: the servos' start
    candidates × their family cases in one batch (candidate, plant, reference, funnel and sensor seed
    per run), so that servos of one [sim] config share one compiled program. ``cands_of``: the
    candidates per servo; returns one (div (P,), sat (P,)) pair per servo."""
    cfgs, parts, sizes = set(), [], []
    for pre, cands in zip(pres, cands_of):
        refs = _cases(pre, horizon=horizon)
        n, P = len(refs.offset), len(cands)
        rep = lambda xs: jax.tree_util.tree_map(
            lambda *v: np.stack([np.repeat(np.asarray(x)[None], n, 0) for x in v]).reshape((-1,) + np.shape(v[0])), *xs)
        params = rep([c[1] for c in cands])
        spec = rep([eval_spec(controller, c[1], pre.spec) for c in cands])
        refb = jax.tree_util.tree_map(lambda x: np.tile(np.asarray(x), (P,) + (1,) * (np.ndim(x) - 1)), refs)
        plant = rep([pre.plant] * P)
        cfg = pre.sim.replace(gain_form=cands[0][2], horizon=horizon, transient=2.0, record=False)
        sens = None if cfg.sensor.ideal else run_sensors(pre.sensor_params(), np.tile(np.arange(n), P))
        cfgs.add(cfg)
        parts.append((params, plant, refb, spec, sens))
        sizes.append((P, n))
    assert len(cfgs) == 1, cfgs  # one [sim] (h, substeps, sensor structure): one program
    params, plant, refb, spec = (_cat([pt[i] for pt in parts]) for i in range(4))
    sens = None if parts[0][4] is None else _cat([pt[4] for pt in parts])
    res = rollout.batch_rollout(controller, cfgs.pop(), params, plant, refb, spec, axes=(0, 0, 0, 0, 0), sensor=sens)
    div_all, sat_all = np.asarray(res.metrics["diverged"]), np.asarray(res.metrics["saturated_share"])
    assert div_all.shape == (sum(P * n for P, n in sizes),)
    out, i = [], 0
    for P, n in sizes:
        d = div_all[i:i + P * n].reshape(P, n)
        s = sat_all[i:i + P * n].reshape(P, n)
        out.append((d.any(axis=1), np.nanmax(np.where(d, 1.0, s), axis=1)))
        i += P * n
    return out


# servos with the same [sim] (substeps 2 / 4): each group × sensor × controller is one program
GROUPS = {"default": ("default", "soft"), "soft": ("default", "soft"), "light": ("light", "heavy"),
          "heavy": ("light", "heavy")}


def _with_sensor(name, sensor):
    pre = presets.get(name)
    return pre.replace(sensor=presets.get("realistic").sensor) if sensor == "realistic" else pre


@pytest.fixture(scope="module")
def start_runs():
    """(name, sensor) -> {controller: (candidates, diverged, saturated share)}, computed once per
    group of servos and sensor (a test run alone computes its own group only)."""
    done = {}

    def get(name, sensor):
        if (name, sensor) not in done:
            group = GROUPS[name]
            pres = [_with_sensor(g, sensor) for g in group]
            for c in ("anfc", "anc", "pid"):
                cands_of = [starts.model_starts(pre, c) for pre in pres]
                for g, cands, (div, sat) in zip(group, cands_of, _run(pres, c, cands_of)):
                    done.setdefault((g, sensor), {})[c] = (cands, div, sat)
        return done[(name, sensor)]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("sensor", ["exact", "realistic"])
@pytest.mark.parametrize("name", ["default", "light", "heavy", "soft"])
def test_starts_run_without_divergence_or_saturation(name, sensor, start_runs):
    runs = start_runs(name, sensor)
    for c in ("anfc", "anc", "pid"):
        cands, div, sat = runs[c]
        assert len(div) == len(sat) == len(cands)
        best = int(np.argmin(sat + div))  # the engine's choice among the scales: here, the least saturated
        info = cands[best][3]
        if c != "pid" and not info["gap_ok"]:
            # the DSC start says that its motor loops cannot hold the motor inside a backlash gap at
            # this sensor (delay and speed estimate cap c3·c4 far below k/J_m): and indeed they do not
            assert name in ("light", "heavy") and sensor == "realistic" and info["gap_margin"] < 0.2
            assert div.all() or (sat > 0.01).all()
            continue
        assert not div[best] and sat[best] == 0.0, (c, cands[best][0], div, sat)
