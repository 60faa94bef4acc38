"""The fit's model: the project's own plant (``sim.plant.step``, RK4 under zero-order hold) on
segments of a recording, its parameters as a bounded log vector, and the residuals.

Parameters. The fitted ``[plant]`` fields (default ``FIT_DEFAULT``) are

    p_i = p0_i·exp(B·tanh(θ_i/B)),   B = ln(box)

so every p_i > 0 (the schema's ``> 0`` and ``>= 0`` ranges; a field that starts at 0 starts at a
small positive value instead), within [p0/box, p0·box], and p = p0 at θ = 0 with dp/dθ = p there.
A field that the schema allows to be 0 (b, α, F_c, c_s) may go down to p0/1e4 (B = ln 1e4 for
θ < 0; the map stays C² at θ = 0), so that a servo without, say, shaft damping is fitted as ≈ 0.
The backlash keeps its shape as α moves (r·α of the start, so r ≤ 2/α holds whenever it held at
the start), and a Stribeck level keeps its ratio F_s/F_c. Every other field is the preset's.

One more global parameter, ``offset`` (rad): the zero of the motor encoder relative to the load
encoder is arbitrary on a real servo (incremental encoders), so the model reads
θm_meas = θm + offset. Without it α would be read from the absolute twist even where the gap is
never crossed; with it α is determined only by crossing the gap (both contact sides seen).

Multiple shooting. The record is cut into S segments of L samples. Segment s starts from its own
state x0_s = X0_s + D_s·scale (X0_s from the measured angles and a zero-phase speed estimate, D_s
fitted with the parameters), so a long record never has to be simulated in one piece and an
error in one segment does not carry into the next. Residuals are angles (and speeds where the
recording has them, passed through the preset's speed estimator like the drive's) divided by
their scale σ, per sample of every segment.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..sim import plant as plant_mod
from ..sim import sensor as sensor_mod
from ..sim.params import PlantParams, PlantStructure

FIT_DEFAULT = ("J_m", "J_l", "b_m", "b_l", "k", "alpha", "Fc_m", "Fc_l", "c_s")
FITTABLE = FIT_DEFAULT
UNITS = {"J_m": "kg·m²", "J_l": "kg·m²", "b_m": "N·m·s/rad", "b_l": "N·m·s/rad", "k": "N·m/rad", "alpha": "rad",
         "Fc_m": "N·m", "Fc_l": "N·m", "c_s": "N·m·s/rad", "offset": "rad"}
MODEL_FIELDS = ("J_m", "J_l", "b_m", "b_l", "k", "c_s")  # the [model] table of a preset
CAN_BE_ZERO = ("b_m", "b_l", "alpha", "Fc_m", "Fc_l", "c_s")  # schema range ">= 0"
ZERO_BOX = 1e4  # how far below its start such a field may go (≈ 0 for the fit)


def start_values(preset, names) -> dict:
    """Where the fit starts: ``[model]`` for the fields it has, ``[plant]`` for α and the Coulomb
    levels; a field at 0 starts at a small positive value (ζ = 0.01 of the shaft mode for c_s,
    1 % of u_max for a Coulomb level, 1e-3 rad for α, 1 % of the other side for b)."""
    m, pl = preset.model, preset.plant
    v = {f: float(getattr(m, f)) if f in MODEL_FIELDS else float(getattr(pl, f)) for f in names}
    J_m, J_l, k = float(m.J_m), float(m.J_l), float(m.k)
    floor = {"c_s": 0.02 * math.sqrt(k * J_m * J_l / (J_m + J_l)), "alpha": 1e-3,
             "Fc_m": 0.01 * float(pl.u_max), "Fc_l": 0.01 * float(pl.u_max),
             "b_m": 0.01 * max(float(m.b_l), 1e-3), "b_l": 0.01 * max(float(m.b_m), 1e-3)}
    for f in names:
        if not v[f] > 0:
            v[f] = floor.get(f, 1e-6)
    return v


@dataclasses.dataclass(frozen=True)
class Space:
    """The map θ -> PlantParams (static: hashable, a jit argument)."""

    names: tuple  # fitted fields
    p0: tuple  # start values, > 0
    box: float  # each p_i within [p0/box, p0·box]
    base: PlantParams  # the fixed fields (the preset's plant)
    r_alpha: float  # r·α of the start: the backlash's shape, kept as α moves
    stribeck: tuple  # (F_s/F_c motor, load) of the start

    @property
    def n(self) -> int:
        return len(self.names)

    @classmethod
    def of(cls, preset, names=FIT_DEFAULT, box: float = 10.0, start: Optional[dict] = None) -> "Space":
        names = tuple(names)
        bad = [f for f in names if f not in FITTABLE]
        if bad:
            raise ValueError(f"--fit: {bad[0]!r} cannot be fitted; choose from {', '.join(FITTABLE)}")
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"--fit must name each field once, got {list(names)}")
        if not box > 1:
            raise ValueError(f"--box must be > 1, got {box!r}")
        sv = start_values(preset, names) if start is None else {f: float(start[f]) for f in names}
        pl = preset.plant
        base = pl._replace(**{f: sv[f] for f in names if f in pl._fields})
        ra = float(pl.r * pl.alpha) if pl.alpha > 0 else float(pl.r * sv.get("alpha", 1e-3))
        ratio = lambda fs, fc: float(fs / fc) if fc > 0 else 1.0
        return cls(names, tuple(sv[f] for f in names), float(box), base, ra,
                   (ratio(pl.Fs_m, pl.Fc_m), ratio(pl.Fs_l, pl.Fc_l)))

    def _B(self):
        """(B_lo, B_hi) per parameter: ln(box) above the start; below it ln(ZERO_BOX) for the fields
        the schema allows to be 0 (damping, backlash, friction), so that they can go to ≈ 0."""
        hi = math.log(self.box)
        lo = [math.log(max(self.box, ZERO_BOX)) if f in CAN_BE_ZERO else hi for f in self.names]
        return jnp.asarray(lo), hi

    def _log_ratio(self, theta):
        lo, hi = self._B()
        B = jnp.where(theta < 0, lo, hi)
        return B * jnp.tanh(theta / B), B

    def values(self, theta):
        """p(θ) (jnp, shape (n,))."""
        return jnp.asarray(self.p0) * jnp.exp(self._log_ratio(theta)[0])

    def dvalues(self, theta):
        """dp_i/dθ_i (the map is diagonal)."""
        z, B = self._log_ratio(theta)
        return self.values(theta) * (1.0 - (z / B) ** 2)

    def bound_share(self, theta) -> np.ndarray:
        """|tanh(θ/B)| per parameter: 1 at a bound of the box."""
        z, B = self._log_ratio(jnp.asarray(theta))
        return np.abs(np.asarray(z / B))

    def theta_of(self, values) -> np.ndarray:
        """θ of values p (inverse map; clipped just inside the box)."""
        lo, hi = (np.asarray(b) for b in self._B())
        lr = np.log(np.maximum(np.asarray(values, float), 1e-300) / np.asarray(self.p0))
        B = np.where(lr < 0, lo, hi)
        return B * np.arctanh(np.clip(lr / B, -1 + 1e-9, 1 - 1e-9))

    def plant(self, theta) -> PlantParams:
        p = self.values(theta)
        kw = {f: p[i] for i, f in enumerate(self.names)}
        if "alpha" in kw:
            kw["r"] = self.r_alpha / kw["alpha"]
        if "Fc_m" in kw:
            kw["Fs_m"] = self.stribeck[0] * kw["Fc_m"]
        if "Fc_l" in kw:
            kw["Fs_l"] = self.stribeck[1] * kw["Fc_l"]
        return self.base._replace(**kw)

    def structure(self) -> PlantStructure:
        """Static structure of every plant of this space (no disturbances in a fit)."""
        pl = self.base
        stribeck = bool(self.stribeck[0] != 1.0 or self.stribeck[1] != 1.0) if "Fc_m" in self.names or \
            "Fc_l" in self.names else plant_mod.structure_of(pl).stribeck
        st = plant_mod.structure_of(pl)
        return st._replace(stribeck=stribeck, disturbance=False,
                           shaft_damping=bool("c_s" in self.names or pl.c_s != 0))


class Segments(NamedTuple):
    """The record cut for multiple shooting (arrays with leading axis S = number of segments)."""

    start: np.ndarray  # (S,) index of each segment's first sample
    U: np.ndarray  # (S, L) N·m, torque applied over [t_k, t_k+1) (delay and limit applied)
    Y: np.ndarray  # (S, L, 2) rad, measured angles (θl, θm)
    V: Any  # (S, L, 2) rad/s, measured speeds (ω̂l, ω̂m), or None
    X0: np.ndarray  # (S, 4) initial-state guess [θl, ωl, θm, ωm]
    est0: Any  # speed estimator state at each segment start (SensorState, leading S), or None
    t0: np.ndarray  # (S,) s
    W: Any = None  # (S, L) weight of each sample's residuals (None: 1); a horizon mask, see ``with_horizon``

    def with_horizon(self, n: int) -> "Segments":
        """The segments with only their first n samples in the residuals (the rest weighted 0). The
        weights are always an array (ones for the full horizon), so that every horizon runs the same
        compiled program."""
        S, L = self.U.shape
        return self._replace(W=np.broadcast_to((np.arange(L) < n).astype(float), (S, L)).copy())

    @property
    def full(self) -> bool:
        return self.W is None or bool(np.all(np.asarray(self.W) == 1.0))


class Setup(NamedTuple):
    """Everything static of a fit (a jit argument: hashable)."""

    space: Space
    h: float
    substeps: int
    st: PlantStructure
    speed_cfg: Any  # SensorConfig of the speed estimator for the speed residuals, or None (angles only)
    n_seg: Optional[int] = None  # smaller segment sets are padded to this many (the training set's), see gn.padded


def applied_torque(u_cmd: np.ndarray, delay: int, u_max: float) -> np.ndarray:
    """The torque over [t_k, t_k+1): the command of sample k − delay (0 before), limited."""
    u = np.zeros_like(u_cmd)
    u[delay:] = u_cmd[:len(u_cmd) - delay] if delay else u_cmd
    return np.clip(u, -u_max, u_max)


def zero_phase_speed(theta: np.ndarray, h: float, half: int = 1) -> np.ndarray:
    """Speed from a centred least-squares line over 2·half + 1 samples (mirrored at the ends): no
    lag, for the segments' initial-state guesses. half = 1, the central difference, keeps 84 % of a
    160 Hz resonance at 1 kHz (a 7-sample line keeps almost none: initial motor speeds off by the
    resonance's amplitude, which left segments of ``heavy`` in local minima)."""
    n = len(theta)
    w = np.zeros(n)
    k = np.arange(-half, half + 1)
    pad = np.concatenate([theta[0] - (theta[1:half + 1][::-1] - theta[0]), theta,
                          theta[-1] + (theta[-1] - theta[-half - 1:-1][::-1])])
    for j in k:
        w += j * pad[half + j: half + j + n]
    return w / (h * np.sum(k * k))


def make_segments(rec, u_applied: np.ndarray, L: int, lo: int, hi: int, speed_cfg=None, speed_params=None) -> Segments:
    """Segments of L samples covering samples [lo, hi) of the recording (a partial last one dropped)."""
    S = (hi - lo) // L
    if S < 1:
        raise ValueError(f"the part [{lo}, {hi}) of the record is shorter than one segment of {L} samples")
    idx = lo + L * np.arange(S)
    take = lambda a: np.stack([a[i:i + L] for i in idx])
    Y = np.stack([take(rec.theta_l), take(rec.theta_m)], axis=-1)
    wl, wm = zero_phase_speed(rec.theta_l, rec.h), zero_phase_speed(rec.theta_m, rec.h)
    X0 = np.stack([rec.theta_l[idx], wl[idx], rec.theta_m[idx], wm[idx]], axis=-1)
    V, est0 = None, None
    if speed_cfg is not None:
        V = np.stack([take(rec.omega_l), take(rec.omega_m)], axis=-1)
        est0 = estimator_states(rec, speed_cfg, speed_params, idx)
    return Segments(idx, take(u_applied), Y, V, X0, est0, rec.t[idx], np.ones((S, L)))


def estimator_states(rec, scfg, sp, idx):
    """The speed estimator's memory just before each sample of ``idx``, run on the measured angles
    (so that the estimator seen by a segment's simulated angles starts where the drive's was)."""
    h = rec.h
    th = jnp.asarray(np.column_stack([rec.theta_l, rec.theta_m]))
    w0 = (th[1] - th[0]) / h
    x0 = jnp.stack([th[0, 0], w0[0], th[0, 1], w0[1]])
    states = _estimator_run(scfg, sp, th, x0, h)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[np.asarray(idx)], states)


