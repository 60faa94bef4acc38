"""Model-based starting gains for every controller, for any servo (issue 15).

Every start reads only the preset's nominal ``[model]`` (J_m, J_l, b_m, b_l, k and the shaft
damping c_s where the model has it), the torque limit ``plant.u_max``, the sample time
``sim.h``, the sensor (speed estimate, its bandwidth, the delay, the encoder counts) and the
tracking specification F1. Nothing else of ``[plant]``: the truth is what the starts must work
on, not what they may know. (Γ, σ, the reservoir and the recovery settings are carried over
from the preset's ``[anfc]`` / ``[esn]`` tables as cascade.py does; they are not designed here.)
The rules and their measured effect are in docs/starts.md; in short:

* PID (``pid_start``): a rigid-body PID with the rigid feed-forward (kv = b_m + b_l,
  ka = J_m + J_l), its three closed-loop poles at −ω on the rigid body, ω below the caps
  (anti-resonance, sample rate, speed estimate, delay, torque at the tolerance edge), then
  the largest ω (with a derivative filter τ_d·ω from a short grid) whose *discrete* closed
  loop on the *two-mass* model (torque at the motor, load-angle and load-speed feedback,
  c_s, zero-order hold, the sensor's delay and linear speed estimate) is stable with a
  sensitivity peak Ms <= ``PID_MS_MAX`` and keeps half the resonance's own damping.
* ANFC/ANC (``cascade_start``): cascade.py's structure (surface gains c_i = 3ω_i, funnel
  widths handed inwards, fast CTDs) with ω from the sample time, the delay and speed
  estimate (speed loops) or the delay (angle loops), the encoder resolution, the
  anti-resonance, the torque limit, and the motor loops at least as stiff as the model's
  shaft (c3·c4·J_m >= k, the backlash-gap rule); inner funnels at least as wide as the
  error whose correction asks the paper servo's share of u_max. ANC gets the *matched*
  design (``builtins.matched_anc``). At scale 1 on ``default`` it is today's cascade exactly.

All functions are pure NumPy and cheap (no rollout); ``model_starts`` gives the candidates at
several bandwidth scales, with one pytree structure, for one vmapped scoring call.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from anfc_jax.sim import controllers
from anfc_jax.sim import sensor as sensor_mod
from anfc_jax.sim.params import PIDParams

from . import cascade

SCALES = (1.0, 0.7, 0.5, 0.35, 0.25)  # bandwidth scales of model_starts, 1 first


# ----------------------------------------------------------------------------- what a start may read

class Servo(NamedTuple):
    """The quantities a start may use: the nominal model, u_max, h."""

    J_m: float  # kg·m², motor inertia
    J_l: float  # kg·m², load inertia
    b_m: float  # N·m·s/rad
    b_l: float  # N·m·s/rad
    k: float  # N·m/rad, shaft stiffness
    c_s: float  # N·m·s/rad, shaft damping (0 where the model has none)
    u_max: float  # N·m, torque limit
    h: float  # s, control sample time

    @property
    def J(self) -> float:  # kg·m², rigid-body inertia
        return self.J_m + self.J_l

    @property
    def B(self) -> float:  # N·m·s/rad, rigid-body damping
        return self.b_m + self.b_l

    @property
    def omega_a(self) -> float:  # rad/s, anti-resonance √(k/J_l)
        return math.sqrt(self.k / self.J_l)

    @property
    def omega_r(self) -> float:  # rad/s, resonance √(k(1/J_l + 1/J_m))
        return math.sqrt(self.k * (1.0 / self.J_l + 1.0 / self.J_m))


class Sensing(NamedTuple):
    """The parts of the sensor a linear loop can model: speed estimate and delay."""

    speed: str  # sensor.SPEED_ESTIMATES
    speed_tau: float  # s, "filter" time constant
    observer_bw: float  # rad/s, "observer" bandwidth
    delay: int  # samples of computation delay
    counts_load: float  # encoder counts per revolution (0 = exact)
    counts_motor: float


def servo_of(preset) -> Servo:
    m = preset.model
    return Servo(float(m.J_m), float(m.J_l), float(m.b_m), float(m.b_l), float(m.k),
                 float(getattr(m, "c_s", 0.0)), float(preset.plant.u_max), float(preset.sim.h))


def sensing_of(preset) -> Sensing:
    cfg, p = sensor_mod.from_spec(preset.sensor)
    return Sensing(cfg.speed, float(p.speed_tau), float(p.observer_bw), int(cfg.delay),
                   float(p.counts_load), float(p.counts_motor))



# ----------------------------------------------------------------------------- linear discrete loops

def _expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small dense matrices)."""
    norm = float(np.max(np.sum(np.abs(M), axis=1))) if M.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    A = M / (2.0 ** s)
    E, term = np.eye(len(M)), np.eye(len(M))
    for i in range(1, 20):
        term = term @ A / i
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def zoh(A: np.ndarray, B: np.ndarray, h: float):
    """(Ad, Bd) of ẋ = Ax + Bu with u held over each sample of length h."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = _expm(M * h)
    return E[:n, :n], E[:n, n:]


def two_mass(sv: Servo):
    """Continuous (A, B) of the linear two-mass model, x = [θl, ωl, θm, ωm], torque at the motor."""
    k, c = sv.k, sv.c_s
    A = np.array([[0.0, 1.0, 0.0, 0.0],
                  [-k / sv.J_l, -(sv.b_l + c) / sv.J_l, k / sv.J_l, c / sv.J_l],
                  [0.0, 0.0, 0.0, 1.0],
                  [k / sv.J_m, c / sv.J_m, -k / sv.J_m, -(sv.b_m + c) / sv.J_m]])
    B = np.array([[0.0], [0.0], [0.0], [1.0 / sv.J_m]])
    return A, B


class Loop(NamedTuple):
    """A discrete loop broken at the controller's output: X⁺ = A X + B v, u = C X (v = u closes it)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray


