"""Gathers and scatters along the slot axis that stay cheap under ``vmap`` on the CPU.

``vmap`` turns ``values[index]`` into a gather with batching dimensions, which XLA's CPU backend
rewrites into an explicit (batch, index) pair per element: an extra concatenation kernel and a
two-dimensional gather for every gathered field. Here the batched rule instead flattens the batch
into the slot axis and gathers with ``index + batch * num_slots``: the offset fuses into the index
computation and the gather is one-dimensional. The values are the same; only the compiled code
differs. Nested ``vmap`` (environments x parameters) applies the rule once per level.

Indices must be in bounds (``0 <= index < values.shape[0]``); callers clamp missing neighbours
(-1) to 0 and mask the result.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def _batch_offsets(axis_size: int, n: int, ndim: int):
    """(B, 1, ..., 1) offsets b * n to flatten a batch of length-n axes."""
    return (jnp.arange(axis_size, dtype=jnp.int32) * n).reshape((axis_size,) + (1,) * (ndim - 1))


@jax.custom_batching.custom_vmap
def take(values, index):
    """``values[index]`` along axis 0 (``index`` any shape of int32, in bounds)."""
    return values.at[index].get(mode="promise_in_bounds")


@take.def_vmap
def _take_vmap(axis_size, in_batched, values, index):
    values_batched, index_batched = in_batched
    if not values_batched:
        return take(values, index), True  # one table for the whole batch: a plain gather
    if not index_batched:
        index = jnp.broadcast_to(index, (axis_size,) + jnp.shape(index))
    n = values.shape[1]
    flat = values.reshape((axis_size * n,) + values.shape[2:])
    index = index.astype(jnp.int32) + _batch_offsets(axis_size, n, index.ndim)
    return take(flat, index), True


def _scatter(op: str):
    """``values.at[index].<op>(updates, mode="drop")`` along axis 0, with the same flattened batching.

    ``index`` may be out of bounds (``>= values.shape[0]``): those updates are dropped.
    """
    def apply(values, index, updates):
        return getattr(values.at[index], op)(updates, mode="drop")

    @jax.custom_batching.custom_vmap
    def scatter(values, index, updates):
        return apply(values, index, updates)

    @scatter.def_vmap
    def _scatter_vmap(axis_size, in_batched, values, index, updates):
        values_batched, index_batched, updates_batched = in_batched
        if not values_batched:
            values = jnp.broadcast_to(values, (axis_size,) + values.shape)
        if not index_batched:
            index = jnp.broadcast_to(index, (axis_size,) + jnp.shape(index))
        if not updates_batched:
            updates = jnp.broadcast_to(updates, (axis_size,) + jnp.shape(updates))
        n = values.shape[1]
        index = index.astype(jnp.int32)
        # Out-of-range entries go to index -1 of the flat array after offsetting: map them past its end.
        flat_index = jnp.where((index >= 0) & (index < n), index + _batch_offsets(axis_size, n, index.ndim),
                               axis_size * n)
        flat = values.reshape((axis_size * n,) + values.shape[2:])
        out = scatter(flat, flat_index, updates)
        return out.reshape(values.shape), True

    return scatter


scatter_set = _scatter("set")
scatter_min = _scatter("min")
scatter_max = _scatter("max")


def argmax_first(values):
    """``jnp.argmax(values)`` of a 1-D array (the first index of the largest value; 0 if all are -inf), as two
    plain reductions: XLA's CPU backend runs the (value, index) pair reduction of ``argmax`` as a scalar loop,
    several times slower than a max and a min (BENCHMARKS.md 2026-12-21, session 17). No NaN expected."""
    n = values.shape[0]
    best = jnp.max(values)
    return jnp.min(jnp.where(values == best, jnp.arange(n, dtype=jnp.int32), n)).astype(jnp.int32)


def materialize(values):
    """``values`` unchanged, computed once: an identity scatter, which XLA's CPU backend does not fuse.

    XLA fuses cheap elementwise producers into every consumer and recomputes them there; a long cheap
    chain (e.g. the Threefry hash behind random draws) read by many consumers is cheaper stored once.
    """
    return scatter_set(jnp.zeros_like(values), jnp.arange(values.shape[0], dtype=jnp.int32), values)


def prefix_count(flags):
    """``jnp.cumsum(flags)`` of a 1-D bool (or small int) array, as int32: ``log2(n)`` shifted adds.

    XLA's CPU backend lowers ``cumsum`` to two reduce-windows that run as scalar loops; along 128 slots the
    shifted adds are about 2.3x faster (BENCHMARKS.md 2026-12-21, session 21). Exact (integers)."""
    c = flags.astype(jnp.int32)
    n, shift = c.shape[0], 1
    while shift < n:  # static
        c = c + jnp.concatenate([jnp.zeros((shift,), jnp.int32), c[:-shift]])
        shift *= 2
    return c


def materialize_flags(*flags):
    """The bool arrays ``flags`` (same shape, at most 31) unchanged, computed once: packed as bits of one int32
    array, stored by one ``materialize`` and unpacked (a shift and a mask each). Cheaper than a scatter per flag
    where several decisions share a long chain that XLA would otherwise recompute in each consumer."""
    if not 0 < len(flags) <= 31:
        raise ValueError(f"materialize_flags takes 1 to 31 flags, got {len(flags)}")
    bits = sum(f.astype(jnp.int32) << k for k, f in enumerate(flags))
    stored = materialize(bits.reshape(-1)).reshape(bits.shape)
    return tuple((stored >> k) & 1 == 1 for k in range(len(flags)))
