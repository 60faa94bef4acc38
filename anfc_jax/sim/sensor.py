"""The measurement and actuation chain of a real servo, the same for every controller.

Per sample t_k the controller sees ``meas.x = [θl_meas, ω̂l, θm_meas, ω̂m]`` instead of the
plant state:

* angles: true angle plus additive noise (standard deviation ``noise_*`` rad, a fixed
  sample path: the noise of sample k is a pure function of (seed, k) through
  ``jax.random.fold_in``, so it is the same under jit, vmap, sharding and resume), then
  the encoder's quantiser ``Δ·round(θ/Δ)``, Δ = 2π/counts (0 counts = exact). The result
  always lies on the count grid, as a counter delivers it;
* speeds (``speed``): ``exact`` (the true speed), ``difference`` (backward difference of
  the measured angle over h), ``filter`` (that difference through a first-order low-pass,
  time constant ``speed_tau``, discretised exactly: a = exp(−h/τ)), ``observer`` (a
  per-shaft tracking loop, see ``_observer``);
* torque: the command computed at t_k is applied over [t_k+d, t_k+d+1) (``delay`` = d
  samples; zero torque before), then limited to ±u_max by the rollout.

Structure (which parts are on, the speed kind, d) is the frozen, hashable ``SensorConfig``
held by ``SimConfig.sensor``; numbers are the ``SensorParams`` pytree, so jit, vmap and grad
reach them. The ideal ``SensorConfig()`` makes the rollout skip this module entirely.

Gradients (docs/sensors.md): the quantiser has a straight-through derivative (value =
rounded, derivative = identity); the noise is a constant sample path.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp

from ..config.fields import choice, integer, number  # a leaf module: the one rule system, no project imports

SPEED_ESTIMATES = ("exact", "difference", "filter", "observer")


class SensorConfig(NamedTuple):
    """Static structure of the sensor and actuator model (changing a field recompiles).

    Immutable and hashable (a field of the frozen ``SimConfig``). A NamedTuple rather than a
    dataclass so that the JSON fingerprints and records that serialise a ``SimConfig`` carry
    it as a plain list; ``check`` validates it where a loop is built."""

    quant_load: bool = False  # quantise the load angle (counts_load encoder)
    quant_motor: bool = False  # quantise the motor angle
    noise: bool = False  # add measurement noise to both angles
    speed: str = "exact"  # one of SPEED_ESTIMATES
    delay: int = 0  # samples between computing a torque and applying it

    @property
    def ideal(self) -> bool:
        """True when the controller sees the exact state at once (the rollout skips the model)."""
        return not (self.quant_load or self.quant_motor or self.noise) and self.speed == "exact" \
            and self.delay == 0


class SensorParams(NamedTuple):
    """Numeric sensor values (a pytree: batch or differentiate over any of them)."""

    counts_load: Any = 0.0  # counts per revolution of the load encoder (0 = exact)
    counts_motor: Any = 0.0  # counts per revolution of the motor encoder (0 = exact)
    noise_load: Any = 0.0  # rad, standard deviation of the load-angle noise
    noise_motor: Any = 0.0  # rad, standard deviation of the motor-angle noise
    speed_tau: Any = 1e-3  # s, time constant of the "filter" speed estimate
    observer_bw: Any = 300.0  # rad/s, bandwidth of the "observer" (both poles at exp(−bw·h))
    seed: Any = 0  # int, noise seed of this run


class SensorState(NamedTuple):
    """Sensor memory between samples, per shaft (load, motor); unused parts are None."""

    prev: Any = None  # (θl, θm) measured angles at t_k−1 ("difference", "filter")
    w: Any = None  # (ω̂l, ω̂m) speed estimates at t_k−1 ("filter", "observer")
    th: Any = None  # (θ̂l, θ̂m) observer angle estimates at t_k−1 ("observer")
    ubuf: Any = None  # d torque commands not yet applied, oldest first


# ----------------------------------------------------------------------------- quantiser

@jax.custom_jvp
def quantize(theta, step):
    """``step·round(θ/step)`` with a straight-through derivative: d/dθ = 1, d/dstep = 0."""
    return step * jnp.round(theta / step)


@quantize.defjvp
def _quantize_jvp(primals, tangents):
    theta, step = primals
    return quantize(theta, step), tangents[0]


def _encoder(theta, counts):
    """Angle as a ``counts``-per-revolution encoder reads it (counts <= 0: exact)."""
    on = counts > 0
    step = (2.0 * math.pi) / jnp.where(on, counts, 1.0)
    return jnp.where(on, quantize(theta, step), theta)


# ----------------------------------------------------------------------------- estimators

def _observer_gains(bw, h):
    """Gains (α, β) of the tracking loop with both error poles at p = exp(−bw·h).

    The error dynamics z² − (2 − α − β)z + (1 − α) have a double root p when α = 1 − p² and
    β = (1 − p)²: critically damped for every bw·h > 0, so no tuning of a damping ratio.
    """
    p = jnp.exp(-bw * h)
    return 1.0 - p * p, (1.0 - p) ** 2


def _observer(th, w, y, alpha, beta, h):
    """One sample of the α-β tracking loop on a measured angle y: predict θ̂ + h·ω̂, correct
    with the residual r (θ̂ += α·r, ω̂ += β·r/h). Model-free (a double integrator), so every
    controller gets the same estimate whatever it knows of the plant; type 2, so a constant
    speed is tracked without error."""
    r = y - (th + h * w)
    return th + h * w + alpha * r, w + (beta / h) * r


def init(cfg: SensorConfig, p: SensorParams, x0, h) -> SensorState:
    """Sensor memory at t_0: the plant is taken to have moved at its initial speed before t_0
    (at rest from rest), without noise or quantisation."""
    th0, w0 = (x0[0], x0[2]), (x0[1], x0[3])
    prev = tuple(a - h * b for a, b in zip(th0, w0))
    kind = cfg.speed
    return SensorState(
        prev=prev if kind in ("difference", "filter") else None,
        w=w0 if kind in ("filter", "observer") else None,
        th=prev if kind == "observer" else None,
        ubuf=tuple(jnp.zeros_like(x0[0]) for _ in range(cfg.delay)) if cfg.delay else None)


class Fixed(NamedTuple):
    """Loop invariants of a run's sensor (build once, outside the scan); unused parts None."""

    key: Any = None  # base PRNG key of the noise path
    a: Any = None  # e^(−h/τ) of the "filter" estimate
    gains: Any = None  # (α, β) of the "observer"


