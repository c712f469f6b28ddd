"""JAX-ness: jitted step and rollout trace once; vmap over environments and params equals the unbatched call."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zmerge_jax.dynamics.neighbours import KeyLayout, find_neighbours, sort_keys
from zmerge_jax.rollout import scan_steps

STEPS = 60


def test_step_traces_once(small):
    sim, params, _ = small
    step = jax.jit(chex.assert_max_traces(sim.step, n=1))
    state = sim.reset(jax.random.PRNGKey(0), params)
    for i in range(3):
        state, _ = step(jax.random.PRNGKey(i), state, params)
    other = params.replace(traffic=params.traffic.replace(penetration_rate=jnp.float32(0.7)))
    step(jax.random.PRNGKey(9), state, other)  # new values, same shapes: no retrace


def test_rollout_traces_once_and_vmap_equals_unbatched(small):
    sim, params, _ = small

    def run(p, key):
        k0, k1 = jax.random.split(key)
        return scan_steps(sim, p, sim.reset(k0, p), k1, STEPS)

    batched = jax.jit(chex.assert_max_traces(lambda p, k: jax.vmap(run)(p, k), n=1))
    single = jax.jit(run)
    prs = jnp.array([0.0, 0.5, 1.0], jnp.float32)
    flows = jnp.array([3600.0, 1800.0, 5000.0], jnp.float32)
    stacked = jax.tree.map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), params)
    taus = jnp.array([1.0, 1.5, 0.8], jnp.float32)
    stacked = stacked.replace(traffic=stacked.traffic.replace(penetration_rate=prs, mainline_flow=flows),
                              driver=stacked.driver.replace(tau=taus))
    keys = jax.random.split(jax.random.PRNGKey(42), 3)
    final_b, (metrics_b, _) = batched(stacked, keys)
    batched(stacked, jax.random.split(jax.random.PRNGKey(43), 3))  # second call, no retrace
    for e in range(3):
        p_e = jax.tree.map(lambda a: a[e], stacked)
        final_e, (metrics_e, _) = single(p_e, keys[e])
        chex.assert_trees_all_close(jax.tree.map(lambda a: a[e], final_b), final_e, atol=1e-5)
        chex.assert_trees_all_close(jax.tree.map(lambda a: a[e], metrics_b), metrics_e, atol=1e-4)
    assert int(np.sum(np.asarray(final_b.counters.inserted))) > 0
    chex.assert_tree_all_finite(final_b.vehicles.x)


def test_neighbours_match_brute_force():
    rng = np.random.default_rng(0)
    n, lanes = 48, 3
    layout = KeyLayout.make(n, lanes)
    for _ in range(20):
        active = rng.random(n) < 0.7
        lane = rng.integers(0, lanes, n)
        x = rng.uniform(0, 320, n)
        keys = sort_keys(layout, jnp.asarray(active), jnp.asarray(lane), jnp.asarray(x, jnp.float32))
        assert (np.diff(np.asarray(keys).astype(np.int64)) >= 0).all()
        xq = np.floor(np.asarray(x, np.float32) * 256) / 256
        for target_offset in (-1, 0, 1):
            target = lane + target_offset
            valid = active & (target >= 0) & (target < lanes)
            lead, foll = find_neighbours(layout, keys, jnp.asarray(x, jnp.float32), jnp.arange(n), jnp.asarray(target),
                                         jnp.asarray(valid))
            for i in range(n):
                others = [j for j in range(n) if active[j] and j != i and lane[j] == target[i]]
                ahead = [j for j in others if xq[j] > xq[i]]
                behind = [j for j in others if xq[j] <= xq[i]]
                exp_lead = min(ahead, key=lambda j: xq[j]) if (valid[i] and ahead) else -1
                exp_foll = max(behind, key=lambda j: (xq[j], j)) if (valid[i] and behind) else -1
                assert int(lead.slot[i]) == exp_lead
                if target_offset != 0:
                    assert int(foll.slot[i]) == exp_foll


@pytest.mark.parametrize("n", [5, 31, 48, 100, 128, 200])
def test_count_at_most_is_searchsorted_right(n):
    """neighbours.count_at_most (splitter comparisons, then binary steps) equals searchsorted(side="right") for
    slot counts below, at and above a multiple of its block, with ties, INACTIVE keys and queries off both ends."""
    from zmerge_jax.dynamics.neighbours import INACTIVE_KEY, count_at_most
    rng = np.random.default_rng(n)
    keys = np.sort(np.concatenate([rng.integers(0, 50, n - n // 4), np.full(n // 4, INACTIVE_KEY)])).astype(np.int32)
    queries = np.concatenate([np.arange(-2, 53), [INACTIVE_KEY - 1, INACTIVE_KEY], keys]).astype(np.int32)
    got = jax.jit(lambda k, q: count_at_most(k, q))(jnp.asarray(keys), jnp.asarray(queries))
    np.testing.assert_array_equal(got, np.searchsorted(keys, queries, side="right"))
    scalar = jax.jit(lambda k, q: count_at_most(k, q))(jnp.asarray(keys), jnp.asarray(queries[3]))
    assert int(scalar) == int(np.searchsorted(keys, queries[3], side="right"))


def test_unrolled_threefry_gives_the_same_bits():
    """zmerge_jax._cpu_rng swaps the CPU lowering of Threefry for the fused one: the bits must not change."""
    from zmerge_jax import _cpu_rng
    assert _cpu_rng.UNROLLED_THREEFRY, (
        f"the fused CPU Threefry is not registered on JAX {jax.__version__}: either this JAX is not in "
        f"_cpu_rng.TESTED_JAX {_cpu_rng.TESTED_JAX} or its private lowering moved; check it (this test) and update "
        f"TESTED_JAX with constraints.txt")
    from jax._src.random import threefry2x32 as tf
    k1, k2 = np.uint32(0x12345678), np.uint32(0x9ABCDEF0)
    x1 = jnp.arange(257, dtype=jnp.uint32)
    x2 = x1 * np.uint32(2654435761)
    rolled = jax.jit(lambda a, b: tf._threefry2x32_lowering(k1, k2, a, b, use_rolled_loops=True))(x1, x2)
    registered = jax.jit(lambda a, b: tf.threefry2x32_p.bind(jnp.broadcast_to(k1, a.shape), jnp.broadcast_to(k2, a.shape),
                                                             a, b))(x1, x2)
    np.testing.assert_array_equal(np.asarray(rolled[0]), np.asarray(registered[0]))
    np.testing.assert_array_equal(np.asarray(rolled[1]), np.asarray(registered[1]))


def test_unrolled_threefry_is_guarded_by_jax_version():
    """_cpu_rng patches JAX's internals only on the minor versions it was checked on (and not when opted out)."""
    from zmerge_jax import _cpu_rng
    assert _cpu_rng.jax_minor("0.10.2") == (0, 10) and _cpu_rng.jax_minor("0.11.0rc1") == (0, 11)
    assert _cpu_rng.jax_minor("0.10.3.dev20270101") == (0, 10)
    assert _cpu_rng.jax_minor(jax.__version__) in _cpu_rng.TESTED_JAX, (
        f"JAX {jax.__version__} is not among the versions tested with the private Threefry lowering; pin it in "
        f"constraints.txt or check _cpu_rng against it")
    import pytest
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(jax, "__version__", "0.99.0")
        with pytest.warns(RuntimeWarning, match="not one the fused CPU Threefry was checked on"):
            assert not _cpu_rng.use_unrolled_threefry_on_cpu()
        mp.setenv(_cpu_rng.OPT_OUT_ENV, "1")
        mp.setattr(jax, "__version__", "0.10.2")
        assert not _cpu_rng.use_unrolled_threefry_on_cpu()


