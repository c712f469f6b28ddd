"""Leaders and followers by one sort of packed integer keys.

A key packs (lane, quantised x, slot) into one int32, so one ascending sort orders the vehicles by
lane and then by position, and ``searchsorted`` finds the leader and follower of any position in any
lane. Measured here: XLA's CPU sort of 128 packed int32 keys is about 4x faster than a key-value sort
of float keys (BENCHMARKS.md). Positions are quantised to 1/256 m; two vehicles of one lane that
close overlap and are removed as a collision anyway.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from zmerge_jax.dynamics.gather import materialize, prefix_count, scatter_set, take

X_SCALE = 256.0  # quantisation steps per metre
INACTIVE_KEY = 2 ** 31 - 1  # an empty slot; its lane field is >= num_lanes


class KeyLayout(NamedTuple):
    """Static bit layout of the packed keys for ``num_slots`` slots and ``num_lanes`` lanes."""

    slot_bits: int
    x_bits: int
    num_lanes: int

    @classmethod
    def make(cls, num_slots: int, num_lanes: int) -> "KeyLayout":
        slot_bits = max(1, math.ceil(math.log2(num_slots)))
        lane_bits = max(1, math.ceil(math.log2(num_lanes + 1)))  # one code for "inactive"
        x_bits = 31 - slot_bits - lane_bits
        if x_bits < 16:
            raise ValueError(f"too many slots ({num_slots}) or lanes ({num_lanes}) for int32 keys")
        return cls(slot_bits, x_bits, num_lanes)

    @property
    def max_x(self) -> float:
        return (2 ** self.x_bits - 1) / X_SCALE

    def pack(self, lane, x, slot):
        xq = jnp.clip(jnp.floor(x * X_SCALE), 0, 2 ** self.x_bits - 1).astype(jnp.int32)
        return ((lane.astype(jnp.int32) << self.x_bits | xq) << self.slot_bits) | slot.astype(jnp.int32)

    def keys(self, active, lane, x):
        """(N,) unsorted keys; inactive slots get ``INACTIVE_KEY`` and sort last."""
        slots = jnp.arange(active.shape[-1], dtype=jnp.int32)
        return jnp.where(active, self.pack(lane, x, slots), INACTIVE_KEY)

    def slot(self, key):
        return key & (2 ** self.slot_bits - 1)

    def lane(self, key):
        return key >> (self.x_bits + self.slot_bits)


def sort_keys(layout: KeyLayout, active, lane, x):
    """(N,) ascending packed keys of the current arrangement."""
    return jnp.sort(layout.keys(active, lane, x))


class Neighbour(NamedTuple):
    """Leader or follower in some lane, per querying slot."""

    slot: jax.Array    # (Q,) int32, -1 if none
    exists: jax.Array  # (Q,) bool


SPLITTERS = 32  # keys compared with every query at once before the binary steps of ``count_at_most``


def count_at_most(sorted_keys, query):
    """Number of ``sorted_keys`` <= ``query`` (``jnp.searchsorted(..., side="right")``).

    First the query is compared with about ``SPLITTERS`` evenly spaced keys, the last of each block of ``block``
    (a power of two) keys: since the keys are sorted, the count of those at most the query, times ``block``, is
    the count to within one block. A branchless binary search of ``block / 2, ..., 1`` finishes it. The
    comparisons are one elementwise pass (every key a scalar per environment), where each binary step is a
    gather of its own; on the CPU at 128 slots (``block`` 4: 32 comparisons, 2 steps) it is about 2.5x faster than
    the 8-step search over all keys (BENCHMARKS.md 2026-12-21, session 17), with the same counts. The counts are
    stored once (``materialize``): XLA's CPU backend otherwise fuses the 32 comparisons into every consumer of a
    count (each gather of a neighbour key, each scatter of a neighbour column) and recomputes them there, about
    twenty times over in the lane-change phase (BENCHMARKS.md 2026-12-22, session 22)."""
    n = sorted_keys.shape[-1]
    block = 1 << max(0, (n // SPLITTERS).bit_length() - 1)
    pos = jnp.zeros(jnp.shape(query), jnp.int32)
    for j in range(n // block):  # static: the last key of each whole block
        pos = pos + (sorted_keys[(j + 1) * block - 1] <= query).astype(jnp.int32)
    pos = pos * block  # the count is in [pos, pos + block - 1], or in [pos, n] past the last whole block
    step = block >> 1  # the steps sum to block - 1
    while step:
        cand = jnp.minimum(pos + step, n)
        pos = jnp.where(take(sorted_keys, cand - 1) <= query, cand, pos)
        step >>= 1
    return materialize(pos.reshape(-1)).reshape(pos.shape)


def find_neighbours(layout: KeyLayout, sorted_keys, x, self_slot, target_lane, valid):
    """Leader (first vehicle ahead) and follower (first behind) of position ``x`` in ``target_lane``.

    ``self_slot`` is excluded (for queries in the own lane). Queries where ``valid`` is False return
    no neighbour. All arguments broadcast to (Q,); returns ``(leader, follower)``.
    """
    n = sorted_keys.shape[-1]
    target = jnp.clip(target_lane, 0, layout.num_lanes - 1)
    # Query: the largest key at this (lane, xq); everything at or behind x sorts before it.
    query = layout.pack(target, x, jnp.full_like(self_slot, 2 ** layout.slot_bits - 1))
    pos = count_at_most(sorted_keys, query)
    lead_key = take(sorted_keys, jnp.minimum(pos, n - 1))
    lead_ok = valid & (pos < n) & (layout.lane(lead_key) == target)
    # Follower: the entry before the query, skipping self.
    f1 = take(sorted_keys, jnp.maximum(pos - 1, 0))
    f1_is_self = layout.slot(f1) == self_slot
    fpos = jnp.where(f1_is_self, pos - 2, pos - 1)
    f_key = take(sorted_keys, jnp.maximum(fpos, 0))
    foll_ok = valid & (fpos >= 0) & (layout.lane(f_key) == target)
    leader = Neighbour(jnp.where(lead_ok, layout.slot(lead_key), -1), lead_ok)
    follower = Neighbour(jnp.where(foll_ok, layout.slot(f_key), -1), foll_ok)
    return leader, follower


def compact(sorted_keys, keep):
    """Drop the entries of ``sorted_keys`` where ``keep`` is False, keeping the order (stable partition).

    ``keep`` is in sorted order. Returns keys of the same shape, dropped entries as ``INACTIVE_KEY`` at the end.
    """
    n = sorted_keys.shape[-1]
    kept = prefix_count(keep) - 1
    pos = jnp.where(keep, kept, n - 1)
    out = jnp.full_like(sorted_keys, INACTIVE_KEY)
    # Dropped entries all write INACTIVE_KEY to the last position; kept ones to their rank.
    return scatter_set(out, pos, jnp.where(keep, sorted_keys, INACTIVE_KEY))


def own_lane_neighbours(layout: KeyLayout, sorted_keys):
    """(leader, follower) of every slot in its own lane, read off the sorted order (no search).

    Returns two ``Neighbour`` of shape (N,); empty slots have none.
    """
    return lane_neighbours(layout, sorted_keys, ())


def restrict(nb: Neighbour, valid) -> Neighbour:
    """``nb`` where ``valid``, no neighbour elsewhere."""
    ok = nb.exists & valid
    return Neighbour(jnp.where(ok, nb.slot, -1), ok)


def lane_neighbours(layout: KeyLayout, sorted_keys, offsets=(1, -1)):
    """Own-lane leader and follower of every slot, then leader and follower in lane + ``offset`` per offset.

    Equal to ``own_lane_neighbours`` and to ``find_neighbours`` at the slot's own (lane, x) in lane + offset
    (where that lane exists; masks like ``lanes_adjacent`` are the caller's, e.g. with ``restrict``). The
    searches run in sorted order with queries made from the keys themselves, and one scatter per column puts
    it back in slot order, so each result is stored once (XLA does not recompute a scatter in each
    consumer). Returns a tuple of ``Neighbour`` of shape (N,): leader, follower, then per offset.
    """
    n = sorted_keys.shape[-1]
    slot = layout.slot(sorted_keys)
    lane = layout.lane(sorted_keys)
    valid = lane < layout.num_lanes
    same_next = jnp.concatenate([lane[1:] == lane[:-1], jnp.zeros((1,), bool)]) & valid
    same_prev = jnp.concatenate([jnp.zeros((1,), bool), lane[1:] == lane[:-1]]) & valid
    cols = [jnp.where(same_next, jnp.roll(slot, -1), -1), jnp.where(same_prev, jnp.roll(slot, 1), -1)]
    top = sorted_keys | (2 ** layout.slot_bits - 1)  # the largest key at this (lane, xq)
    lane_unit = 1 << (layout.x_bits + layout.slot_bits)
    for offset in offsets:
        target = lane + offset
        ok = valid & (target >= 0) & (target < layout.num_lanes)
        pos = count_at_most(sorted_keys, top + offset * lane_unit)  # everything at or behind xq in the target lane
        lead_key = take(sorted_keys, jnp.minimum(pos, n - 1))
        foll_key = take(sorted_keys, jnp.maximum(pos - 1, 0))
        lead_ok = ok & (pos < n) & (layout.lane(lead_key) == target)
        foll_ok = ok & (pos >= 1) & (layout.lane(foll_key) == target)
        cols += [jnp.where(lead_ok, layout.slot(lead_key), -1), jnp.where(foll_ok, layout.slot(foll_key), -1)]
    # One scatter per column: a single (N, K) scatter of the stacked columns was slower (XLA fused every
    # column's search into the stack, one scalar pass over N x K entries; BENCHMARKS.md).
    dest = jnp.where(valid, slot, n)
    in_slot_order = (scatter_set(jnp.full((n,), -1, jnp.int32), dest, col) for col in cols)
    return tuple(Neighbour(col, col >= 0) for col in in_slot_order)


def next_edge_leaders(layout: KeyLayout, sorted_keys, lane, x, boundaries, values):
    """Per slot, ``values`` (a tuple of (N,) arrays, e.g. x and v) of the first vehicle of its own lane past the next
    of ``boundaries`` ahead of it, and whether there is one: SUMO's planMove follows, besides the leader on its lane,
    the last vehicle on the next lane of its route (docs/model.md step 1).

    ``boundaries``: the x where one edge ends and the next begins (ascending, a static number of them); a slot
    past the last has none. The (lane, boundary) table is ``num_lanes x len(boundaries)`` searches; each slot picks
    its entry by a select over that small table (no per-slot gather). The vehicle may be the slot's own-lane
    leader (where nothing is between). Returns ``(exists, *values)``, each (N,)."""
    b = jnp.stack([jnp.asarray(v, jnp.float32) for v in boundaries])
    nb, nl = b.shape[0], layout.num_lanes
    q_lane = jnp.repeat(jnp.arange(nl, dtype=jnp.int32), nb)
    lead, _ = find_neighbours(layout, sorted_keys, jnp.tile(b, nl), jnp.full((nl * nb,), -1, jnp.int32), q_lane,
                              jnp.ones((nl * nb,), bool))
    tables = [take(val, jnp.maximum(lead.slot, 0)) for val in values]
    k = jnp.sum(x[..., None] >= b, axis=-1).astype(jnp.int32)   # boundaries at or behind the slot
    idx = jnp.where(k < nb, jnp.clip(lane, 0, nl - 1) * nb + k, -1)
    exists = jnp.zeros(x.shape, bool)
    out = [jnp.zeros(x.shape, val.dtype) for val in values]
    for e in range(nl * nb):  # static: a handful of entries
        here = idx == e
        exists = exists | (here & lead.exists[e])
        out = [jnp.where(here, t[e], o) for t, o in zip(tables, out)]
    return (exists, *out)