def _estimator_run(scfg, sp, th, x0, h):
    fx = sensor_mod.fixed(scfg, sp, h)
    s0 = sensor_mod.init(scfg, sp, x0, h)

    def body(s, k):
        x = jnp.stack([th[k, 0], 0.0, th[k, 1], 0.0])
        s_new = sensor_mod.measure(scfg, sp, s, x, k, h, fx)[1]
        return s_new, s  # the memory before sample k

    return jax.lax.scan(body, s0, jnp.arange(th.shape[0]))[1]


def simulate_segment(setup: Setup, pl: PlantParams, x0, U, est0=None, sp=None):
    """(angles (L, 2), speeds (L, 2) as the estimator reads them or None, final state (4,)) of one
    segment of plant ``pl`` from x0 under the applied torques U (L,)."""
    h, n, st = setup.h, setup.substeps, setup.st
    scfg = setup.speed_cfg
    fx = sensor_mod.fixed(scfg, sp, h) if scfg is not None and scfg.speed != "exact" else None

    def body(carry, u):
        x, s = carry
        if scfg is None:
            w = None
        elif scfg.speed == "exact":
            w = jnp.stack([x[1], x[3]])
        else:
            xm, s = sensor_mod.measure(scfg, sp, s, x, 0, h, fx)
            w = jnp.stack([xm[1], xm[3]])
        out = (jnp.stack([x[0], x[2]]), w)
        return (plant_mod.step(x, u, 0.0, h, n, pl, None, st), s), out

    (xe, _), (ang, w) = jax.lax.scan(body, (x0, est0), U)
    return ang, w, xe


