"""Which parameters are tuned, their bounds, and the reparametrisation the optimiser sees.

A tunable *entry* is one scalar of the controller's parameter pytree, named by family and
an optional 1-based index: ``k`` (all four gains), ``k3`` (k_3 only), ``lam`` (all 16 CTD
λ_ij), ``lam2`` (stage 2's four λ), ``lam2_3`` (λ_3 of stage 2), ``phiinf2``, ``gamma1``,
``esn_gain``, ``kp`` and so on (see ``FAMILIES``). Everything not named stays frozen.

The optimiser works on an unconstrained vector u. A positive entry v with bounds
0 < lo < v < hi is mapped through its logarithm with smooth walls,

    log v = L + τ·softplus((u − L)/τ) − τ·softplus((u − H)/τ),   L = log lo, H = log hi,

(τ = 0.25 log-units, the width of the soft walls), so u is "log v" in the interior (slope
1 − O(e^(−d/τ)) at d log-units from a wall: Adam's step is a relative change of v),
v never leaves (lo, hi), and the gradient is never cut as a clip would do. The CTD exponent
m (in (0, 1)) uses a scaled sigmoid: m = lo + (hi − lo)·sigmoid(u).

Funnel tie: when φ∞_i is tuned and φ0_i is not, φ0_i keeps its start ratio φ0_i/φ∞_i
(the shape of the funnel stays, its width moves), as in SPEC §8.
"""
from __future__ import annotations

import dataclasses
import math
import re
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.sim import controllers

# Which controllers a family applies to, from the registry's properties (never a name list).
DSC = "dsc"  # the DSC designs: gains, CTDs, adaptation, ESN
FUNNEL = "own_funnel"  # controllers with funnels of their own
PID_TABLE = "section:pid"  # controllers whose parameters are the [pid] table

# family -> (scope, shape, kind, default bounds, description)
FAMILIES = {
    "k": (DSC, (4,), "log", (1e-3, 1e6), "DSC gains k_i"),
    "lam": (DSC, (4, 4), "log", (1e-3, 1e7), "CTD λ_ij (row i = stage i)"),
    "m": (DSC, (4,), "logit", (0.05, 0.95), "CTD exponents m_i"),
    "phi0": (FUNNEL, (4,), "log", (1e-5, 1e4), "funnel φ0_i"),
    "phiinf": (FUNNEL, (4,), "log", (1e-5, 1e4), "funnel φ∞_i"),
    "a": (FUNNEL, (4,), "log", (1e-3, 1e3), "funnel decay a_i (1/s)"),
    "gamma": (DSC, (2,), "log", (1e-4, 1e6), "adaptation gains Γ1, Γ2"),
    "sigma": (DSC, (2,), "log", (1e-6, 1e2), "σ-modification σ1, σ2"),
    "esn_gain": (DSC, (), "log", (1e-3, 1e3), "ESN input scale (input_gain)"),
    "esn_leak": (DSC, (), "log", (1e-3, 1e3), "ESN leak"),
    "kp": (PID_TABLE, (), "log", (1e-3, 1e5), "PID kp (N·m/rad)"),
    "ki": (PID_TABLE, (), "log", (1e-4, 1e5), "PID ki (N·m/(rad·s))"),
    "kd": (PID_TABLE, (), "log", (1e-4, 1e4), "PID kd (N·m·s/rad)"),
    "kv": (PID_TABLE, (), "log", (1e-4, 1e3), "PID velocity feed-forward kv (N·m·s/rad)"),
    "ka": (PID_TABLE, (), "log", (1e-5, 1e2), "PID acceleration feed-forward ka (N·m·s²/rad)"),
}


def applies(family: str, controller: str) -> bool:
    """Whether a family of FAMILIES is a parameter of a registered controller."""
    scope = FAMILIES[family][0]
    e = controllers.get(controller)
    if scope.startswith("section:"):
        return e.section == scope.split(":", 1)[1]
    return bool(getattr(e, scope))


TAU = 0.25  # log-units, softness of the bound walls

DEFAULT_PARAMS = {
    "anfc": "k,lam,phiinf2,phiinf3,phiinf4",
    "anc": "k,lam",
    "pid": "kp,ki,kd",
}


class Entry(NamedTuple):
    family: str
    index: tuple  # 0-based index into the family's array (() for scalars)
    kind: str  # "log" | "logit"
    lo: float
    hi: float

    @property
    def name(self) -> str:
        if not self.index:
            return self.family
        return self.family + "_".join(str(i + 1) for i in self.index)


def _names_for(controller: str) -> list[str]:
    return [f for f in FAMILIES if applies(f, controller)]