def pid_loop(Ac, Bc, shaft: int, h: float, sens: Sensing, kp: float, kd: float, ki: float = 0.0,
            tau_d: float = 0.0) -> Loop:
    """The loop of u = −kp·θ̂ − ki·∫θ̂ − kd·ω̂_f on the measured shaft (angle state ``shaft``, speed
    state ``shaft + 1``) of the plant (Ac, Bc) at zero reference, as the simulator runs it:
    measurement at t_k (sensor.measure: exact / difference / filter / observer speed), the PID law
    of controllers/pid.py (backward-Euler derivative filter, integrator updated after use), the
    command delayed by ``sens.delay`` samples, zero-order hold over h. Quantisation and noise are
    not linear and are left out."""
    Ad, Bd = zoh(Ac, Bc, h)
    n = len(Ad)
    d = int(sens.delay)
    kind = sens.speed
    n_s = {"exact": 0, "difference": 1, "filter": 2, "observer": 2}[kind]
    filt = tau_d > 0
    integ = ki != 0
    n_c = int(integ) + int(filt)
    N = n + d + n_s + n_c
    i_buf, i_s, i_c = n, n + d, n + d + n_s
    A = np.zeros((N, N))
    E = np.eye(N)
    th = E[shaft]  # measured angle θ_k (row over X_k)
    # speed estimate ω̂_k and the sensor memory at k+1
    if kind == "exact":
        w = E[shaft + 1]
    elif kind == "difference":
        w = (th - E[i_s]) / h
        A[i_s] = th
    elif kind == "filter":
        a = math.exp(-h / sens.speed_tau)
        w = a * E[i_s + 1] + (1.0 - a) * (th - E[i_s]) / h
        A[i_s], A[i_s + 1] = th, w
    else:
        p = math.exp(-sens.observer_bw * h)
        al, be = 1.0 - p * p, (1.0 - p) ** 2
        pred = E[i_s] + h * E[i_s + 1]
        r = th - pred
        A[i_s] = pred + al * r
        w = E[i_s + 1] + (be / h) * r
        A[i_s + 1] = w
    # PID with e = −θ̂, ė = −ω̂
    ed = -w
    if filt:
        i_f = i_c + int(integ)
        ef = E[i_f] + h / (tau_d + h) * (ed - E[i_f])
        A[i_f] = ef
    else:
        ef = ed
    u = kp * (-th) + kd * ef
    if integ:
        u = u + ki * E[i_c]
        A[i_c] = E[i_c] + h * (-th)
    # actuation: delay line, then the plant
    B = np.zeros((N, 1))
    if d:
        u_app = E[i_buf]
        for j in range(d - 1):
            A[i_buf + j] = E[i_buf + j + 1]
        B[i_buf + d - 1, 0] = 1.0
    else:
        u_app = None
    A[:n] += Ad @ E[:n]
    if u_app is None:
        B[:n] += Bd
    else:
        A[:n] += Bd @ u_app[None, :]
    return Loop(A, B, u[None, :])