class Scales(NamedTuple):
    theta: Any  # (2,) rad, residual scale of (θl, θm)
    omega: Any  # (2,) rad/s, residual scale of (ω̂l, ω̂m)
    state: Any  # (4,) units of one D_s entry: [θl, ωl, θm, ωm]
    offset: float  # rad per unit of the offset parameter


def residuals(setup: Setup, g, D, seg: Segments, sc: Scales, sp=None):
    """Normalised residuals (S, L, C), C = 2 (angles) or 4 (angles, speeds), and the final states.

    ``g`` = (θ (n,), offset unit): the global vector; ``D`` (S, 4) the segments' state corrections.
    """
    return residuals_of(setup, setup.space.plant(g[:-1]), g[-1] * sc.offset, D, seg, sc, sp)


def residuals_of(setup: Setup, pl: PlantParams, off, D, seg: Segments, sc: Scales, sp=None):
    """``residuals`` of a given plant and encoder offset (rad): e.g. the truth of a simulated record."""
    x0 = jnp.asarray(seg.X0) + D * sc.state
    sim = jax.vmap(lambda x, u, e: simulate_segment(setup, pl, x, u, e, sp),
                   in_axes=(0, 0, 0 if seg.est0 is not None else None))
    ang, w, xe = sim(x0, jnp.asarray(seg.U), seg.est0)
    ang = ang + jnp.stack([jnp.zeros(()), off])
    r = (ang - seg.Y) / sc.theta
    if setup.speed_cfg is not None:
        r = jnp.concatenate([r, (w - seg.V) / sc.omega], axis=-1)
    if seg.W is not None:
        r = r * jnp.asarray(seg.W)[..., None]
    return r, xe


