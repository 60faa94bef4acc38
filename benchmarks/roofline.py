"""Roofline of the closed loop: operations per closed-loop step and sample, their measured cost,
and the throughput bound that follows.

Two counts of one sample step (reference, controller, torque limit, plant RK4, divergence check,
online metrics: the body of the scan of ``rollout.rollout_fn``), both of the vmapped rollout that
the benchmark times (default preset, plant structure narrowed, ideal sensor, the batch over the
references):

- ``count_jaxpr``: what the program asks for. The jaxpr is traced at a batch size that no other
  axis has; an equation whose output carries that axis is per sample (its elements ÷ B), one
  without it is shared by the batch (parameters only: computed once per step for all samples).
  Sub-jaxprs (pjit, custom_jvp/vjp, checkpoint) count once, scan bodies × their length. The
  per-step count is the difference of the programs for 2 and 1 steps (the set-up cancels).
- ``count_hlo``: what XLA:CPU kept after CSE, hoisting and fusion (ops duplicated into several
  fusions count each time): the optimised HLO text of the compiled rollout, ops inside its time
  loop (the ``while`` with the known trip count T), fused computations included.

An op on an array of n elements counts n; comparisons are ``compare``, ``select_n`` is
``select``; a reduction over n elements counts n − 1 of its reducer's op. The bound is
Σ count × (one core's throughput ns per element of that op, ``op_costs``: many independent
evaluations in one fusion, so neither latency nor loop overhead); data movement (broadcast,
slice, copy, convert, ...) is listed apart and costs nothing in it. It is a compute bound: it
ignores the loads and stores between the ≈ 90 fusions of a step and the loop's own overhead.
"""
from __future__ import annotations

import collections
import re

TRANSCENDENTAL = frozenset({"exp", "exp2", "expm1", "log", "log1p", "log2", "tanh", "logistic", "sin", "cos", "tan",
                            "pow", "sqrt", "rsqrt", "cbrt", "atan2", "erf", "erf_inv", "asin", "acos", "atan",
                            "sinh", "cosh", "asinh", "acosh", "atanh"})
ARITHMETIC = frozenset({"add", "add_any", "sub", "mul", "div", "rem", "max", "min", "neg", "abs", "sign", "select",
                        "compare", "and", "or", "not", "xor", "is_finite", "square", "integer_pow", "floor", "ceil",
                        "round", "clamp", "copysign", "nextafter"})
_COMPARE = {"eq", "ne", "lt", "le", "gt", "ge"}
_HLO_NAMES = {"exponential": "exp", "exponential-minus-one": "expm1", "log-plus-one": "log1p", "sine": "sin",
              "cosine": "cos", "power": "pow", "subtract": "sub", "multiply": "mul", "divide": "div",
              "maximum": "max", "minimum": "min", "negate": "neg", "remainder": "rem", "is-finite": "is_finite",
              "round-nearest-even": "round", "round-nearest-afz": "round", "select_n": "select"}
_REDUCE_JAXPR = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min", "reduce_and": "and",
                 "reduce_or": "or", "reduce_prod": "mul"}
# measured op whose cost stands for each counted op (one vector instruction: "add")
COST_PROXY = {"div": "divide", "rem": "divide", "max": "maximum", "min": "maximum", "clamp": "maximum",
              "square": "mul", "integer_pow": "mul", "exp2": "exp", "expm1": "exp", "logistic": "exp", "log2": "log",
              "log1p": "log", "rsqrt": "sqrt", "cbrt": "pow", "tan": "sin",
              **{op: "add" for op in ("add_any", "sub", "neg", "abs", "sign", "compare", "and", "or", "not", "xor",
                                      "is_finite", "floor", "ceil", "round", "copysign", "nextafter")}}


def kind(op: str) -> str:
    """'transcendental', 'arithmetic' or 'other' (data movement, free in the bound)."""
    return "transcendental" if op in TRANSCENDENTAL else "arithmetic" if op in ARITHMETIC else "other"


def _name(prim: str) -> str:
    return "compare" if prim in _COMPARE else _HLO_NAMES.get(prim, prim)


def _size(shape) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