def _split_name(token: str):
    """'lam2_3' -> ('lam', '2_3'); 'phi02' -> ('phi0', '2'); 'k' -> ('k', None); unknown -> (None, None).

    The longest family name that prefixes the token wins, so families ending in a digit (phi0)
    take an index too."""
    for fam in sorted(FAMILIES, key=len, reverse=True):
        rest = token[len(fam):]
        if token.startswith(fam) and (not rest or re.fullmatch(r"\d+(?:_\d+)?", rest)):
            return fam, rest or None
    return None, None


def _parse_name(token: str, controller: str) -> tuple[str, list[tuple]]:
    """'lam2_3' -> ('lam', [(1, 2)]); 'k' -> ('k', all indices)."""
    fam, index = _split_name(token)
    if fam is None or not applies(fam, controller):
        raise ValueError(f"--params: unknown parameter {token!r} for controller {controller}; "
                         f"allowed: {_names_for(controller)} (optionally with a 1-based index, e.g. k3, "
                         f"lam2_3, phiinf2)")
    shape = FAMILIES[fam][1]
    if index is None:
        return fam, [tuple(int(i) for i in ix) for ix in np.ndindex(*shape)] if shape else [()]
    idx = tuple(int(s) - 1 for s in index.split("_"))
    if len(shape) == 0 or len(idx) > len(shape) or any(not 0 <= i < n for i, n in zip(idx, shape)):
        raise ValueError(f"--params: index of {token!r} out of range; {fam} has shape {shape} "
                         f"(indices are 1-based)")
    rest = shape[len(idx):]
    return fam, [idx + tuple(int(i) for i in ix) for ix in np.ndindex(*rest)] if rest else [idx]


def parse_bounds(text: str | None) -> dict:
    """'k=1:1e5,phiinf2=0.1:10' -> {'k': (1, 1e5), 'phiinf2': (0.1, 10)}."""
    out = {}
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item or ":" not in item.split("=", 1)[1]:
            raise ValueError(f"--bounds: expected NAME=LO:HI, got {item!r}")
        name, rng = item.split("=", 1)
        lo_s, hi_s = rng.split(":", 1)
        try:
            lo, hi = float(lo_s), float(hi_s)
        except ValueError:
            raise ValueError(f"--bounds: {name}: LO and HI must be numbers, got {rng!r}") from None
        out[name.strip()] = check_bounds(name.strip(), (lo, hi))
    return out