class Margins(NamedTuple):
    stable: bool
    rho: float  # spectral radius of the closed loop
    ms: float  # sensitivity peak max|1/(1 − L)| at the controller output
    gm: float  # upward gain margin (factor; inf if none)
    gm_down: float  # downward gain margin (the loop also needs gain > this; 0 if none)
    pm: float  # phase margin, degrees (inf if |L| never crosses 1)
    zeta_min: float  # smallest damping ratio of the closed-loop poles (ln z/h)


def margins(loop: Loop, h: float, n_freq: int = 2000, extra_freqs=None) -> Margins:
    """Stability and robustness of a loop broken at the controller's output (v = u closes it)."""
    Acl = loop.A + loop.B @ loop.C
    z = np.linalg.eigvals(Acl)
    rho = float(np.max(np.abs(z)))
    zz = z[np.abs(z) > 1e-12]
    s = np.log(zz.astype(complex)) / h
    zeta = -s.real / np.maximum(np.abs(s), 1e-300)
    w = np.geomspace(1e-3 / h, math.pi / h, n_freq)
    if extra_freqs is not None:
        w = np.sort(np.concatenate([w, [f for f in extra_freqs if 0 < f < math.pi / h]]))
    Nn = len(loop.A)
    Z = np.exp(1j * w * h)[:, None, None] * np.eye(Nn)[None] - loop.A[None]
    L = (loop.C[None] @ np.linalg.solve(Z, np.broadcast_to(loop.B, (len(w),) + loop.B.shape)))[:, 0, 0]
    ms = float(np.max(1.0 / np.maximum(np.abs(1.0 - L), 1e-300)))
    # loop gain -L (negative-feedback convention): the loop stays stable for gain factors in
    # (gm_down, gm) where the phase crosses ±180° (gm_down > 0 for a conditionally stable loop)
    G = -L
    ph = np.angle(G)
    gm, gm_down = math.inf, 0.0
    for i in np.nonzero(np.sign(ph[:-1]) != np.sign(ph[1:]))[0]:
        if abs(ph[i]) > 1.5 and abs(ph[i + 1]) > 1.5:  # a crossing of ±180°
            g = 1.0 / max(abs(G[i]), 1e-300)
            if g > 1.0:
                gm = min(gm, g)
            else:
                gm_down = max(gm_down, g)
    mag = np.abs(G)
    pm = math.inf
    for i in np.nonzero((mag[:-1] - 1.0) * (mag[1:] - 1.0) < 0)[0]:
        pm = min(pm, 180.0 - abs(math.degrees(ph[i])))  # angular distance to −180°
    return Margins(bool(rho < 1.0), rho, ms, float(gm), float(gm_down), float(pm),
                   float(np.min(zeta)) if zeta.size else 1.0)