class Counts(collections.namedtuple("Counts", "per_sample shared")):
    """Element-op counts: ``per_sample`` (ops on batch arrays, per sample) and ``shared``
    (ops without the batch axis, elements per step for the whole batch)."""

    def __sub__(self, other):
        return Counts(_sub(self.per_sample, other.per_sample), _sub(self.shared, other.shared))

    def totals(self, which="per_sample"):
        c = getattr(self, which)
        return {k: sum(v for op, v in c.items() if kind(op) == k) for k in ("transcendental", "arithmetic", "other")}


def _sub(a, b):
    return {k: a.get(k, 0) - b.get(k, 0) for k in set(a) | set(b) if a.get(k, 0) != b.get(k, 0)}


def _add(c: dict, op: str, n: float):
    c[op] = c.get(op, 0) + n


def _sub_jaxprs(eqn):
    """(jaxpr, multiplicity) of every sub-program of an equation."""
    name = eqn.primitive.name
    if name == "while":
        raise ValueError("roofline: a while_loop has no static trip count; write it as lax.scan / fori_loop "
                         "with static bounds to count it")
    out = []
    for v in eqn.params.values():
        for j in (v if isinstance(v, (tuple, list)) else (v,)):
            inner = getattr(j, "jaxpr", j)
            if hasattr(inner, "eqns"):
                out.append((inner, eqn.params["length"] if name == "scan" else 1))
    if name == "cond":  # one branch runs: count the dearest (by element-op count)
        best = max(out, key=lambda jm: sum(count_jaxpr(jm[0]).per_sample.values()))
        out = [best]
    return out


def _leaf_ops(eqn, n):
    """[(op, elements)] of an equation without sub-programs (n: its output's elements)."""
    prim = eqn.primitive.name
    if prim in _REDUCE_JAXPR:
        return [(_REDUCE_JAXPR[prim], _size(eqn.invars[0].aval.shape) - n)]
    if prim == "dot_general":
        (lc, _), _ = eqn.params["dimension_numbers"]
        k = _size(eqn.invars[0].aval.shape[d] for d in lc)
        return [("mul", n * k), ("add", n * (k - 1))]
    return [(_name(prim), n)]


