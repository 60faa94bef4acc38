"""Seeded reference families: deterministic, chunk-independent, from rest, feasible."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anfc_jax.experiments import families
from anfc_jax.sim import references


def _one(refs, i):
    return jax.tree_util.tree_map(lambda x: x[i], refs)


def _leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


H, N = 6.0, 10  # one horizon and one batch size: the peak search (jitted per shape) compiles once


@pytest.fixture(scope="module")
def batch():
    return families.generate(range(N), families.FAMILIES, seed=7, horizon=H, ramp=1.0)


def test_deterministic_and_chunk_independent(batch):
    refs, fams = batch
    again, fams2 = families.generate(range(N), families.FAMILIES, seed=7, horizon=H, ramp=1.0)
    assert _leaves_equal(refs, again) and fams == fams2
    part, _ = families.generate([3, 8], families.FAMILIES, seed=7, horizon=H, ramp=1.0)
    sub = jax.tree_util.tree_map(lambda x: x[np.array([3, 8])], refs)
    assert _leaves_equal(part, sub)
    other, _ = families.generate(range(N), families.FAMILIES, seed=8, horizon=H, ramp=1.0)
    assert not np.allclose(other.amp, refs.amp)
    assert fams == list(families.FAMILIES) * 2


@pytest.mark.parametrize("ramp", [1.0, 0.5])
def test_start_from_rest_and_exact_derivative(ramp):
    refs, fams = families.generate(range(N), families.FAMILIES, seed=1, horizon=H, ramp=ramp)
    for i in range(N):
        r = _one(refs, i)
        x0, d0 = references.value_and_derivative(r, jnp.zeros(()))
        assert abs(float(x0)) < 1e-12 and abs(float(d0)) < 1e-12, fams[i]
        # the derivative is exact: matches a central difference at an arbitrary time
        t, eps = 2.37, 1e-5
        fd = (references.value(r, t + eps) - references.value(r, t - eps)) / (2 * eps)
        _, d = references.value_and_derivative(r, jnp.asarray(t))
        np.testing.assert_allclose(float(d), float(fd), rtol=1e-6, atol=1e-7)
        assert float(jnp.max(jnp.abs(r.amp))) + abs(float(r.chirp_amp)) + float(jnp.max(jnp.abs(r.move_dx))) > 0.05


def test_raw_p2p_still_starts_at_rest():
    refs = families.generate_family("p2p", N, seed=2, horizon=H, ramp=0.0)
    for i in range(N):
        x0, d0 = references.value_and_derivative(_one(refs, i), jnp.zeros(()))
        assert float(x0) == 0.0 and float(d0) == 0.0
        r = _one(refs, i)
        ends = np.asarray(r.move_t0 + r.move_dur)[np.asarray(r.move_dx) != 0]
        assert ends.size >= 2 and ends.max() <= 0.95 * H  # every move ends inside the horizon


def test_feasible_speed_and_acceleration(batch):
    refs, fams = batch
    v, a = families.peaks(refs, H)
    assert np.all(v <= families.V_MAX * (1 + 1e-6)) and np.all(a <= families.A_MAX * (1 + 1e-6))
    # the scaling is active: some references sit on a limit (an unscaled 10 rad sine would not)
    on_limit = np.isclose(v, families.V_MAX, rtol=1e-3) | np.isclose(a, families.A_MAX, rtol=1e-3)
    assert on_limit.sum() >= 3


def test_peak_table_blocks_and_chunks_equal_one_program_and_do_not_depend_on_the_batch():
    """The peak search runs in blocks of PEAK_BLOCK references and chunks of PEAK_CHUNK grid points:
    a batch of 19 (one block and a padded one) on a horizon of 3 chunks (the last one padded) gives
    the maxima of one program over the whole batch and grid (a dropped chunk or row would miss
    them), and a case's row does not depend on the cases beside it."""
    h = 1.2 * families.PEAK_CHUNK * families.GRID_DT * 2  # 4916 grid points: 3 chunks
    raw = [families._draw(families.family_of(i, families.FAMILIES), np.random.default_rng([9, 0, i]), h, 0.5)
           for i in range(19)]
    refs = references.stack(raw)
    J, b = np.linspace(0.1, 0.3, 19), np.linspace(0.0, 0.05, 19)
    t = families.peak_table(refs, h, J, b)
    ts = jnp.linspace(0.0, h, int(np.ceil(h / families.GRID_DT)) + 1)
    v, a = jax.vmap(lambda r: families.derivatives(r, ts))(refs)
    want = np.stack([np.max(np.abs(v), 1), np.max(np.abs(a), 1), np.max(np.abs(J[:, None] * a + b[:, None] * v), 1)], 1)
    np.testing.assert_allclose(t, want, rtol=1e-14)
    assert np.argmax(np.abs(np.asarray(a[0]))) > 2 * families.PEAK_CHUNK or \
        np.any(np.argmax(np.abs(np.asarray(a)), 1) > 2 * families.PEAK_CHUNK)  # the last chunk holds maxima
    alone = families.peak_table(jax.tree_util.tree_map(lambda x: x[17:18], refs), h, J[17], b[17])
    np.testing.assert_array_equal(alone[0], t[17])


def test_family_specific_structure():
    bl = families.generate_family("bandlimited", N, seed=3, horizon=H)
    assert np.all(np.asarray(bl.freq) <= 0.8) and np.all(np.asarray(bl.freq) > 0)
    assert np.all(np.count_nonzero(np.asarray(bl.amp), axis=1) == references.N_SINES)
    ch = families.generate_family("chirp", N, seed=3, horizon=H)
    np.testing.assert_array_equal(np.asarray(ch.chirp_T), H)
    assert np.all(np.asarray(ch.chirp_f1) > np.asarray(ch.chirp_f0))
    ms = families.generate_family("multisine", N, seed=3, horizon=H)
    n = np.count_nonzero(np.asarray(ms.amp), axis=1)
    assert np.all((n >= 2) & (n <= 4))
    s = families.generate_family("sine", N, seed=3, horizon=H)
    assert np.all(np.count_nonzero(np.asarray(s.amp), axis=1) == 1)
    assert np.all((1 / np.asarray(s.freq)[:, 0] >= 2.0) & (1 / np.asarray(s.freq)[:, 0] <= 8.0))


@pytest.mark.parametrize("bad", [("sine", "square"), (), ("sine", "sine")])
def test_bad_family_names(bad):
    with pytest.raises(ValueError, match="famil"):
        families.generate(range(2), bad, seed=0, horizon=H)
