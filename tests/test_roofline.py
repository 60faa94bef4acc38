"""The roofline's op counters (benchmarks/roofline.py) against counts derived by hand."""
import os
import sys

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import roofline as R  # noqa: E402


def f(x):
    return jnp.exp(x) * jnp.tanh(x) + x / 2


def _ops(c):
    """Counts without data movement (ops the bound costs)."""
    return {k: v for k, v in c.items() if R.kind(k) != "other"}


def test_jaxpr_counts_a_hand_written_function():
    c = R.count_jaxpr(jax.make_jaxpr(f)(1.0))
    assert c.per_sample == {"exp": 1, "tanh": 1, "mul": 1, "add": 1, "div": 1}
    assert c.shared == {}
    assert c.totals() == {"transcendental": 2, "arithmetic": 3, "other": 0}


def test_jaxpr_loops_multiply_by_their_trip_count():
    scan = lambda x: jax.lax.scan(lambda x, _: (f(x), None), x, None, length=3)[0]
    assert R.count_jaxpr(jax.make_jaxpr(scan)(1.0)).per_sample == {"exp": 3, "tanh": 3, "mul": 3, "add": 3, "div": 3}
    # fori_loop is a scan carrying its index: one integer add per iteration on top
    fori = lambda x: jax.lax.fori_loop(0, 3, lambda i, x: f(x), x)
    assert R.count_jaxpr(jax.make_jaxpr(fori)(1.0)).per_sample == {"exp": 3, "tanh": 3, "mul": 3, "add": 6, "div": 3}
    # nested: 2 × 3, and a jitted call inside counts once per call
    nested = lambda x: jax.lax.scan(lambda x, _: (jax.jit(scan)(x), None), x, None, length=2)[0]
    assert R.count_jaxpr(jax.make_jaxpr(nested)(1.0)).per_sample["tanh"] == 6


def test_jaxpr_while_without_trip_count_is_refused():
    w = lambda x: jax.lax.while_loop(lambda x: x < 10.0, lambda x: x * 2.0, x)
    with pytest.raises(ValueError, match="while_loop"):
        R.count_jaxpr(jax.make_jaxpr(w)(1.0))


def test_jaxpr_batch_axis_splits_per_sample_and_shared():
    B = 97

    def g(x, v, p):  # x: scalar per sample, v: (4,) per sample, p: shared scalar
        return x * jnp.exp(p) + jnp.sum(jnp.tanh(v))

    jp = jax.make_jaxpr(jax.vmap(g, in_axes=(0, 0, None)))(jnp.ones(B), jnp.ones((B, 4)), 0.5)
    c = R.count_jaxpr(jp, batch=B)
    # per sample: 4 tanh, a sum of 4 (3 adds), x·e^p (1 mul), + (1 add); exp(p) once per step
    assert _ops(c.per_sample) == {"tanh": 4, "add": 4, "mul": 1}
    assert _ops(c.shared) == {"exp": 1}


HLO = """HloModule m

%fused_body (p0: f32[8], p1: f32[]) -> f32[8] {
  %p0 = f32[8]{0} parameter(0)
  %p1 = f32[] parameter(1)
  %b = f32[8]{0} broadcast(%p1), dimensions={}
  %e = f32[8]{0} exponential(%p0)
  ROOT %m = f32[8]{0} multiply(%e, %b)
}

%region_add (a: f32[], b: f32[]) -> f32[] {
  %a = f32[] parameter(0)
  %b = f32[] parameter(1)
  ROOT %s = f32[] add(%a, %b)
}

%body (s: (s32[], f32[8], f32[8,4], f32[])) -> (s32[], f32[8], f32[8,4], f32[]) {
  %s = (s32[], f32[8]{0}, f32[8,4]{1,0}, f32[]) parameter(0)
  %i = s32[] get-tuple-element(%s), index=0
  %x = f32[8]{0} get-tuple-element(%s), index=1
  %y = f32[8,4]{1,0} get-tuple-element(%s), index=2
  %c = f32[] get-tuple-element(%s), index=3
  %f = f32[8]{0} fusion(%x, %c), kind=kLoop, calls=%fused_body
  %zero = f32[] constant(0)
  %r = f32[8]{0} reduce(%y, %zero), dimensions={1}, to_apply=%region_add
  %sc = f32[] sine(%c)
  %one = s32[] constant(1)
  %i1 = s32[] add(%i, %one)
  ROOT %t = (s32[], f32[8]{0}, f32[8,4]{1,0}, f32[]) tuple(%i1, %f, %y, %sc)
}

%cond (s: (s32[], f32[8], f32[8,4], f32[])) -> pred[] {
  %s = (s32[], f32[8]{0}, f32[8,4]{1,0}, f32[]) parameter(0)
  %i = s32[] get-tuple-element(%s), index=0
  %n = s32[] constant(3)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

ENTRY %main (x: f32[8], y: f32[8,4]) -> f32[8] {
  %x = f32[8]{0} parameter(0)
  %y = f32[8,4]{1,0} parameter(1)
  %z = s32[] constant(0)
  %c = f32[] constant(1)
  %t = (s32[], f32[8]{0}, f32[8,4]{1,0}, f32[]) tuple(%z, %x, %y, %c)
  %w = (s32[], f32[8]{0}, f32[8,4]{1,0}, f32[]) while(%t), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"3"}}
  ROOT %o = f32[8]{0} get-tuple-element(%w), index=1
}
"""