def resonance_damping(sv: Servo) -> float:
    """Damping ratio of the two-mass model's oscillatory mode (1 if it has none)."""
    ev = np.linalg.eigvals(two_mass(sv)[0])
    osc = ev[np.abs(ev.imag) > 1e-9]
    return float(np.min(-osc.real / np.abs(osc))) if osc.size else 1.0


# ----------------------------------------------------------------------------- PID

PID_MS_MAX = 2.0  # sensitivity peak at the plant input: gain margin >= 2, phase margin >= 29°
PID_ZETA_SHARE = 0.5  # closed-loop poles keep at least this share of the resonance's own damping
PID_TAU_GRID = (0.0, 0.1, 0.2, 0.3)  # derivative filter tau_d·ω tried at each bandwidth
PID_STEP = 0.9  # bandwidth decrement of the search below the caps
PID_STEPS = 60  # down to 0.9⁶⁰ ≈ 0.002 of the smallest cap
PID_NOISE_SHARE = 0.01  # a count flip of a differenced load speed moves the torque by <= 1 % of u_max


def pid_gains(sv: Servo, omega: float, tau_d: float = 0.0) -> PIDParams:
    """Rigid-body PID: (J s³ + (B + kd) s² + kp s + ki) = J (s + ω)³, with the rigid feed-forward."""
    J, B = sv.J, sv.B
    return PIDParams(kp=3.0 * J * omega ** 2, ki=J * omega ** 3, kd=max(3.0 * J * omega - B, 0.0),
                     kv=B, ka=J, tau_d=float(tau_d))


def pid_caps(sv: Servo, sens: Sensing, phiinf1: float) -> dict:
    """Upper bounds on the PID bandwidth ω (rad/s), by name."""
    caps = {"anti-resonance": sv.omega_a / 4.0,  # the rigid-body model holds to (ω/ω_a)² ≈ 6 %
            "sample": 0.05 / sv.h,  # ω·h <= 0.05: > 120 samples per closed-loop period
            # kp·φ∞1 <= u_max/2: an error at the tolerance edge asks at most half the torque
            "torque": math.sqrt(sv.u_max / (2.0 * 3.0 * sv.J * phiinf1))}
    if sens.speed == "observer":
        caps["speed estimate"] = sens.observer_bw / 10.0
    elif sens.speed == "filter":
        caps["speed estimate"] = 0.1 / sens.speed_tau
    if sens.delay:
        caps["delay"] = 0.05 / (sens.delay * sv.h)  # <= 3° of phase at ω
    return caps


def pid_check(sv: Servo, sens: Sensing, p: PIDParams) -> dict:
    """Margins of a PID on the linear discrete two-mass loop, and whether they pass."""
    Ac, Bc = two_mass(sv)
    loop = pid_loop(Ac, Bc, 0, sv.h, sens, float(p.kp), float(p.kd), float(p.ki), float(p.tau_d))
    m = margins(loop, sv.h, extra_freqs=(sv.omega_a, sv.omega_r))
    zeta_req = PID_ZETA_SHARE * resonance_damping(sv)
    ok = m.stable and m.ms <= PID_MS_MAX and m.zeta_min >= zeta_req
    return {"ok": bool(ok), "stable": m.stable, "rho": m.rho, "ms": m.ms, "gm": m.gm, "gm_down": m.gm_down,
            "pm_deg": m.pm,
            "zeta_min": m.zeta_min, "zeta_required": zeta_req}


def _tau_floor(sv: Servo, sens: Sensing, kd: float) -> float:
    """Derivative filter a differenced, quantised load speed needs (0 otherwise)."""
    if sens.speed != "difference" or sens.counts_load <= 0 or kd <= 0:
        return 0.0
    step = 2.0 * math.pi / sens.counts_load
    # a count flip changes ė by step/h; the filter passes h/(tau + h) of it at once
    return max(0.0, kd * step / (PID_NOISE_SHARE * sv.u_max) - sv.h)