HUBER = 1.345  # Huber threshold in units of the residual scale (95 % efficiency at Gaussian noise)


def huber(r, delta=HUBER):
    a = jnp.abs(r)
    return jnp.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


def huber_weights(r, delta=HUBER):
    """IRLS weights ψ(r)/r of the Huber loss."""
    a = jnp.abs(r)
    return jnp.where(a <= delta, 1.0, delta / jnp.maximum(a, 1e-300))


def loss(setup: Setup, g, D, seg: Segments, sc: Scales, sp=None):
    """The fit loss: mean Huber of the normalised residuals (non-finite -> a large finite value)."""
    r, _ = residuals(setup, g, D, seg, sc, sp)
    v = jnp.mean(huber(r))
    return jnp.where(jnp.isfinite(v), v, 1e30)


def perturbed(truth, seed: int, spread: float, name: str = "guess"):
    """A first guess for tests and benchmarks: the truth's [model] and fitted [plant] fields each
    off by a seeded factor in e^±spread, the backlash shape r·α and the friction shape F_s/F_c kept."""
    rng = np.random.default_rng(seed)
    f = {n: float(np.exp(rng.uniform(-spread, spread))) for n in FIT_DEFAULT}
    pl, m = truth.plant, truth.model
    alpha = pl.alpha * f["alpha"]
    plant = pl._replace(alpha=alpha, r=pl.r * pl.alpha / alpha, Fc_m=pl.Fc_m * f["Fc_m"], Fs_m=pl.Fs_m * f["Fc_m"],
                        Fc_l=pl.Fc_l * f["Fc_l"], Fs_l=pl.Fs_l * f["Fc_l"])
    mdl = m._replace(**{n: getattr(m, n) * f[n] for n in MODEL_FIELDS})
    return truth.replace(name=name, plant=plant, model=mdl)
