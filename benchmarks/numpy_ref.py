"""The ANFC / ANC closed loop written again in plain NumPy: the baseline a user would write.

Independent of ``anfc_jax`` (it imports only NumPy) and written from SPEC §1-5 and the
discrete loop of ``anfc_jax.rollout``: per sample t_k = k·h, reference x_d(t_k) and its
exact derivative, the DSC law with per-surface funnels and widen-and-relax, RK4 of the four
CTDs with their inputs held, one Euler step of the reservoir, the σ-modified weight update,
the torque limit, RK4 of the plant under zero-order hold, the divergence freeze and the
online metrics. Two ways of running it:

- ``run_loop``: a Python loop over runs, each a Python loop over time (what a user writes
  for one simulation, repeated);
- ``run_vectorised``: one Python loop over time, every quantity an array over the batch.

Both call the same ``simulate``; arrays are batch-major, shape (B, ...). Parameters are
taken as plain NumPy values (``to_numpy`` converts the project's NamedTuples) so that the
same numbers drive both implementations.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

SPOW_EPS = 1e-9


class Out(NamedTuple):
    x: np.ndarray  # (B, 4) final plant state
    metrics: dict  # per-run arrays (B,)
    traj: np.ndarray | None  # (T, B, 4) plant state at t_k (record=True only)
    u: np.ndarray | None  # (T, B) applied torque
    e: np.ndarray | None  # (T, B, 4) error surfaces


# the DSC law of SPEC §4 as printed: the switches added since (saturation compensation, exact reference
# feed-forward, adaptation gate, braking curve, inner floor; derivation §4b-4f) off. numpy_ref implements
# that law; the model's c_s and backlash (§4g) it mirrors.
PRINTED_LAW = {"aw": 0.0, "ff": 0.0, "adapt_gate": 0.0, "brake": 0.0, "inner_floor": 0.0, "brake_ahead": 0.0}


def implemented_law(params):
    """``params`` (the project's DSCParams) with the switches numpy_ref does not implement off; PID as it is."""
    if not hasattr(params, "ff"):
        return params
    return params._replace(**PRINTED_LAW)


def to_numpy(tree, dtype=np.float64):
    """NamedTuple of numbers/arrays (nested) -> same NamedTuple of NumPy arrays of dtype."""
    if hasattr(tree, "_fields"):
        return type(tree)(*[to_numpy(v, dtype) for v in tree])
    return np.asarray(tree, dtype=dtype)


# ----------------------------------------------------------------------------- reference

def reference(ref, t, chirp=True):
    """x_d(t) and ẋ_d(t) for a batch of references (fields (B, ...)), derivative by hand;
    ``chirp=False``: the chirp term left out (for references whose chirp amplitude is 0)."""
    two_pi = 2.0 * np.pi
    w = (two_pi * ref.freq) * t + ref.phase  # (B, 8)
    osc = np.sum(ref.amp * np.sin(w), axis=-1)
    dosc = np.sum(ref.amp * np.cos(w) * (two_pi * ref.freq), axis=-1)
    if chirp:
        k = (ref.chirp_f1 - ref.chirp_f0) / (2.0 * ref.chirp_T)
        wc = two_pi * (ref.chirp_f0 * t + k * t * t)
        osc = osc + ref.chirp_amp * np.sin(wc)
        dosc = dosc + ref.chirp_amp * np.cos(wc) * two_pi * (ref.chirp_f0 + 2.0 * k * t)
    s = np.clip((t - ref.move_t0) / ref.move_dur, 0.0, 1.0)
    moves = np.sum(ref.move_dx * s * s * s * (10.0 + s * (-15.0 + 6.0 * s)), axis=-1)
    dmoves = np.sum(ref.move_dx * 30.0 * s * s * (1.0 - s) * (1.0 - s) / ref.move_dur, axis=-1)
    T_r = ref.ramp
    inside = t < T_r
    safe = np.where(T_r > 0, T_r, 1.0)
    s = t / safe  # 7th-order smoothstep 35s⁴ − 84s⁵ + 70s⁶ − 20s⁷ and its derivative 140s³(1 − s)³/T_r
    ramp = np.where(inside, s ** 4 * (35.0 + s * (-84.0 + s * (70.0 - 20.0 * s))), 1.0)
    dramp = np.where(inside, 140.0 * (s * (1.0 - s)) ** 3 / safe, 0.0)
    return ref.offset + ramp * osc + moves, dramp * osc + ramp * dosc + dmoves


# ----------------------------------------------------------------------------- plant

GENERIC = (True, "blend", True, True)  # (Stribeck hump, backlash kind, disturbances, shaft damping): every term


def plant_rhs(x, u, t, p, structure=GENERIC):
    """ẋ of the two-inertia servo (SPEC §1, shaft damping of docs/derivation.md §1) for x (B, 4).

    ``structure`` = (stribeck, backlash, disturbance, shaft_damping) leaves out terms that are
    zero in every run, the work the JAX loop skips too (an honest competitor does the same
    work): no Stribeck hump (Fs = Fc), "smooth" / "hard" backlash only, no disturbances, no
    c_s·(x4 − x2) (a 3-tuple keeps it). Leaving it out is refused if some c_s != 0."""
    stribeck, backlash, disturbance, damping = (*structure, True)[:4]
    if not damping and np.any(np.asarray(getattr(p, "c_s", 0.0)) != 0):
        raise ValueError("plant_rhs: structure leaves out the shaft damping, but plant.c_s != 0")
    x1, x2, x3, x4 = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    d = x3 - x1
    smooth = lambda: d - p.alpha * np.tanh(0.5 * p.r * d)
    hard = lambda: d - np.clip(d, -p.alpha, p.alpha)
    f = smooth() if backlash == "smooth" else hard() if backlash == "hard" else \
        (1.0 - p.deadzone) * smooth() + p.deadzone * hard()
    Ts = p.k * f
    if damping:
        Ts = Ts + p.c_s * (x4 - x2)
    if stribeck:
        Tfl = (p.Fc_l + (p.Fs_l - p.Fc_l) * np.exp(-(x2 / p.omega_s) ** 2)) * np.tanh(x2 / p.omega_c)
        Tfm = (p.Fc_m + (p.Fs_m - p.Fc_m) * np.exp(-(x4 / p.omega_s) ** 2)) * np.tanh(x4 / p.omega_c)
    else:
        Tfl, Tfm = p.Fc_l * np.tanh(x2 / p.omega_c), p.Fc_m * np.tanh(x4 / p.omega_c)
    dx2, dx4 = -p.b_l * x2 + Ts - Tfl, u - p.b_m * x4 - Ts - Tfm
    if disturbance:
        dx2 = dx2 + (p.dl_const + p.dl_amp * np.sin(2.0 * np.pi * p.dl_freq * t) + p.dl_step * (t >= p.dl_t_step))
        dx4 = dx4 + (p.dm_const + p.dm_amp * np.sin(2.0 * np.pi * p.dm_freq * t) + p.dm_step * (t >= p.dm_t_step))
    out = np.empty_like(x)
    out[:, 0] = x2
    out[:, 1] = dx2 / p.J_l
    out[:, 2] = x4
    out[:, 3] = dx4 / p.J_m
    return out


def rk4(f, x, t, dt, n):
    for _ in range(n):
        k1 = f(x, t)
        k2 = f(x + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = f(x + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = f(x + dt * k3, t + dt)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        t = t + dt
    return x


# ----------------------------------------------------------------------------- CTD, ESN

def spow_pair(d, m, ctd_m=None):
    """(|d|^((m+1)/2)·sgn(d), |d|^m·sgn(d)), smoothed at the origin as SPEC §2 asks
    (d·(d² + ε²)^((p−1)/2)), from one log and one exp as the JAX loop computes them: with
    r = (d² + ε²)^((m−1)/4), d·r and d·r² (the same arithmetic, half the cost of two powers)."""
    q = d * d + SPOW_EPS * SPOW_EPS
    # ctd_m = 0.5 (static in the JAX loop too): r = q^(−1/8) from square roots
    r = 1.0 / np.sqrt(np.sqrt(np.sqrt(q))) if ctd_m == 0.5 else np.exp((0.25 * (m - 1.0)) * np.log(q))
    dr = d * r
    return dr, dr * r


def ctd_rhs(th, up, xr, lam, m, ctd_m=None):
    """Four CTDs at once: th, up, xr (B, 4); lam (4, 4) row = stage; m (4,)."""
    d = th - xr
    p_half, p_m = spow_pair(d, m, ctd_m)
    dth = up - lam[:, 0] * p_half - lam[:, 1] * d
    dup = -lam[:, 2] * p_m - lam[:, 3] * d
    return dth, dup


def ctd_step(th, up, xr, lam, m, h, n, ctd_m=None):
    dt = h / n
    for _ in range(n):
        a1, b1 = ctd_rhs(th, up, xr, lam, m, ctd_m)
        a2, b2 = ctd_rhs(th + 0.5 * dt * a1, up + 0.5 * dt * b1, xr, lam, m, ctd_m)
        a3, b3 = ctd_rhs(th + 0.5 * dt * a2, up + 0.5 * dt * b2, xr, lam, m, ctd_m)
        a4, b4 = ctd_rhs(th + dt * a3, up + dt * b3, xr, lam, m, ctd_m)
        th = th + (dt / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        up = up + (dt / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    return th, up


def esn_step(X, x, h, e):
    """Euler step of the reservoir X (B, N) driven by x (B, 4) (SPEC §5)."""
    s = np.stack([x[:, 0], x[:, 1], x[:, 2] - x[:, 0], x[:, 3]], axis=-1) * e.input_scale
    pre = e.input_gain * (s @ e.W_in_unit.T) + e.rho * (X @ e.W_unit.T)
    return X + h * e.C * (-e.leak * X + np.tanh(pre))


# ----------------------------------------------------------------------------- DSC law

def dsc_law(p, ups, Phi, W, beta, x, t, xd, h, funnel_on, recovery, gain_form):
    """The resolved DSC law (SPEC §4). Returns u, e (B,4), alphas (B,4), g2, g4, beta (B,4)."""
    x1, x2, x3, x4 = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    mdl = p.model
    if funnel_on:
        dec = p.phi0 * np.exp(-p.a * t)
        F, Fdot = dec + p.phiinf, -p.a * dec
        relax = np.exp(-h / p.rec_tau)
    betas = []

    def surface(i, e):
        if not funnel_on:
            betas.append(np.zeros_like(e))
            return -p.k[i] * e, e
        if recovery:
            b = np.maximum(np.maximum(beta[:, i] * relax, np.abs(e) / (1.0 - p.rec_eps) - F[i]), 0.0)
        else:
            b = np.zeros_like(e)
        betas.append(b)
        Fe = F[i] + b
        xi = 1.0 / (Fe - np.minimum(np.abs(e), (1.0 - p.rec_eps) * Fe))
        z = e * xi
        w = -p.k[i] * xi * z if gain_form == "paper" else -p.k[i] * z
        one_z = 1.0 + np.abs(z)
        return (z * Fdot[i] + w) / one_z, xi * one_z * z

    e1 = x1 - xd
    v1, _ = surface(0, e1)
    a1 = ups[:, 0] + v1
    e2 = x2 - a1
    v2, g2 = surface(1, e2)
    W1Phi = np.sum(W[:, 0] * Phi, axis=-1)
    W2Phi = np.sum(W[:, 1] * Phi, axis=-1)
    a2 = x1 + (mdl.J_l / mdl.k) * (v2 + ups[:, 1] - W1Phi) + (mdl.b_l / mdl.k) * x2
    damped = bool(np.any(mdl.c_s != 0))  # the model's shaft damping (left out where 0, as in the JAX loop)
    if damped:
        a2 = a2 - (mdl.c_s / mdl.k) * (x4 - x2)
    backlash = bool(np.any(mdl.alpha != 0))  # the model's backlash (derivation §4g; left out where 0, as in JAX)
    if backlash:  # twist y of the linear design -> y + α·tanh(y/w), w = 2/r − α·tanh 1
        w = 2.0 / mdl.r - mdl.alpha * np.tanh(1.0)
        y = a2 - x1
        a2 = x1 + (y + mdl.alpha * np.tanh(y / w))
    e3 = x3 - a2
    v3, _ = surface(2, e3)
    a3 = ups[:, 2] + v3
    e4 = x4 - a3
    v4, g4 = surface(3, e4)
    tw = x3 - x1
    if backlash:  # the model's smooth backlash f(Δ) = Δ − α·tanh(rΔ/2)
        tw = tw - mdl.alpha * np.tanh(0.5 * mdl.r * tw)
    u = mdl.J_m * (v4 + ups[:, 3] - W2Phi) + mdl.b_m * x4 + mdl.k * tw
    if damped:
        u = u + mdl.c_s * (x4 - x2)
    return (u, np.stack([e1, e2, e3, e4], -1), np.stack([xd, a1, a2, a3], -1), g2, g4,
            np.stack(betas, -1))


# ----------------------------------------------------------------------------- the loop

class _Metrics:
    """Online run metrics, the same definitions as anfc_jax.sim.metrics: statistics stop once
    diverged (the sample that diverges included), later samples count as violations, and a
    statistic with no live sample behind it is NaN."""

    def __init__(self, B, dtype):
        z = lambda *shape: np.zeros((B, *shape), dtype)
        self.n_live, self.n_after, self.s_e1sq, self.s_e1sq_after = z(), z(), z(), z()
        self.max_e1, self.max_e1_after, self.peak_u = z(), z(), z()
        self.viol, self.max_depth = z(4), z(4)
        self.t_div = np.full(B, np.inf, dtype)
        self.dtype = dtype

    def update(self, t, after, e, over, u, div_new):
        live = ~div_new
        lf = live.astype(self.dtype)
        after = after * lf
        e1 = e[:, 0]
        ae = np.abs(e1)
        self.n_live += lf
        self.n_after += after
        self.s_e1sq += lf * e1 * e1
        self.s_e1sq_after += after * e1 * e1
        self.max_e1 = np.maximum(self.max_e1, lf * ae)
        self.max_e1_after = np.maximum(self.max_e1_after, after * ae)
        self.viol += np.where(live[:, None], over >= 0.0, 1.0)
        self.max_depth = np.maximum(self.max_depth, lf[:, None] * np.maximum(over, 0.0))
        self.peak_u = np.maximum(self.peak_u, lf * np.abs(u))
        self.t_div = np.where(div_new & ~np.isfinite(self.t_div), t, self.t_div)

    def finish(self, n_steps) -> dict:
        live = lambda v: np.where(self.n_live > 0, v, np.nan)
        after = lambda v: np.where(self.n_after > 0, v, np.nan)
        return {"max_abs_e1": live(self.max_e1), "max_abs_e1_after": after(self.max_e1_after),
                "rms_e1": live(np.sqrt(self.s_e1sq / np.maximum(self.n_live, 1.0))),
                "rms_e1_after": after(np.sqrt(self.s_e1sq_after / np.maximum(self.n_after, 1.0))),
                "violation_fraction_per_surface": self.viol / n_steps,
                "max_violation_depth_per_surface": np.where(self.n_live[:, None] > 0, self.max_depth, np.nan),
                "peak_abs_u": live(self.peak_u), "diverged": np.isfinite(self.t_div), "t_diverged": self.t_div}


def simulate(p, plant, ref, spec, n_steps, h=1e-3, substeps=2, ctd_substeps=1, funnel_on=True,
             recovery=True, gain_form="derived", transient=2.0, div_bound=1e3, div_error=1.0,
             x0=None, record=False, dtype=np.float64, structure=GENERIC, chirp=True, ctd_m=None) -> Out:
    """Closed loop over n_steps samples for a batch of references (ref fields (B, ...)).

    ``structure`` (see ``plant_rhs``) and ``chirp`` (see ``reference``) leave out terms that
    are zero in every run, and ``ctd_m`` = 0.5 takes the CTD powers from square roots (see
    ``spow_pair``), as the narrowed JAX loop does."""
    B = np.shape(ref.amp)[0]
    x = np.zeros((B, 4), dtype) if x0 is None else np.broadcast_to(np.asarray(x0, dtype), (B, 4)).copy()
    N = p.esn.W_unit.shape[0]
    X = np.zeros((B, N), dtype)
    W = np.zeros((B, 2, N), dtype)
    beta0 = np.zeros((B, 4), dtype)
    xd, xdd = reference(ref, dtype(0.0), chirp)
    ups = np.zeros((B, 4), dtype)
    ups[:, 0] = xdd
    _, _, alphas, _, _, _ = dsc_law(p, ups, X, W, beta0, x, dtype(0.0), xd, h, funnel_on, recovery, gain_form)
    th, up, beta = alphas.copy(), ups.copy(), beta0
    div = np.zeros(B, bool)
    acc = _Metrics(B, dtype)
    traj, u_rec, e_rec = ([], [], []) if record else (None, None, None)
    u_max = plant.u_max
    for k in range(n_steps):
        t = dtype(k) * dtype(h)
        xd, xd_dot = reference(ref, t, chirp)
        Phi = X
        u_cmd, e, alphas, g2, g4, beta_new = dsc_law(p, up, Phi, W, beta, x, t, xd, h, funnel_on,
                                                     recovery, gain_form)
        th_new, up_new = ctd_step(th, up, alphas, p.lam, p.m, h, ctd_substeps, ctd_m)
        X_new = esn_step(X, x, h, p.esn)
        dW = np.stack([p.gamma[0] * (g2[:, None] * Phi - p.sigma[0] * W[:, 0]),
                       p.gamma[1] * (g4[:, None] * Phi - p.sigma[1] * W[:, 1])], axis=1)
        W_new = W + h * dW
        u = np.clip(u_cmd, -u_max, u_max)
        x_new = rk4(lambda xx, tt: plant_rhs(xx, u, tt, plant, structure), x, t, h / substeps, substeps)
        with np.errstate(invalid="ignore", over="ignore"):
            ok = (np.all(np.isfinite(x_new), -1) & np.all(np.isfinite(th_new), -1) & np.all(np.isfinite(up_new), -1)
                  & np.all(np.isfinite(X_new), -1) & np.all(np.isfinite(W_new), (-2, -1))
                  & np.all(np.isfinite(beta_new), -1) & np.isfinite(u_cmd)
                  & np.all(np.abs(x_new) < div_bound, -1) & (np.abs(x[:, 0] - xd) < div_error))
        div_new = div | ~ok
        if record:
            traj.append(x.copy())
        keep = div_new[:, None]
        x = np.where(keep, x, x_new)
        th = np.where(keep, th, th_new)
        up = np.where(keep, up, up_new)
        X = np.where(keep, X, X_new)
        W = np.where(keep[:, :, None], W, W_new)
        beta = np.where(keep, beta, beta_new)
        e = np.where(np.isfinite(e), e, 0.0)
        u = np.where(np.isfinite(u), u, 0.0)
        F = spec.phi0 * np.exp(-spec.a * t) + spec.phiinf
        acc.update(t, dtype(t >= transient), e, np.abs(e) - F, u, div_new)
        div = div_new
        if record:
            u_rec.append(u)
            e_rec.append(e)
    metrics = acc.finish(n_steps)
    if record:
        return Out(x, metrics, np.stack(traj), np.stack(u_rec), np.stack(e_rec))
    return Out(x, metrics, None, None, None)


def _take(ref, i):
    return type(ref)(*[np.asarray(v)[i:i + 1] for v in ref])


def run_vectorised(p, plant, ref, spec, n_steps, **kw) -> Out:
    """One loop over time, vectorised over the batch of references."""
    return simulate(p, plant, ref, spec, n_steps, **kw)


def run_loop(p, plant, ref, spec, n_steps, **kw) -> list:
    """A Python loop over runs, each a loop over time (batch 1)."""
    B = np.shape(ref.amp)[0]
    return [simulate(p, plant, _take(ref, i), spec, n_steps, **kw) for i in range(B)]