def _pid_design(sv: Servo, sens: Sensing, omega: float):
    """The passing (params, check) of largest ω' <= ω, searching down by PID_STEP; else the last tried."""
    last = None
    for j in range(PID_STEPS + 1):
        w = omega * PID_STEP ** j
        best = None
        for tw in PID_TAU_GRID:
            p = pid_gains(sv, w, tw / w)
            floor = _tau_floor(sv, sens, float(p.kd))
            if p.tau_d < floor:
                if tw != PID_TAU_GRID[-1]:
                    continue
                p = p._replace(tau_d=floor)
            chk = pid_check(sv, sens, p)
            if chk["ok"] and (best is None or chk["ms"] < best[1]["ms"]):
                best = (p, chk)
            last = (p, chk)
        if best is not None:
            return best[0], best[1], w
    return last[0], last[1], omega * PID_STEP ** PID_STEPS


def pid_start(preset, scale: float = 1.0):
    """(PIDParams, info): the model-based PID start at ``scale`` × the verified bandwidth.

    info: the bandwidth ω (rad/s), the caps and the one that bound, the margins of the discrete
    two-mass loop (``verified`` says whether they pass) and the rigid-body feed-forward.
    """
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale!r}")
    sv, sens = servo_of(preset), sensing_of(preset)
    phi1 = float(np.asarray(preset.spec.phiinf)[0])
    caps = pid_caps(sv, sens, phi1)
    bound = min(caps, key=caps.get)
    p1, chk1, w1 = _pid_design(sv, sens, caps[bound])
    if scale == 1.0:
        p, chk, w = p1, chk1, w1
    else:
        tw = float(p1.tau_d) * w1
        p = pid_gains(sv, w1 * scale, tw / (w1 * scale))
        p = p._replace(tau_d=max(float(p.tau_d), _tau_floor(sv, sens, float(p.kd))))
        chk, w = pid_check(sv, sens, p), w1 * scale
        if not chk["ok"]:  # a slower PID is not always a stabler one on a two-mass plant
            p, chk, w = _pid_design(sv, sens, w)
    info = {"controller": "pid", "scale": float(scale), "omega": float(w), "omega_scale1": float(w1),
            "caps": {k: float(v) for k, v in caps.items()},
            "bound": bound if w1 >= caps[bound] * (1 - 1e-12) else "discrete margins",
            "tau_d": float(p.tau_d), "verified": chk["ok"], "margins": chk,
            "omega_a": sv.omega_a, "omega_r": sv.omega_r}
    return PIDParams(*(float(v) for v in p)), info


# ----------------------------------------------------------------------------- DSC cascade

OMEGA4_H = 0.4  # ω4·h at the sample-rate limit (c4·h = 1.2: the paper servo's design, cascade.py)
PHASE_SPEED = 1.74  # rad, phase lag a speed loop (2, 4) may take at its surface gain c: delay + estimate
PHASE_DELAY_ANGLE = 0.4  # rad, delay phase c·d·h an angle loop (1, 3) may take
C3H_MAX = 4.0  # c3·h at most (the motor-angle loop acts on the encoder angle; measured up to 3.6)
GAP_MARGIN = 1.0  # c3·c4·J_m >= GAP_MARGIN·k: the motor loops at least as stiff as the model's shaft
ANTI_RES = 60.0 / math.sqrt(1000.0 / 0.2)  # ω2 <= 0.849·ω_a (the paper servo sits on it: ω2 = 60)
TORQUE_EDGE = 2.5  # J·c1·c2·φ∞1 <= 2.5·u_max (the paper servo: 2.12)
COUNT_SHARE = 0.005  # a count flip of an encoder moves the DSC torque by at most 0.5 % of u_max
LAM_H = tuple(cascade.LAM_REF)  # CTD λ at h = 1 ms, scaled with 1 ms/h (λ1, λ2 ∝ 1/h; λ3, λ4 ∝ 1/h²)