def test_argmax_first_equals_argmax_with_ties_and_all_minus_inf():
    """dynamics.gather.argmax_first is jnp.argmax (first of tied maxima; 0 where all are -inf), under vmap too."""
    from zmerge_jax.dynamics.gather import argmax_first
    rng = np.random.default_rng(2)
    vals = rng.integers(0, 4, (6, 16)).astype(np.float32)  # small integers: many ties
    vals[1] = -np.inf
    vals[2, ::3] = -np.inf
    vals[3, 5:] = vals[3, 5]  # a run of equal maxima after the start
    got = jax.jit(jax.vmap(argmax_first))(jnp.asarray(vals))
    np.testing.assert_array_equal(got, np.argmax(vals, axis=-1))
    assert got.dtype == jnp.int32 and int(got[1]) == 0


def test_flat_gathers_and_scatters_equal_plain_indexing_under_vmap():
    """dynamics.gather: the flattened batching rules give what plain indexing gives, batched or not, nested."""
    from zmerge_jax.dynamics.gather import scatter_max, scatter_min, scatter_set, take
    rng = np.random.default_rng(1)
    b1, b2, n = 3, 4, 16
    vals = jnp.asarray(rng.normal(size=(b1, b2, n)), jnp.float32)
    rows = jnp.asarray(rng.normal(size=(b1, b2, n, 2)), jnp.float32)
    idx = jnp.asarray(rng.integers(0, n, (b1, b2, n)), jnp.int32)
    # A permutation with some entries >= n (dropped): no two updates of one target, so "set" is deterministic.
    perm = np.argsort(rng.random((b1, b2, n)), axis=-1)
    drop_idx = jnp.asarray(np.where(rng.random((b1, b2, n)) < 0.3, n + 2, perm), jnp.int32)
    upd = jnp.asarray(rng.normal(size=(b1, b2, n)), jnp.float32)

    def twice(f, axes):
        return jax.jit(jax.vmap(jax.vmap(f, in_axes=axes), in_axes=axes))

    np.testing.assert_array_equal(twice(take, (0, 0))(vals, idx), jax.vmap(jax.vmap(lambda v, i: v[i]))(vals, idx))
    np.testing.assert_array_equal(twice(take, (0, 0))(rows, idx), jax.vmap(jax.vmap(lambda v, i: v[i]))(rows, idx))
    np.testing.assert_array_equal(twice(take, (None, 0))(vals[0, 0], idx), vals[0, 0][idx])
    np.testing.assert_array_equal(twice(take, (0, None))(vals, idx[0, 0]), vals[:, :, idx[0, 0]])
    for ours, op in ((scatter_set, "set"), (scatter_min, "min"), (scatter_max, "max")):
        plain = jax.vmap(jax.vmap(lambda v, i, u: getattr(v.at[i], op)(u, mode="drop")))
        np.testing.assert_array_equal(twice(ours, (0, 0, 0))(vals, drop_idx, upd), plain(vals, drop_idx, upd))
        np.testing.assert_array_equal(twice(ours, (None, 0, None))(vals[0, 0], drop_idx, upd[0, 0]),
                                      plain(jnp.broadcast_to(vals[0, 0], vals.shape), drop_idx,
                                            jnp.broadcast_to(upd[0, 0], upd.shape)))