def fixed(cfg: SensorConfig, p: SensorParams, h) -> Fixed:
    return Fixed(key=jax.random.PRNGKey(p.seed) if cfg.noise else None,
                 a=jnp.exp(-h / p.speed_tau) if cfg.speed == "filter" else None,
                 gains=_observer_gains(p.observer_bw, h) if cfg.speed == "observer" else None)


def measure(cfg: SensorConfig, p: SensorParams, s: SensorState, x, k, h, fx: Optional[Fixed] = None):
    """``(x_meas, s_new)``: the measurement at sample k of the true state x (4,), and the
    speed estimator's memory for the next sample (``s.ubuf`` is passed through). ``fx``:
    ``fixed(cfg, p, h)``, computed here if not given."""
    fx = fixed(cfg, p, h) if fx is None else fx
    th, w_true = [x[0], x[2]], (x[1], x[3])
    if cfg.noise:
        n = jax.random.normal(jax.random.fold_in(fx.key, k), (2,), jnp.result_type(x))
        th = [th[0] + p.noise_load * n[0], th[1] + p.noise_motor * n[1]]
    if cfg.quant_load:
        th[0] = _encoder(th[0], p.counts_load)
    if cfg.quant_motor:
        th[1] = _encoder(th[1], p.counts_motor)
    th = tuple(th)
    kind = cfg.speed
    if kind == "exact":
        w, s_new = w_true, s
    elif kind == "difference":
        w = tuple((a - b) / h for a, b in zip(th, s.prev))
        s_new = s._replace(prev=th)
    elif kind == "filter":
        a = fx.a
        w = tuple(a * wo + (1.0 - a) * (y - yo) / h for wo, y, yo in zip(s.w, th, s.prev))
        s_new = s._replace(prev=th, w=w)
    else:
        al, be = fx.gains
        est = [_observer(t0, w0, y, al, be, h) for t0, w0, y in zip(s.th, s.w, th)]
        w = (est[0][1], est[1][1])
        s_new = s._replace(th=(est[0][0], est[1][0]), w=w)
    return jnp.stack([th[0], w[0], th[1], w[1]]), s_new