def _estimate_phase(sens: Sensing, c: float, h: float) -> float:
    """Phase lag (rad) of the speed estimate at frequency c, plus the delay and the hold's h/2."""
    lag = c * (sens.delay + 0.5) * h
    if sens.speed == "observer":
        lag += 2.0 * math.atan(c / sens.observer_bw)
    elif sens.speed == "filter":
        lag += math.atan(c * sens.speed_tau) + c * h / 2.0
    elif sens.speed == "difference":
        lag += c * h / 2.0
    return lag


def _count_gain(sens: Sensing, h: float) -> float:
    """Jump of the speed estimate per unit jump of the measured angle (1/s): its count sensitivity."""
    if sens.speed == "difference":
        return 1.0 / h
    if sens.speed == "filter":
        return (1.0 - math.exp(-h / sens.speed_tau)) / h
    if sens.speed == "observer":
        return (1.0 - math.exp(-sens.observer_bw * h)) ** 2 / h
    return 0.0


def _count_factor(inertia: float, c_angle: float, c_speed: float, g: float, counts: float, u_max: float) -> float:
    """Largest f <= 1 with inertia·f·c_speed·(f·c_angle + g)·Δ <= COUNT_SHARE·u_max (Δ = 2π/counts):
    the torque a count flip asks through a pair's angle path and its speed estimate."""
    if counts <= 0:
        return 1.0
    a = inertia * c_speed * c_angle * 2.0 * math.pi / counts
    b = inertia * c_speed * g * 2.0 * math.pi / counts
    cap = COUNT_SHARE * u_max
    if a + b <= cap:
        return 1.0
    return (-b + math.sqrt(b * b + 4.0 * a * cap)) / (2.0 * a)


def _max_gain(phase, budget: float, c_hi: float) -> float:
    """Largest c in (0, c_hi] with phase(c) <= budget (phase increasing in c), by bisection."""
    if phase(c_hi) <= budget:
        return c_hi
    lo, hi = 0.0, c_hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if phase(mid) <= budget else (lo, mid)
    return lo


