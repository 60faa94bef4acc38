"""Fit plant parameters to a recording: Adam (optax), then Levenberg-Marquardt; standard errors,
correlations and identifiability flags from the Gauss-Newton Hessian; held-out prediction.

Stages (``FitOptions.stages``):

1. ``adam``: optax Adam on the global vector g = (θ, offset), with the segments' state
   corrections D eliminated (variable projection): before every gradient each D_s takes one
   Gauss-Newton step of its own 4×4 problem, so the gradient in g is that of the loss minimised
   over the initial states (to first order). Robust from a start that is off by a factor of a few;
   the best iterate is kept.
2. ``lm``: Levenberg-Marquardt on (g, D) jointly, with the block-arrow Schur complement of
   ``gn.py``; quadratic convergence near the optimum, where Adam only creeps.
3. ``lbfgs`` (optional instead of ``lm``): optax L-BFGS on the same variable-projection loss.

Residual scales: the sensor's angle resolution (quantum²/12 + noise²) to start; after the first
stage every channel's scale is re-estimated from its residuals (1.4826·MAD), so that channels
are weighted by how well the model can fit them, and the Huber threshold (1.345 scales) separates
outliers from the bulk.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..config import fields
from ..sim import sensor as sensor_mod
from . import gn, model
from .data import Recording
from .excite import band

STAGES = ("adam", "lm", "lbfgs")
OPTIONS = {"--segment": fields.number("> 0", "s"), "--holdout": fields.number("in (0, 0.9)"),
           "--stages": fields.choice(STAGES), "--adam-steps": fields.integer(">= 0"),
           "--lm-iters": fields.integer(">= 0"), "--lbfgs-iters": fields.integer(">= 0"),
           "--box": fields.number("> 1"), "--delay": fields.integer(">= 0", "samples")}
FLAG_REL_SE = 0.10  # a parameter whose relative standard error exceeds this is flagged
SEGMENT_PERIODS = 12  # default segment: this many periods of the model's resonance ...
SEGMENT_MAX = 0.25  # s, ... at most this long
BOUND_TANH = 0.95
MAX_STEP = 1.0  # largest change of a log parameter in one LM iteration  # |tanh(θ/B)| above this: the parameter sits at its box bound (flagged)


@dataclasses.dataclass(frozen=True)
class FitOptions:
    fit: tuple = model.FIT_DEFAULT  # fitted [plant] fields
    segment: Optional[float] = None  # s, multiple-shooting segment (None: ``auto_segment`` of the preset's model)
    holdout: float = 0.2  # share of the record at its end kept for the held-out prediction
    stages: tuple = ("lm",)  # ``anfc identify``'s default (Adam first only from a start far off)
    adam_steps: int = 150
    adam_lr: float = 0.03  # per step, in log-parameter units
    lm_iters: int = 40
    lbfgs_iters: int = 60
    box: float = 10.0  # each parameter within [start/box, start·box]
    delay: Optional[int] = None  # samples between a logged command and its torque (None: the preset's)
    use_speeds: Optional[bool] = None  # None: use the recording's speeds where it has them
    start: Optional[dict] = None  # start values (default: the preset's [model] and [plant])
    progress: bool = True

    def check(self) -> "FitOptions":
        """The options checked by their ``OPTIONS`` rules (config/fields); ValueError naming the option."""
        if self.segment is not None:
            OPTIONS["--segment"].check("--segment", self.segment)
        OPTIONS["--holdout"].check("--holdout", self.holdout)
        if not self.stages:
            raise ValueError("--stages must name at least one stage")
        for s in self.stages:
            OPTIONS["--stages"].check("--stages", s)
        for name in ("adam_steps", "lm_iters", "lbfgs_iters"):
            opt = f"--{name.replace('_', '-')}"
            OPTIONS[opt].check(opt, getattr(self, name))
        OPTIONS["--box"].check("--box", self.box)
        if self.delay is not None:
            OPTIONS["--delay"].check("--delay", self.delay)
        return self


@dataclasses.dataclass
class Problem:
    """A recording prepared for the fit (train and held-out segments, scales, the model's setup)."""

    setup: model.Setup
    sp: Any  # SensorParams of the speed estimator (or None)
    train: model.Segments
    test: model.Segments
    sc: model.Scales
    rec: Recording
    u_applied: np.ndarray
    delay: int
    n_train: int  # samples of the training part


def _speed_config(preset, rec: Recording, use_speeds):
    """(SensorConfig, SensorParams) of the speed residuals, or (None, None) for angles only."""
    use = rec.has_speeds if use_speeds is None else bool(use_speeds)
    if use and not rec.has_speeds:
        raise ValueError("--use-speeds: the recording has no columns omega_m, omega_l")
    if not use:
        return None, None
    return sensor_mod.SensorConfig(speed=preset.sensor.speed), preset.sensor_params()


def angle_scale(preset) -> np.ndarray:
    """(σ_l, σ_m), rad: the encoder quantum's uniform error (q²/12) and the noise, per shaft."""
    s = preset.sensor
    q = lambda c: (2 * math.pi / c) ** 2 / 12 if c else 0.0
    return np.sqrt([q(s.encoder_counts_load) + s.noise_load ** 2, q(s.encoder_counts_motor) + s.noise_motor ** 2]) + 1e-7


def _estimator_gain(scfg, sp, h) -> float:
    """std of the speed estimate per unit std of white angle noise (the estimator's noise gain)."""
    if scfg.speed == "exact":
        return 1.0 / h
    n = 4000
    th = np.random.default_rng(0).normal(size=(n, 2))
    rec = Recording(np.arange(n) * h, np.zeros(n), th[:, 1], th[:, 0])
    from .record import estimate_speeds

    wm, _ = estimate_speeds(rec, scfg, sp)
    return float(np.std(wm[200:]))


def auto_segment(model_params, h: float) -> float:
    """s: SEGMENT_PERIODS periods of the model's resonance, at most SEGMENT_MAX and at least 20 samples.

    Longer segments carry more of the slow dynamics per initial state, but a lightly damped
    resonance makes each segment's own initial-state problem non-convex over many periods (measured
    on ``heavy``, 160 Hz: 0.25 s segments left held-out segments in local minima of their initial
    motor speed, 75 ms segments none)."""
    return max(min(SEGMENT_MAX, SEGMENT_PERIODS / band(model_params, h).f_r), 20 * h)


def prepare(preset, rec: Recording, opt: FitOptions) -> Problem:
    """Check the record against the preset's band and cut it into train and held-out segments."""
    opt.check()
    h = rec.h
    b = band(preset.model, h)
    if rec.duration < b.min_duration:
        raise ValueError(f"{rec.source}: column 't' row {len(rec.t)}: the record is {rec.duration:.4g} s long, "
                         f"shorter than the {b.min_duration:.4g} s that the band of preset {preset.name!r} needs "
                         f"({4} periods of its slow reversal f_s = {b.f_s:.3g} Hz; see anfc excite)")
    L = int(round((auto_segment(preset.model, h) if opt.segment is None else opt.segment) / h))
    if L < 10:
        raise ValueError(f"--segment {opt.segment!r} s is fewer than 10 samples of h = {h:g} s")
    n = len(rec.t)
    n_train = int(round((1 - opt.holdout) * n))
    if n_train // L < 2 or (n - n_train) // L < 1:
        raise ValueError(f"{rec.source}: the record of {n} samples is too short for segments of {L} samples "
                         f"(--segment) with a held-out share of {opt.holdout:g}")
    delay = preset.sensor.delay if opt.delay is None else opt.delay
    space = model.Space.of(preset, opt.fit, opt.box, opt.start)
    substeps = preset.sim.substeps * max(1, int(round(h / preset.sim.h)))
    scfg, sp = _speed_config(preset, rec, opt.use_speeds)
    ua = model.applied_torque(rec.u, delay, float(preset.plant.u_max))
    train = model.make_segments(rec, ua, L, 0, n_train, scfg, sp)
    test = model.make_segments(rec, ua, L, n_train, n, scfg, sp)
    setup = model.Setup(space, h, substeps, space.structure(), scfg, train.U.shape[0])
    sig = angle_scale(preset)
    gain = _estimator_gain(scfg, sp, h) if scfg is not None else 1.0 / h
    sc = model.Scales(jnp.asarray(sig), jnp.asarray(sig * gain),
                      jnp.asarray([sig[0], sig[0] / h, sig[1], sig[1] / h]), float(sig[1]))
    return Problem(setup, sp, train, test, sc, rec, ua, delay, n_train)


# ----------------------------------------------------------------------------------- pieces

def _jit(setup, name, fn, static=()):
    key = (name, setup)
    if key not in gn._CACHE:
        gn._CACHE[key] = jax.jit(fn, static_argnums=static)
    return gn._CACHE[key]


class Eval:
    """Residuals of one fixed model on any segments: the fit's global vector ``g``, or a given
    ``plant`` with an encoder ``offset`` (the truth of a simulated recording). Both run the same
    compiled programs (``gn.residuals_pl``, ``gn.jvp_pl``: the plant is a traced argument), and a
    set of fewer segments than the training set is padded to it (``gn.padded``): one residual and
    one state-JVP program per setup and segment length."""

    def __init__(self, pb: "Problem", g=None, plant=None, offset: float = 0.0):
        self.pb, self.g, self.plant, self.offset = pb, g, plant, float(offset)

    def _model(self, sc):
        if self.plant is None:
            return gn._plant_fn(self.pb.setup.space)(self.g, sc.offset)
        return gn.as_plant(self.plant), jnp.asarray(self.offset, dtype=jnp.float64)

    def _res(self, D, seg, sc):
        return gn.residuals_pl(self.pb.setup, *self._model(sc), D, seg, sc, self.pb.sp)

    def _jvp(self, D, seg, sc):
        return gn.jvp_pl(self.pb.setup, *self._model(sc), D, seg, sc, self.pb.sp)

    def res(self, D, seg, sc=None):
        return self._res(D, seg, self.pb.sc if sc is None else sc)

    def cost(self, D, seg, sc=None) -> float:
        v = float(jnp.sum(model.huber(self.res(D, seg, sc))))
        return v if math.isfinite(v) else math.inf

    def seg_costs(self, D, seg, sc=None) -> np.ndarray:
        """(S,) Σ Huber per segment (non-finite -> inf)."""
        v = np.asarray(jnp.sum(model.huber(self.res(D, seg, sc)), axis=(1, 2)))
        return np.where(np.isfinite(v), v, np.inf)

    def _normal_d(self, D, seg, sc=None):
        r = self.res(D, seg, sc)
        S, L, C = r.shape
        B = jnp.moveaxis(self._jvp(D, seg, self.pb.sc if sc is None else sc), 0, -1).reshape(S, L * C, 4)
        return _state_normal(B, r.reshape(S, L * C))

    def solve_states(self, D, seg, sc=None, iters: int = 3, lam0: float = 1e-4, grow: bool = False):
        """D minimising the loss of this model at fixed parameters: Levenberg-Marquardt on every
        segment's own 4×4 problem, each segment with its own damping, a step kept only where it
        lowers that segment's loss. Friction (tanh(ω/ω_c)) and backlash make these small problems
        nonlinear enough that plain Gauss-Newton steps can overshoot, and a lightly damped resonance
        makes them non-convex over many periods: ``grow`` solves on the first L/8, L/4, L/2 samples
        first (each horizon starting where the shorter one ended), then on all L. A set of fewer
        segments than the training set runs padded to it (``gn.padded``), the padding never stepped
        and left out of the costs."""
        S = int(D.shape[0])
        D, seg, _ = gn.padded(self.pb.setup, D, seg)
        D = self._solve(D, seg, S, sc, iters, lam0, grow)
        return D if D.shape[0] == S else D[:S]

    def _solve(self, D, seg, S, sc, iters, lam0, grow):
        if grow and seg.full:
            L = seg.U.shape[1]
            for n in (L // 8, L // 4, L // 2):
                if n >= 8:
                    D = self._solve(D, seg.with_horizon(n), S, sc, iters, lam0, False)
        pad = int(D.shape[0]) - S  # the padding: damping lam0, steps never kept
        c = self.seg_costs(D, seg, sc)[:S]
        lam = np.full(c.shape, lam0)
        for _ in range(iters):
            H, b = self._normal_d(D, seg, sc)
            dD = _lm_d(H, b, jnp.asarray(np.concatenate([lam, np.full(pad, lam0)])))
            c_new = self.seg_costs(D + dD, seg, sc)[:S]
            ok = c_new < c
            gain = float(np.sum(np.where(ok, c - c_new, 0.0)))
            D = jnp.where(jnp.asarray(np.concatenate([ok, np.zeros(pad, bool)]))[:, None], D + dD, D)
            c = np.where(ok, c_new, c)
            lam = np.where(ok, np.maximum(lam / 3, 1e-9), lam * 8)
            if gain <= 1e-10 * float(np.sum(c)) and (ok.any() or np.all(lam > 1e8)):
                break
        return D


@jax.jit
def _state_normal(B, r):
    w = model.huber_weights(r)
    return jnp.einsum("sri,srj->sij", B, B * w[..., None]), jnp.einsum("sri,sr->si", B, w * r)


@jax.jit
def _lm_d(H, b, lam):
    Hd = H + lam[:, None, None] * jax.vmap(lambda m: jnp.diag(jnp.diag(m)))(H) \
        + 1e-12 * jax.vmap(lambda m: jnp.trace(m) * jnp.eye(4) + 1e-300)(H)
    return -jnp.linalg.solve(Hd, b[..., None])[..., 0]


def cost(pb: "Problem", g, D, seg=None) -> float:
    """Σ Huber of the normalised residuals of the training segments (or ``seg``)."""
    return Eval(pb, g).cost(D, pb.train if seg is None else seg)


def solve_states(pb, g, D, seg=None, iters: int = 3):
    return Eval(pb, g).solve_states(D, pb.train if seg is None else seg, iters=iters)


def grad_g(pb: Problem, g, D):
    setup = pb.setup
    f = _jit(setup, "grad", jax.value_and_grad(lambda g, D, seg, sc, sp: model.loss(setup, g, D, seg, sc, sp)))
    v, gr = f(g, D, pb.train, pb.sc, pb.sp)
    return float(v), gr


def rescale(pb: Problem, g, D) -> model.Scales:
    """Channel scales re-estimated from the residuals (1.4826·MAD, floored at a tenth of the sensor's)."""
    r = np.asarray(gn._residual_fn(pb.setup)(g, D, pb.train, pb.sc, pb.sp))
    scale = np.concatenate([np.asarray(pb.sc.theta), np.asarray(pb.sc.omega)])[:r.shape[-1]]
    raw = r.reshape(-1, r.shape[-1]) * scale
    mad = 1.4826 * np.median(np.abs(raw - np.median(raw, axis=0)), axis=0)
    new = np.maximum(mad, 0.1 * scale)
    th = new[:2]
    om = new[2:4] if r.shape[-1] == 4 else np.asarray(pb.sc.omega)
    return pb.sc._replace(theta=jnp.asarray(th), omega=jnp.asarray(om))


# ----------------------------------------------------------------------------------- stages

def _bar(total, desc, on):
    if not on:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="it", file=sys.stderr, leave=False)


def adam_stage(pb: Problem, g, D, opt: FitOptions, log):
    import optax  # here, not at the top: ``anfc``'s parser reads FitOptions and imports no optax

    tx = optax.chain(optax.zero_nans(), optax.adam(optax.cosine_decay_schedule(opt.adam_lr, opt.adam_steps)))
    state = tx.init(g)
    best = (cost(pb, g, D), g, D)
    n_res = pb.train.Y.size * (2 if pb.setup.speed_cfg is not None else 1)
    bar = _bar(opt.adam_steps, "identify: adam", opt.progress)
    for i in range(opt.adam_steps):
        D = Eval(pb, g).solve_states(D, pb.train, iters=1)
        v, gr = grad_g(pb, g, D)
        c = v * n_res
        if math.isfinite(c) and c < best[0]:
            best = (c, g, D)
        upd, state = tx.update(gr, state, g)
        g = optax.apply_updates(g, upd)
        if bar:
            bar.update(1)
            bar.set_postfix(loss=f"{v:.4g}")
    if bar:
        bar.close()
    c, g, D = best
    log(f"adam: {opt.adam_steps} steps, cost {c:.6g}")
    return g, D


def lm_stage(pb: Problem, g, D, opt: FitOptions, log, lam: float = 1e-3):
    """Levenberg-Marquardt on (g, D) over a growing horizon: the segments' first L/8, L/4, L/2
    samples, then all L (each horizon's states first extended from the previous one). A short
    horizon makes the problem nearly one of matching accelerations, with few local minima; the
    full horizon then adds the slow dynamics (measured on ``light`` from a guess off by 1.5–2.5×:
    the full horizon alone ended with b_l on its bound and k 16 % off, the growing one recovered
    every parameter)."""
    L = pb.train.U.shape[1]
    horizons = [n for n in (L // 8, L // 4, L // 2) if n >= 8] + [L]
    total = 0
    for n in horizons:
        seg = pb.train.with_horizon(n)
        if n > horizons[0]:
            D = Eval(pb, g).solve_states(D, seg, iters=8)
        g, D, it, c, lam = _lm(pb, g, D, seg, opt.lm_iters, 1e-7 if n == L else 1e-4, lam, opt.progress, n)
        log(f"lm: horizon {n} samples: {it} iterations, cost {c:.6g}, λ {lam:.2g}")
        total += it
    log(f"lm: {total} iterations over horizons {horizons} samples, cost {c:.6g}")
    return g, D


def _lm(pb: Problem, g, D, seg, iters: int, tol: float, lam: float, progress: bool, n: int):
    ev = Eval(pb, g)
    c = ev.cost(D, seg)
    bar = _bar(iters, f"identify: lm, horizon {n}", progress)
    step = _jit(None, "lm_step", gn.lm_step)
    it = 0
    for it in range(1, iters + 1):
        ne = gn.normal_equations(pb.setup, g, D, seg, pb.sc, pb.sp)
        accepted = False
        c_new = c
        for _ in range(12):
            dg, dD = step(ne, lam)
            # trust region: at most a factor e per iteration on any parameter (a long step can throw a
            # parameter onto its bound, where dp/dθ ≈ 0 and it stays)
            big = float(jnp.max(jnp.abs(dg[:-1])))
            if big > MAX_STEP:
                dg, dD = dg * (MAX_STEP / big), dD * (MAX_STEP / big)
            ev.g = g + dg
            c_new = ev.cost(D + dD, seg)
            if c_new < c:
                accepted = True
                break
            lam *= 4.0
        if bar:
            bar.update(1)
            bar.set_postfix(cost=f"{min(c, c_new):.6g}", lam=f"{lam:.1e}")
        if not accepted:
            break
        rel = (c - c_new) / max(c, 1e-300)
        g, D, c = g + dg, D + dD, c_new
        lam = max(lam / 3.0, 1e-9)
        if rel < tol:
            break
    if bar:
        bar.close()
    return g, D, it, c, lam


def lbfgs_stage(pb: Problem, g, D, opt: FitOptions, log):
    """optax L-BFGS on the variable-projection loss (D re-solved at every evaluation)."""
    import optax

    holder = {"D": D}

    def value(gg):
        holder["D"] = solve_states(pb, gg, holder["D"], iters=1)
        return grad_g(pb, gg, holder["D"])

    tx = optax.lbfgs()
    state = tx.init(g)
    bar = _bar(opt.lbfgs_iters, "identify: lbfgs", opt.progress)
    v, gr = value(g)
    for _ in range(opt.lbfgs_iters):
        upd, state = tx.update(gr, state, g, value=v, grad=gr,
                               value_fn=lambda gg: value(gg)[0])
        g = optax.apply_updates(g, upd)
        v, gr = value(g)
        if bar:
            bar.update(1)
            bar.set_postfix(loss=f"{v:.6g}")
    if bar:
        bar.close()
    log(f"lbfgs: {opt.lbfgs_iters} iterations, loss {v:.6g}")
    return g, holder["D"]


# ----------------------------------------------------------------------------------- result

@dataclasses.dataclass
class FitResult:
    names: tuple
    values: dict  # fitted parameter values (and "offset")
    start: dict
    se: dict  # standard errors (GN Hessian × the residuals' correlation time)
    se_white: dict  # standard errors for white residuals (GN Hessian alone)
    corr: np.ndarray  # (n+1, n+1) correlations of (parameters, offset)
    flags: dict  # name -> reason it is not determined by the data
    channels: dict  # fit per channel, train and held-out
    g: Any
    D: Any
    sc: model.Scales
    wall_s: float
    tau: float  # integrated autocorrelation time of the residuals (samples)
    cost: float


def covariance(pb: Problem, g, D):
    """(cov of g, s², τ): σ̂²·H_red⁻¹ of the Schur-reduced Gauss-Newton matrix, with σ̂² = Σw r²/(N − p)
    and the integrated autocorrelation time τ of the residuals (correlated residuals carry less
    information than their count says; se = √(τ·diag))."""
    ne = gn.normal_equations(pb.setup, g, D, pb.train, pb.sc, pb.sp)
    H, _, _ = gn.reduced(ne, 0.0)
    H = 0.5 * (np.asarray(H) + np.asarray(H).T)
    p = g.shape[0] + 4 * D.shape[0]
    s2 = float(ne.wr2) / max(int(ne.n_res) - p, 1)
    cov = s2 * np.linalg.pinv(H, rcond=1e-15, hermitian=True)
    r = np.asarray(gn._residual_fn(pb.setup)(g, D, pb.train, pb.sc, pb.sp))
    return cov, s2, _autocorr_time(r)


def _autocorr_time(r: np.ndarray, max_lag: int = 100) -> float:
    """1 + 2·Σρ_k over lags until ρ drops below 0.05 (per channel, within segments; the mean of the channels)."""
    S, L, C = r.shape
    taus = []
    for c in range(C):
        x = r[:, :, c] - r[:, :, c].mean()
        var = np.mean(x * x)
        if var <= 0:
            continue
        t = 1.0
        for k in range(1, min(max_lag, L - 1)):
            rho = np.mean(x[:, k:] * x[:, :-k]) / var
            if rho < 0.05:
                break
            t += 2 * rho
        taus.append(t)
    return float(np.mean(taus)) if taus else 1.0


def channel_fit(ev: Eval, D, seg) -> dict:
    """RMS of the residuals (rad, rad/s) and NRMSE fit (%) per channel of ``seg``."""
    pb = ev.pb
    r = np.asarray(ev.res(D, seg))
    scale = np.concatenate([np.asarray(pb.sc.theta), np.asarray(pb.sc.omega)])[:r.shape[-1]]
    raw = r * scale
    meas = [seg.Y[..., 0], seg.Y[..., 1]] + ([seg.V[..., 0], seg.V[..., 1]] if seg.V is not None else [])
    names = ["theta_l", "theta_m", "omega_l", "omega_m"][:r.shape[-1]]
    out = {}
    for i, n in enumerate(names):
        e = raw[..., i]
        # NRMSE with each segment's own mean, pooled: 100·(1 − ‖e‖/‖y − ȳ_s‖)
        dev = meas[i] - meas[i].mean(axis=1, keepdims=True)
        out[n] = {"rms": float(np.sqrt(np.mean(e * e))),
                  "fit_pct": float(100 * (1 - np.linalg.norm(e) / max(np.linalg.norm(dev), 1e-300)))}
    return out


def heldout(ev: Eval, seg=None) -> dict:
    """Per channel on the held-out segments, the model frozen: {"fitted_states": the segments'
    initial states fitted (4 numbers each), "measured_states": started from the measured angles and
    the zero-phase speed estimate, nothing fitted}."""
    seg = ev.pb.test if seg is None else seg
    D0 = jnp.zeros((seg.X0.shape[0], 4))
    D = ev.solve_states(D0, seg, iters=8, grow=True)
    return {"fitted_states": channel_fit(ev, D, seg), "measured_states": channel_fit(ev, D0, seg)}


def solve(pb: Problem, opt: FitOptions, log=None) -> FitResult:
    """The fit of a prepared problem (``prepare``). ``log``: a function taking a line."""
    log = log or (lambda s: None)
    t0 = time.time()
    space = pb.setup.space
    g = jnp.zeros(space.n + 1)
    D = Eval(pb, g).solve_states(jnp.zeros((pb.train.X0.shape[0], 4)), pb.train, iters=8, grow=True)
    for i, stage in enumerate(opt.stages):
        if stage == "adam" and opt.adam_steps:
            g, D = adam_stage(pb, g, D, opt, log)
        elif stage == "lm" and opt.lm_iters:
            g, D = lm_stage(pb, g, D, opt, log)
        elif stage == "lbfgs" and opt.lbfgs_iters:
            g, D = lbfgs_stage(pb, g, D, opt, log)
        if i == 0:  # channel scales from the residuals of the first stage's fit
            pb.sc = rescale(pb, g, D)  # D and the offset are in units of sc.state, sc.offset: unchanged
            D = solve_states(pb, g, D, iters=10)
    c = cost(pb, g, D)
    cov, s2, tau = covariance(pb, g, D)
    vals = np.asarray(space.values(g[:-1]))
    dv = np.asarray(space.dvalues(g[:-1]))
    names = space.names
    se_w = np.sqrt(np.maximum(np.diag(cov), 0))
    jac = np.concatenate([dv, [pb.sc.offset]])
    se_white = dict(zip((*names, "offset"), (jac * se_w).tolist()))
    se = {k: v * math.sqrt(tau) for k, v in se_white.items()}
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov / np.outer(d, d)
    values = dict(zip(names, vals.tolist()))
    values["offset"] = float(g[-1]) * pb.sc.offset
    share = space.bound_share(g[:-1])
    flags = {}
    for i, n in enumerate(names):
        up = float(g[i]) > 0
        if share[i] > BOUND_TANH:
            flags[n] = (f"at the {'upper' if up else 'lower'} bound of its box ({vals[i]:.3g}, started at "
                        f"{space.p0[i]:.4g}): " + ("≈ 0 in these data, or not determined by them" if not up and n in
                                                  model.CAN_BE_ZERO else "not determined by the data, or the start is far off"))
        elif se[n] > FLAG_REL_SE * abs(vals[i]):
            j = int(np.argmax(np.where(np.arange(len(names)) == i, 0, np.abs(corr[i, :len(names)]))))
            flags[n] = (f"relative standard error {se[n] / abs(vals[i]):.2g} > {FLAG_REL_SE:g}: the data do not "
                        f"determine it (largest correlation {corr[i, j]:+.3f} with {names[j]})")
    ev = Eval(pb, g)
    channels = {"train": channel_fit(ev, D, pb.train), "heldout": heldout(ev)}
    return FitResult(names, values, {f: space.p0[i] for i, f in enumerate(names)}, se, se_white, corr, flags,
                     channels, g, D, pb.sc, time.time() - t0, tau, c)


def run(preset, rec: Recording, opt: FitOptions = FitOptions(), log=None) -> tuple[FitResult, Problem]:
    """``prepare`` then ``solve``."""
    pb = prepare(preset, rec, opt)
    return solve(pb, opt, log), pb