def test_hlo_counts_a_hand_written_module():
    c = R.count_hlo(HLO, batch=8, steps=3)
    # per sample and step: the fusion's exp and multiply, a row sum of 4 (3 adds); broadcast is movement
    assert c.per_sample == {"exp": 1, "mul": 1, "add": 3, "broadcast": 1}
    # batch-shared per step: sine of the scalar, the loop counter's add
    assert c.shared == {"sin": 1, "add": 1}
    with pytest.raises(ValueError, match="trip count 5"):
        R.count_hlo(HLO, batch=8, steps=5)
    # the entry counted as a whole: the while body × 3
    whole = R.count_hlo_computation(R.parse_hlo(HLO), "main", batch=8)
    assert whole.per_sample == {"exp": 3, "mul": 3, "add": 9, "broadcast": 3}


def test_bound_sums_counts_times_costs_with_proxies():
    ns = {"add": 0.5, "tanh": 2.0, "divide": 1.0}
    total, parts = R.bound({"sub": 2, "add": 1, "tanh": 3, "div": 1, "broadcast_in_dim": 5}, ns)
    assert parts == {"add": 1.5, "tanh": 6.0, "divide": 1.0}
    assert total == 8.5


def test_closed_loop_transcendentals_match_the_model():
    """Per sample and step, default preset (no Stribeck, smooth backlash): the plant RK4 (2 substeps ×
    4 stages) evaluates 3 tanh (backlash, 2 Coulomb frictions) per stage = 24; ANFC adds the 6 tanh
    of its reservoir and, m = 0.5 being static, the 4 CTDs (1 RK4 substep × 4 stages) two square
    roots and one reciprocal one each per stage (no log, no exp), plus the 2 square roots of ‖Ŵ1‖, ‖Ŵ2‖
    and the braking curve's one (`default` has brake = 0.5 since issue 19, derivation §4f)."""
    from anfc_jax.config import presets
    p = presets.get("default")
    anfc = R.step_counts_jaxpr(p, "anfc", "float64").per_sample
    pid = R.step_counts_jaxpr(p, "pid", "float64").per_sample
    assert (anfc["tanh"], anfc["rsqrt"], anfc["sqrt"]) == (24 + 6, 4 * 4, 2 * 4 * 4 + 2 + 1)
    assert "exp" not in anfc and "log" not in anfc
    assert pid["tanh"] == 24 and "exp" not in pid and "log" not in pid


def test_core_costs_remove_the_adds_around_each_op():
    import opcost
    wide = {"add": 0.1, "tanh": 1.0, "divide": 0.45, "mul": 0.04}  # ns, as op_ns measures them
    c = opcost.core_costs({k: {"wide_ns_per_element": v} for k, v in wide.items()})
    # add: 2 adds per evaluation (its own, the sum's); tanh(x + a), 1 / (x + a): 2 adds; x · a: 1 (the sum's)
    assert c["add"] == pytest.approx(0.05)
    assert c["tanh"] == pytest.approx(1.0 - 2 * 0.05)
    assert c["divide"] == pytest.approx(0.45 - 2 * 0.05)
    assert c["mul"] == pytest.approx(0.05)  # 0.04 - 0.05 < 0: taken as one add


def test_dot_counts_multiplies_and_adds():
    B = 97
    jp = jax.make_jaxpr(jax.vmap(lambda v, W: W @ v, in_axes=(0, None)))(jnp.ones((B, 6)), jnp.ones((3, 6)))
    # a 3 × 6 matrix times a 6-vector per sample: 18 multiplies, 3 × 5 adds
    assert _ops(R.count_jaxpr(jp, batch=B).per_sample) == {"mul": 18, "add": 15}
    f = jax.jit(jax.vmap(lambda v, W: jax.lax.fori_loop(0, 4, lambda i, v: jnp.tanh(W @ v), v), in_axes=(0, None)))
    h = R.count_hlo(f.lower(jnp.ones((64, 6)), jnp.ones((6, 6))).compile().as_text(), batch=64, steps=4)
    assert _ops(h.per_sample) == {"mul": 36, "add": 30, "tanh": 6}