def bandwidths(sv: Servo, sens: Sensing, phiinf1: float, scale: float = 1.0):
    """(ω (4,), notes) of the cascade at ``scale``, the rules of docs/starts.md in this order: the
    sample-rate design ω° = (0.4/h)·(0.05, 0.15, 0.375, 1); the speed loops' (2, 4) delay and
    speed-estimate phase budget and the angle loops' (1, 3) delay budget; the encoder counts; ω2
    below the anti-resonance; the outer loops' torque at the tolerance edge; the scale; then ω3
    raised until the motor loops are as stiff as the model's shaft (within the angle loop's caps)."""
    w0 = OMEGA4_H / sv.h * np.asarray(cascade.RATIOS)  # the sample-rate design
    notes = {}
    # speed loops (2: load, 4: motor) act on the speed estimate: delay + estimate phase budget
    c4 = _max_gain(lambda c: _estimate_phase(sens, c, sv.h), PHASE_SPEED, 3.0 * w0[3])
    s_speed = c4 / (3.0 * w0[3])
    # angle loops (1: load, 3: motor) act on the encoder angles: delay budget only
    c_delay = PHASE_DELAY_ANGLE / (sens.delay * sv.h) if sens.delay else math.inf
    s_angle = min(1.0, c_delay / (3.0 * w0[2]))
    w = w0 * np.array([s_angle, s_speed, s_angle, s_speed])
    notes["speed_loop_factor"], notes["angle_loop_factor"] = float(s_speed), float(s_angle)
    # quantisation: the torque a count flip asks, per pair (motor: J_m·c4·(c3 + g); load: J·c2·(c1 + g))
    g = _count_gain(sens, sv.h)
    f_m = _count_factor(sv.J_m, 3.0 * w[2], 3.0 * w[3], g, sens.counts_motor, sv.u_max)
    f_l = _count_factor(sv.J, 3.0 * w[0], 3.0 * w[1], g, sens.counts_load, sv.u_max)
    w *= np.array([f_l, f_l, f_m, f_m])
    notes["motor_count_factor"], notes["load_count_factor"] = float(f_m), float(f_l)
    # the load-speed loop stays below the anti-resonance
    w2_ar = ANTI_RES * sv.omega_a
    notes["anti_resonance_factor"] = float(min(1.0, w2_ar / w[1]))
    w[1] = min(w[1], w2_ar)
    # torque: the outer loops' response to a load-angle error at the tolerance edge
    demand = sv.J * 9.0 * w[0] * w[1] * phiinf1 / sv.u_max
    t = min(1.0, math.sqrt(TORQUE_EDGE / demand))
    notes["torque_edge_demand"], notes["torque_factor"] = float(demand), float(t)
    w[0] *= t
    w[1] *= t
    w = w * float(scale)
    # the motor loops hold the motor against the model's shaft stiffness inside a backlash gap:
    # c3·c4 >= GAP_MARGIN·k/J_m (raise ω3 up to the angle loop's limit)
    c3_max = min(C3H_MAX / sv.h, c_delay)
    if sens.counts_motor > 0:  # the count torque J_m·c4·(c3 + g)·Δ stays within COUNT_SHARE·u_max
        c3_max = min(c3_max, COUNT_SHARE * sv.u_max * sens.counts_motor / (2.0 * math.pi * sv.J_m * 3.0 * w[3]) - g)
    c3_max = max(c3_max, 3.0 * w[2])
    w3_gap = GAP_MARGIN * sv.k / sv.J_m / (9.0 * w[3])
    w[2] = max(w[2], min(w3_gap, c3_max / 3.0))
    notes["gap_margin"] = float(9.0 * w[2] * w[3] * sv.J_m / sv.k)
    notes["omega_m"] = math.sqrt(sv.k / sv.J_m)
    return w, notes


def _edge_torque(J: float, J_m: float, c) -> np.ndarray:
    """Torque per unit error (N·m per unit of e_i) that the linear law asks on surfaces 2..4:
    J·c2 (load speed, the whole body accelerated), J_m·c3·c4 (motor angle), J_m·c4 (motor speed)."""
    return np.array([J * c[1], J_m * c[2] * c[3], J_m * c[3]])


# the paper servo's funnel edges in units of u_max (2.52, 36, 8): an inner funnel is never narrower
# than the error at which its linear correction asks that much torque
_PAPER_W0 = 400.0 * np.asarray(cascade.RATIOS)
EDGE_KAPPA = tuple(_edge_torque(0.21, 0.01, 3.0 * _PAPER_W0) * np.array([2.0, 0.2, 20.0]) / 30.0)


def _funnels(sv: Servo, phiinf1: float, w):
    """(φ∞, floors active): cascade.py's widths at the sample-rate bandwidths (the error each loop
    hands inwards), each at least the error whose correction at the loops' own bandwidths ``w``
    asks EDGE_KAPPA_i·u_max."""
    w0 = OMEGA4_H / sv.h * np.asarray(cascade.RATIOS)
    floor = np.asarray(EDGE_KAPPA) * sv.u_max / _edge_torque(sv.J, sv.J_m, 3.0 * np.asarray(w))
    phi = np.zeros(4)
    phi[0] = phiinf1
    formula = [lambda: cascade.C_PHI[0] * w0[1] * phi[0],
               lambda: cascade.C_PHI[1] * sv.J_l * w0[2] * phi[1] / sv.k,
               lambda: cascade.C_PHI[2] * w0[3] * phi[2]]
    active = []
    for i in range(3):
        f = formula[i]()
        phi[i + 1] = max(f, floor[i])
        active.append(bool(floor[i] > f * (1 + 1e-9)))
    return phi, active