def count_jaxpr(jaxpr, batch: int | None = None) -> Counts:
    """Element-op counts of a (Closed)Jaxpr, sub-jaxprs included, scans × length.

    ``batch``: the vmapped batch size (an axis of that length marks a per-sample op); None counts
    every op as per sample."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    per, shared = {}, {}
    for eqn in jaxpr.eqns:
        subs = _sub_jaxprs(eqn)
        if subs:
            for inner, mult in subs:
                c = count_jaxpr(inner, batch)
                for dst, src in ((per, c.per_sample), (shared, c.shared)):
                    for op, n in src.items():
                        _add(dst, op, n * mult)
            continue
        shape = getattr(eqn.outvars[0].aval, "shape", ()) if eqn.outvars else ()
        seen = eqn.invars[0].aval.shape if eqn.primitive.name in _REDUCE_JAXPR else shape  # a sum over the batch
        batched = batch is None or batch in seen
        dst, div = (per, batch or 1) if batched else (shared, 1)
        for op, n in _leaf_ops(eqn, _size(shape)):
            _add(dst, op, n / div)
    return Counts(per, shared)


# ------------------------------------------------------------------------------ optimised HLO

_HLO_FREE = frozenset({"parameter", "constant", "get-tuple-element", "tuple", "bitcast"})  # no work
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%(\S+)\s*=\s*(.*)$")
_SHAPE = re.compile(r"^[a-z]+[0-9]*\[([0-9,]*)\]")


def _split_type(rest: str):
    """(type text, remainder) of 'TYPE opcode(...)': a tuple type is parenthesised."""
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                return rest[:i + 1], rest[i + 1:].lstrip()
    t, _, r = rest.partition(" ")
    return t, r


def parse_hlo(text: str) -> dict:
    """{computation name: [(opcode, dims, attributes text, first operand dims)]} of an HLO module text."""
    comps, cur, dims_of = {}, None, {}
    for line in text.splitlines():
        s = line.strip()
        if s.endswith("{") and "=" not in s.split("(")[0] and (s.startswith("%") or s.startswith("ENTRY")):
            name = s.split()[1] if s.startswith("ENTRY") else s.split()[0]
            cur, dims_of = comps.setdefault(name.lstrip("%"), []), {}
            continue
        if s == "}":
            cur = None
            continue
        m = _INSTR.match(line)
        if cur is None or not m:
            continue
        typ, rest = _split_type(m.group(2))
        opcode = rest.split("(", 1)[0]
        sm = _SHAPE.match(typ)
        dims = tuple(int(d) for d in sm.group(1).split(",") if d) if sm else None
        dims_of[m.group(1)] = dims
        om = re.match(r"[^%)]*%([\w.\-]+)", rest[len(opcode) + 1:])
        cur.append((opcode, dims, rest, dims_of.get(om.group(1)) if om else None))
    return comps


def _called(attrs: str, key: str):
    m = re.search(key + r"=%([\w.\-]+)", attrs)
    return m.group(1) if m else None


def count_hlo_computation(comps: dict, name: str, batch: int, mult: float = 1.0, out=None) -> Counts:
    """Element-op counts of one computation of ``parse_hlo``'s output, called computations
    included (fusions and calls once, while bodies × their known trip count)."""
    out = out or Counts({}, {})
    for opcode, dims, attrs, odims in comps[name]:
        if opcode in ("fusion", "call"):
            count_hlo_computation(comps, _called(attrs, "calls") or _called(attrs, "to_apply"), batch, mult, out)
            continue
        if opcode == "while":
            m = re.search(r'"known_trip_count":\{"n":"(\d+)"', attrs)
            if not m:
                raise ValueError("roofline: an HLO while loop without a known trip count")
            count_hlo_computation(comps, _called(attrs, "body"), batch, mult * int(m.group(1)), out)
            continue
        if opcode == "conditional":
            raise ValueError("roofline: an HLO conditional in the loop (not counted)")
        if dims is None or opcode in _HLO_FREE:  # tuples, tokens, bookkeeping
            continue
        n, seen = _size(dims), dims
        if opcode == "reduce":
            root = comps[_called(attrs, "to_apply")][-1][0]
            ops, seen = [(_name(root), _size(odims) - n)], odims
        elif opcode == "dot":  # n·k multiplies and n·(k − 1) adds (the loop has no dot at N ≤ 16)
            k = _size(odims[int(d)] for d in re.search(r"lhs_contracting_dims=\{([0-9,]*)\}", attrs).group(1).split(",") if d)
            ops = [("mul", n * k), ("add", n * (k - 1))]
        else:
            ops = [(_name(opcode), n)]
        for op, m in ops:
            if batch in seen:
                _add(out.per_sample, op, mult * m / batch)
            else:
                _add(out.shared, op, mult * m)
    return out


def count_hlo(text: str, batch: int, steps: int) -> Counts:
    """Per-step counts of the time loop of an optimised HLO module: the while with trip count ``steps``."""
    comps = parse_hlo(text)
    for ops in comps.values():
        for opcode, _, attrs, _ in ops:
            if opcode == "while" and f'"known_trip_count":{{"n":"{steps}"}}' in attrs:
                return count_hlo_computation(comps, _called(attrs, "body"), batch)
    raise ValueError(f"roofline: no while loop with trip count {steps} in the HLO module")


# ------------------------------------------------------------------------------ the closed loop

JAXPR_BATCH = 97  # a batch size no other axis of the loop has


def _loop(preset, controller, T, B, dtype):
    """(vmapped rollout function, its arguments): the benchmark's forward workload over T steps."""
    import jax
    from workers import _forward_args, _sim
    from anfc_jax.sim.rollout import rollout_fn
    f = rollout_fn(controller, _sim(preset, T, controller))
    return jax.vmap(f, in_axes=(None, None, 0, None, None)), _forward_args(preset, controller, B, dtype)


def step_counts_jaxpr(preset, controller: str, dtype: str, batch: int = JAXPR_BATCH) -> Counts:
    """Per-step counts of the loop's jaxpr: the program for 2 steps minus the one for 1."""
    import jax
    c = [count_jaxpr(jax.make_jaxpr(f)(*args), batch) for f, args in
         (_loop(preset, controller, T, batch, dtype) for T in (2, 1))]
    return c[0] - c[1]