def actuate(cfg: SensorConfig, s: SensorState, u_cmd):
    """``(u, s_new)``: the command that reaches the actuator now (before the torque limit),
    i.e. the one computed ``cfg.delay`` samples ago, and the buffer with ``u_cmd`` queued."""
    if not cfg.delay:
        return u_cmd, s
    return s.ubuf[0], s._replace(ubuf=s.ubuf[1:] + (u_cmd,))


def run_seeds(seed, index):
    """Noise seeds of the runs ``index`` (int array) of a batch whose sensor has ``seed``: a
    pure function of (seed, the run's global index), so chunking, sharding and resuming a
    batch give every run the same noise path. uint32, to put in ``SensorParams.seed``."""
    base = jax.random.PRNGKey(seed)
    idx = jnp.asarray(index, jnp.uint32)
    return jax.vmap(lambda i: jax.random.bits(jax.random.fold_in(base, i), dtype=jnp.uint32))(idx.reshape(-1)) \
        .reshape(idx.shape)


# ----------------------------------------------------------------------------- from a preset

# The rules of a preset's [sensor] table (``config.schema.RULES[SensorSpec]`` is this dict):
# the one place their bounds are written.
RULES = {
    "encoder_counts_load": integer("in [0, 2147483647]", "counts/rev", note="0 = exact"),
    "encoder_counts_motor": integer("in [0, 2147483647]", "counts/rev", note="0 = exact"),
    "noise_load": number(">= 0", "rad"),
    "noise_motor": number(">= 0", "rad"),
    "speed": choice(SPEED_ESTIMATES),
    "speed_tau": number("> 0", "s"),
    "observer_bw": number("> 0", "rad/s"),
    "delay": integer("in [0, 10000]", "samples"),
    "seed": integer("in [0, 4294967295]"),
}


def from_spec(spec) -> tuple[SensorConfig, SensorParams]:
    """``(SensorConfig, SensorParams)`` of a preset's sensor table (duck-typed: the attributes
    named in ``RULES``). Raises ValueError naming the bad field (``RULES``' messages)."""
    v = {name: f.check(f"sensor.{name}", getattr(spec, name)) for name, f in RULES.items()}
    nl, nm = v["noise_load"], v["noise_motor"]
    cfg = SensorConfig(quant_load=v["encoder_counts_load"] > 0, quant_motor=v["encoder_counts_motor"] > 0,
                       noise=(nl > 0 or nm > 0), speed=v["speed"], delay=v["delay"])
    return cfg, SensorParams(float(v["encoder_counts_load"]), float(v["encoder_counts_motor"]), nl, nm,
                             v["speed_tau"], v["observer_bw"], v["seed"])


def check(cfg: SensorConfig, p: Optional[SensorParams]) -> None:
    """ValueError if the config is malformed, or needs sensor parameters and none were given."""
    if not isinstance(cfg, SensorConfig):
        raise ValueError(f"sim.sensor must be a SensorConfig, got {cfg!r}")
    RULES["speed"].check("sensor.speed", cfg.speed)
    RULES["delay"].check("sensor.delay", cfg.delay)
    if p is None and not cfg.ideal:
        raise ValueError(f"sensor parameters are required: cfg.sensor = {cfg} is not ideal "
                         "(pass sensor=SensorParams(...), e.g. from sensor.from_spec)")