def _matched(p, own: bool):
    """ANC's matched gains from an ANFC design (builtins.matched_anc on a DSCParams, derived form)."""
    if own:
        return p
    phi = np.asarray(p.phiinf, float)
    f2 = np.array([phi[1] ** 2, phi[3] ** 2])
    return p._replace(k=np.asarray(p.k, float) / phi, gamma=np.asarray(p.gamma, float) / f2,
                      sigma=np.asarray(p.sigma, float) * f2)


def cascade_start(preset, controller: str, scale: float = 1.0):
    """(DSCParams, info): the model-based cascade of a DSC controller, derived gain form.

    ANFC: k_i = 3·ω_i·φ∞_i; ANC: the matched design (k_i/φ∞_i, Γ/φ∞², σ·φ∞², builtins.matched_anc).
    At scale 1 on ``default`` this is ``cascade.cascade_params(default, "anfc")``.
    """
    entry = controllers.get(controller)
    if not entry.dsc:
        raise ValueError(f"the cascade start is defined for the DSC controllers, not {controller!r}")
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale!r}")
    sv, sens = servo_of(preset), sensing_of(preset)
    spec = preset.spec
    phi1 = float(np.asarray(spec.phiinf)[0])
    w, notes = bandwidths(sv, sens, phi1, scale)
    phiinf, floors = _funnels(sv, phi1, w)
    # today's cascade where the start is today's (kept bit for bit: the paper-preset tuning result
    # depends on it): its widening inner funnels; everywhere else constant inner funnels (measured
    # better: the widening divides the start-up gains by 1 + 0.12/0.028 = 5.3, docs/starts.md)
    today = scale == 1.0 and not any(floors) and np.array_equal(w, cascade.bandwidths(preset.model, sv.h))
    phi0 = phiinf * (0.12 / 0.028 if today else 0.0)
    phi0[0] = float(np.asarray(spec.phi0)[0])
    base = controllers.get("anfc").from_preset(preset)  # ANFC's Γ, σ, ESN, model; ANC is matched below
    a = np.array(base.a, float)
    a[0] = float(np.asarray(spec.a)[0])
    s = 1e-3 / sv.h
    lam = np.tile(np.array([LAM_H[0] * s, LAM_H[1] * s, LAM_H[2] * s * s, LAM_H[3] * s * s]), (4, 1))
    p = base._replace(k=3.0 * w * phiinf, lam=lam, m=np.full(4, 0.5), phi0=phi0, phiinf=phiinf, a=a,
                      gamma=np.array(base.gamma, float), sigma=np.array(base.sigma, float))
    p = _matched(p, entry.own_funnel)
    info = {"controller": controller, "scale": float(scale), "omega": [float(x) for x in w],
            "surface_gain": [float(x) for x in 3.0 * w], "phiinf": [float(x) for x in phiinf],
            "funnel_floor_active": floors, "widening_inner_funnels": bool(today),
            "omega_a": sv.omega_a, "omega_r": sv.omega_r, **notes,
            "gap_ok": notes["gap_margin"] >= GAP_MARGIN * (1 - 1e-9)}
    return p, info


def model_starts(preset, controller: str, scales=SCALES):
    """[(name, params, gain_form, info)]: the start at each bandwidth scale, one pytree structure
    (they stack for one vmapped scoring call). Where the DSC start at scale 1 is today's cascade
    (widening inner funnels), its constant-funnel twin "model@1/const" follows it."""
    out = []
    dsc = controllers.get(controller).dsc
    for s in scales:
        if dsc:
            p, info = cascade_start(preset, controller, s)
            out.append((f"model@{s:g}", p, "derived", info))
            if info["widening_inner_funnels"]:
                phi0 = np.array(p.phi0, float)
                phi0[1:] = 0.0
                out.append((f"model@{s:g}/const", p._replace(phi0=phi0), "derived",
                            {**info, "widening_inner_funnels": False}))
        else:
            p, info = pid_start(preset, s)
            out.append((f"model@{s:g}", p, preset.sim.gain_form, info))
    return out