def step_counts_hlo(preset, controller: str, dtype: str, batch: int, steps: int = 7) -> Counts:
    """Per-step counts of the compiled loop (optimised HLO, XLA:CPU) at batch size ``batch``."""
    import jax
    f, args = _loop(preset, controller, steps, batch, dtype)
    return count_hlo(jax.jit(f).lower(*args).compile().as_text(), batch, steps)


def bound(per_sample: dict, ns: dict):
    """(ns per sample step, {cost key: ns}) = Σ count × ns of its cost key; data movement is free."""
    parts = {}
    for op, n in per_sample.items():
        if kind(op) != "other":
            key = COST_PROXY.get(op, op)
            parts[key] = parts.get(key, 0.0) + n * ns[key]
    return sum(parts.values()), parts


def cost_keys(*counts: Counts) -> list:
    """The measured ops (``workers.OPS`` names) the bound of these counts needs."""
    return sorted({COST_PROXY.get(op, op) for c in counts for part in (c.per_sample, c.shared) for op in part
                   if kind(op) != "other"})


def op_costs(keys, dtype: str, reps: int):
    """{op: ns per element} for the bound: one core's throughput cost of each op
    (``opcost.core_costs``: independent evaluations in one fusion, process CPU time)."""
    from opcost import core_costs, op_ns
    return core_costs({k: op_ns(k, dtype, reps) for k in dict.fromkeys(["add"] + list(keys))})


def _figures(counts: Counts, ns: dict, batch: int, measured: float, cores: float) -> dict:
    per, parts = bound(counts.per_sample, ns)
    shared, _ = bound(counts.shared, ns)
    return {"per_sample": counts.per_sample, "shared": counts.shared, "totals": counts.totals(),
            "shared_totals": counts.totals("shared"), "ns_per_step_by_op": parts, "bound_ns_per_step": per,
            "shared_ns_per_step_per_sample": shared / batch, "bound_steps_per_second_1core": 1e9 / per,
            "bound_steps_per_second_2cores": 2e9 / per, "fraction_of_1core_bound": measured * per / 1e9,
            "fraction_of_2core_bound": measured * per / 2e9,
            "fraction_of_bound_at_cores_used": measured * per / (1e9 * cores)}


def worker(cfg, dtype):
    """Per controller: jaxpr and HLO counts of one step, the ops' costs measured in this process,
    the bound, and the forward loop timed at B = cfg["batch"] on one device (``roofline`` records)."""
    from workers import _repeats, _setup, _time_forward, emit, log
    jax = _setup(dtype)
    if jax.devices()[0].platform != "cpu":  # the costs are one CPU core's (process CPU time)
        log(f"  roofline: skipped on {jax.devices()[0].platform} (a CPU-core bound)")
        return
    from anfc_jax.config import presets
    preset = presets.get("default")
    B, T = cfg["batch"], cfg["steps"]
    counts = {c: (step_counts_jaxpr(preset, c, dtype), step_counts_hlo(preset, c, dtype, B))
              for c in cfg["controllers"]}
    ns = op_costs(cost_keys(*(x for pair in counts.values() for x in pair)), dtype, cfg["reps"])
    log("  roofline " + dtype + " ns per element: " + ", ".join(f"{k} {v:.3f}" for k, v in ns.items()))
    for c, (cj, ch) in counts.items():
        rec = _time_forward(preset, c, B, T, dtype, _repeats(B, T), "roofline")
        cores = rec["cpu_seconds"] / rec["seconds"]
        rec.update(ns_per_element=ns, cores_used=cores, jaxpr=_figures(cj, ns, B, rec["steps_per_second"], cores),
                   hlo=_figures(ch, ns, B, rec["steps_per_second"], cores))
        emit(rec)
        for src in ("jaxpr", "hlo"):
            f = rec[src]
            log(f"  roofline {c} {dtype} {src}: {f['totals']['transcendental']:.0f} transcendental + "
                f"{f['totals']['arithmetic']:.0f} arithmetic per sample = {f['bound_ns_per_step']:.1f} ns "
                f"-> bound {f['bound_steps_per_second_1core']:.3g} steps/s (1 core); measured "
                f"{rec['steps_per_second']:.3g} = {f['fraction_of_1core_bound']:.2f} of 1 core, "
                f"{f['fraction_of_2core_bound']:.2f} of 2 (the loop used {rec['cores_used']:.2f} cores)")