def check_bounds(name: str, pair) -> tuple:
    """(lo, hi) as floats if a pair of finite numbers with lo < hi; else ValueError naming the entry."""
    try:
        lo, hi = (float(v) for v in pair)
    except (TypeError, ValueError):
        raise ValueError(f"--bounds: {name}: expected a pair of numbers (LO, HI), got {pair!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"--bounds: {name}: bounds must be finite, got {lo:g}:{hi:g}")
    if not lo < hi:
        raise ValueError(f"--bounds: {name}: lower bound must be < upper bound, got {lo:g}:{hi:g}")
    return lo, hi


def _leaf(params, fam: str):
    if fam == "esn_gain":
        return params.esn.input_gain
    if fam == "esn_leak":
        return params.esn.leak
    return getattr(params, fam)


@dataclasses.dataclass(frozen=True)
class ParamSpace:
    controller: str
    entries: tuple  # of Entry

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.entries]

    @property
    def size(self) -> int:
        return len(self.entries)

    def lower(self) -> np.ndarray:
        """Bounds of u (log units for log entries; CMA-ES uses them)."""
        return np.array([math.log(e.lo) if e.kind == "log" else -8.0 for e in self.entries])

    def upper(self) -> np.ndarray:
        return np.array([math.log(e.hi) if e.kind == "log" else 8.0 for e in self.entries])

    # ---------------------------------------------------------------- value <-> u
    def values(self, params) -> np.ndarray:
        return np.array([float(np.asarray(_leaf(params, e.family))[e.index]) for e in self.entries])

    def encode(self, params) -> np.ndarray:
        """u of the current values (ValueError if a value is not strictly inside its bounds)."""
        u = []
        for e, v in zip(self.entries, self.values(params)):
            if not (e.lo < v < e.hi):
                raise ValueError(f"start point {e.name} = {v:g} is outside its bounds ({e.lo:g}, {e.hi:g}); "
                                 f"give --bounds {e.name}=LO:HI around it or change the preset")
            if e.kind == "log":
                L, H = math.log(e.lo), math.log(e.hi)
                w = (math.log(v) - L) / TAU
                c = math.exp((L - H) / TAU)
                A = math.expm1(w) / (1.0 - c * math.exp(w))
                u.append(L + TAU * math.log(A))
            else:
                s = (v - e.lo) / (e.hi - e.lo)
                u.append(math.log(s / (1.0 - s)))
        return np.array(u)

    def decode(self, u):
        """Entry values of u (JAX, differentiable)."""
        u = jnp.asarray(u)
        kinds = np.array([e.kind == "log" for e in self.entries])
        lo = np.array([e.lo for e in self.entries])
        hi = np.array([e.hi for e in self.entries])
        L = np.log(lo)
        H = np.log(hi)
        logv = L + TAU * (jax.nn.softplus((u - L) / TAU) - jax.nn.softplus((u - H) / TAU))
        lin = lo + (hi - lo) * jax.nn.sigmoid(u)
        return jnp.where(kinds, jnp.exp(jnp.where(kinds, logv, 0.0)), lin)

    def apply(self, u, base):
        """The controller's parameter pytree with the tuned entries set from u."""
        v = self.decode(u)
        fams = {}
        for j, e in enumerate(self.entries):
            fams.setdefault(e.family, []).append((e.index, j))
        new = {}
        for fam, items in fams.items():
            cur = jnp.asarray(_leaf(base, fam), dtype=v.dtype)
            for idx, j in items:
                cur = cur.at[idx].set(v[j]) if idx else v[j]
            new[fam] = cur
        if "phiinf" in new:  # funnel tie: φ0_i follows φ∞_i where φ0_i itself is not tuned
            tuned_phi0 = {e.index for e in self.entries if e.family == "phi0"}
            ratio = jnp.asarray(base.phi0) / jnp.asarray(base.phiinf)
            tuned_inf = np.zeros(4, bool)
            for e in self.entries:
                if e.family == "phiinf" and e.index not in tuned_phi0:
                    tuned_inf[e.index[0]] = True
            phi0 = new.get("phi0", jnp.asarray(base.phi0, dtype=v.dtype))
            new["phi0"] = jnp.where(tuned_inf, ratio * new["phiinf"], phi0)
        esn_kw = {}
        if "esn_gain" in new:
            esn_kw["input_gain"] = new.pop("esn_gain")
        if "esn_leak" in new:
            esn_kw["leak"] = new.pop("esn_leak")
        if esn_kw:
            new["esn"] = base.esn._replace(**esn_kw)
        return base._replace(**new)

    def describe(self, u) -> dict:
        return {n: float(v) for n, v in zip(self.names, np.asarray(self.decode(u)))}


def make_space(controller: str, params: str | Sequence[str] | None = None,
               bounds: dict | None = None) -> ParamSpace:
    """Parse a parameter subset ('k,lam,phiinf2') and bounds into a ParamSpace.

    Bounds given for a family apply to all its entries; bounds for a single entry ('k3')
    override the family's. Unnamed bounds default to the wide absolute ranges of FAMILIES.
    Every bound given must be a finite, non-empty range lo < hi (checked here, whichever
    way the bounds came), lo > 0 for positive entries and inside (0, 1) for m.
    """
    controllers.check(controller, "--controller")
    if params is None:
        params = DEFAULT_PARAMS.get(controller, ",".join(_names_for(controller)))
    tokens = [t.strip() for t in (params.split(",") if isinstance(params, str) else params)]
    tokens = [t for t in tokens if t]
    if not tokens:
        raise ValueError(f"--params: the subset of tuned parameters is empty; name at least one of "
                         f"{_names_for(controller)}")
    bounds = {k: check_bounds(k, v) for k, v in dict(bounds or {}).items()}
    entries, seen = [], set()
    used_bounds = set()
    for tok in tokens:
        fam, idxs = _parse_name(tok, controller)
        kind, (dlo, dhi) = FAMILIES[fam][2], FAMILIES[fam][3]
        for idx in idxs:
            if (fam, idx) in seen:
                continue
            seen.add((fam, idx))
            name = Entry(fam, idx, kind, 0, 0).name
            lo, hi = dlo, dhi
            for key in (fam, tok, name):
                if key in bounds:
                    lo, hi = bounds[key]
                    used_bounds.add(key)
            if kind == "log" and lo <= 0:
                raise ValueError(f"--bounds: {name}: lower bound must be > 0 (positive parameter), got {lo:g}")
            if kind == "logit" and not (0 < lo < hi < 1):
                raise ValueError(f"--bounds: {name}: bounds must lie in (0, 1), got {lo:g}:{hi:g}")
            entries.append(Entry(fam, idx, kind, float(lo), float(hi)))
    unused = sorted(set(bounds) - used_bounds)
    if unused:
        raise ValueError(f"--bounds: {unused[0]!r} is not among the tuned parameters {tokens}")
    return ParamSpace(controller, tuple(entries))