def test_prefix_count_equals_cumsum_under_vmap():
    """dynamics.gather.prefix_count (shifted adds) is jnp.cumsum of a bool row, also at lengths that are not powers
    of two."""
    from zmerge_jax.dynamics.gather import prefix_count
    rng = np.random.default_rng(4)
    for n in (1, 5, 128):
        flags = rng.random((3, n)) < 0.5
        got = jax.jit(jax.vmap(prefix_count))(jnp.asarray(flags))
        np.testing.assert_array_equal(got, np.cumsum(flags, axis=-1))
        assert got.dtype == jnp.int32


def test_materialize_flags_returns_the_flags_under_vmap():
    """dynamics.gather.materialize_flags packs bools into the bits of one int32 array, stores it and unpacks: the
    same flags, for 1 and 31 of them, batched; 0 or 32 flags are refused by name."""
    from zmerge_jax.dynamics.gather import materialize_flags
    rng = np.random.default_rng(5)
    for k in (1, 31):
        flags = rng.random((k, 3, 7)) < 0.5
        got = jax.jit(jax.vmap(lambda *f: materialize_flags(*f)))(*jnp.asarray(flags))
        assert len(got) == k and all(g.dtype == jnp.bool_ for g in got)
        np.testing.assert_array_equal(np.stack(got), flags)
    for k in (0, 32):
        with pytest.raises(ValueError, match="1 to 31 flags"):
            materialize_flags(*([jnp.zeros(3, bool)] * k))


def test_idm_free_term_squares_at_delta_4_and_powers_otherwise(small):
    """idm.free_term: (v / v0)^delta, by two squarings at delta 4 (one branch) and the float power elsewhere, also
    with the parameters batched (both branches, selected)."""
    from zmerge_jax.dynamics import idm
    _, params, _ = small
    v = jnp.linspace(0.0, 40.0, 9)
    for delta in (4.0, 2.5):
        d = params.driver.replace(delta=jnp.float32(delta))
        np.testing.assert_allclose(jax.jit(idm.free_term)(d, v, 32.0), (np.asarray(v) / 32.0) ** delta, rtol=1e-6)
    got = jax.vmap(lambda delta: idm.free_term(params.driver.replace(delta=delta), v, 32.0))(
        jnp.array([4.0, 2.5], jnp.float32))
    np.testing.assert_allclose(got, (np.asarray(v)[None] / 32.0) ** np.array([[4.0], [2.5]]), rtol=1e-6)
