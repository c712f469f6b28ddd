"""The AV observation (42 numbers, the paper's state), one pure function for both simulators.

Layout of ``observe(...)[i]`` (docs/environment.md has the same table):

| index | meaning | normalisation |
|---|---|---|
| 0-7 | RSU: mean speed and density of the pre-merging, merging and ramp zones; queue of the acceleration lane; queue of the pre-merging mainline | speed / speed_limit (an empty zone reads 1, free flow); density = vehicles x (length + minGap) / (zone length x lanes), the share of jam density; queue / zone capacity in vehicles |
| 8-11 | ego: speed, acceleration, lane, time to the MP | v / speed_limit; a / emergency_decel clipped to [-1, 1]; lane / (lanes - 1); (merge_start - x) / max(v, min_speed_for_time) / time_scale clipped to [-1, 1] |
| 12-41 | 6 neighbours x (speed, acceleration, lane, time to the MP, distance): own-lane leader, own-lane follower, left leader, left follower, right leader, right follower | as for ego; distance = (x_n - x) / v2v_range |

A neighbour is the nearest vehicle ahead (leader) or behind (follower) in that lane within the V2V range;
"left" is lane + 1 and "right" lane - 1 wherever those lanes exist (V2V does not need the lanes to be
side by side: a ramp vehicle sees the mainline). A missing neighbour reads (0, 0, -1, 0, +1) for a leader
and (0, 0, -1, 0, -1) for a follower: lane -1 marks it missing, and the distance says "far".
The RSU sits at the merging point and counts vehicles within the V2X range; an AV outside that range
reads 0 for all 8 RSU numbers. RSU numbers reach the AVs through ``V2XChannel`` (period, latency, loss).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from zmerge_jax.dynamics.gather import materialize, take
from zmerge_jax.dynamics.neighbours import KeyLayout, lane_neighbours, restrict
from zmerge_jax.metrics import queue_lengths
from zmerge_jax.types import SimParams, VehicleState

OBS_DIM = 42
NUM_RSU = 8
NUM_EGO = 4
NUM_NEIGHBOURS = 6
NUM_NEIGHBOUR_FEATURES = 5
RSU_SLICE = slice(0, NUM_RSU)
EGO_SLICE = slice(NUM_RSU, NUM_RSU + NUM_EGO)
NEIGHBOUR_ORDER = ("leader", "follower", "left_leader", "left_follower", "right_leader", "right_follower")
# What a missing neighbour reads, per NEIGHBOUR_ORDER entry: lane -1, distance +1 (leaders) / -1 (followers).
MISSING_NEIGHBOUR = np.array([[0.0, 0.0, -1.0, 0.0, 1.0 if k % 2 == 0 else -1.0] for k in range(NUM_NEIGHBOURS)],
                             np.float32)


def _zone_stats(params: SimParams, veh: VehicleState, in_zone, zone_length, lanes):
    d, limit = params.driver, params.road.speed_limit
    count = jnp.sum(in_zone)
    speed = jnp.where(count > 0, jnp.sum(jnp.where(in_zone, veh.v, 0.0)) / jnp.maximum(count, 1), limit)
    density = count * (d.length + d.min_gap) / (zone_length * lanes)
    return speed / limit, density


def rsu_numbers(params: SimParams, veh: VehicleState, num_lanes: int):
    """(8,) the RSU's zone summaries, normalised (module docstring)."""
    road, d = params.road, params.driver
    seen = veh.active & (jnp.abs(veh.x - road.merge_start) <= params.v2x.v2x_range)
    mainline = veh.lane >= 1
    pre = seen & mainline & (veh.x >= road.warmup_end) & (veh.x < road.merge_start)
    merge = seen & (veh.x >= road.merge_start) & (veh.x <= road.accel_lane_end)
    ramp = seen & (veh.lane == 0) & (veh.x < road.merge_start)
    n_main = num_lanes - 1
    pre_len = road.merge_start - road.warmup_end
    acc_len = road.accel_lane_end - road.merge_start
    pre_v, pre_k = _zone_stats(params, veh, pre, pre_len, n_main)
    mer_v, mer_k = _zone_stats(params, veh, merge, acc_len, n_main + 1)
    ram_v, ram_k = _zone_stats(params, veh, ramp, road.merge_start - road.ramp_start, 1)
    q_acc, q_pre, _ = queue_lengths(params, veh.replace(active=seen), num_lanes)
    spacing = d.length + d.min_gap
    return jnp.stack([pre_v, pre_k, mer_v, mer_k, ram_v, ram_k,
                      q_acc * spacing / acc_len, q_pre * spacing / (pre_len * n_main)]).astype(jnp.float32)


def _time_to_merge_point(params: SimParams, x, v):
    t = (params.road.merge_start - x) / jnp.maximum(v, params.env.min_speed_for_time)
    return jnp.clip(t / params.env.time_scale, -1.0, 1.0)


def _vehicle_features(params: SimParams, veh: VehicleState, num_lanes: int):
    """(4, N): speed, acceleration, lane, time to the MP of every slot, normalised."""
    d = params.driver
    return jnp.stack([veh.v / params.road.speed_limit,
                      jnp.clip(veh.accel / d.emergency_decel, -1.0, 1.0),
                      veh.lane / max(num_lanes - 1, 1),
                      _time_to_merge_point(params, veh.x, veh.v)])


def neighbour_slots(layout: KeyLayout, veh: VehicleState, sorted_keys):
    """The six V2V neighbours of every slot, in ``NEIGHBOUR_ORDER`` (before the range check)."""
    lead, foll, l_lead, l_foll, r_lead, r_foll = lane_neighbours(layout, sorted_keys, (1, -1))
    left = veh.active & (veh.lane + 1 < layout.num_lanes)
    right = veh.active & (veh.lane >= 1)
    return (lead, foll, restrict(l_lead, left), restrict(l_foll, left), restrict(r_lead, right),
            restrict(r_foll, right))


def observe(params: SimParams, layout: KeyLayout, veh: VehicleState, sorted_keys, rsu, rsu_visible=True,
            neighbours=None):
    """(N, 42) observations of every slot (meaningful for active AVs).

    ``rsu``: (N, 8) RSU numbers as received by each vehicle; ``rsu_visible`` False zeroes them (baseline-3).
    ``sorted_keys`` must match ``veh`` (``neighbours.sort_keys``); ``neighbours`` may pass
    ``neighbour_slots(layout, veh, sorted_keys)`` when the caller has it already.
    """
    num_lanes = layout.num_lanes
    if neighbours is None:
        neighbours = neighbour_slots(layout, veh, sorted_keys)
    # (4, N) stored once: every neighbour column gathers from it (XLA would recompute it in each).
    feats = materialize(_vehicle_features(params, veh, num_lanes))
    in_range = veh.active & (jnp.abs(veh.x - params.road.merge_start) <= params.v2x.v2x_range)
    rsu = jnp.where(in_range[:, None] & rsu_visible, rsu, 0.0)
    # Built column by column, (42, N), and transposed once: XLA writes each column as one vectorised
    # pass instead of choosing a source per entry of an (N, 42) concatenation. Each column is masked
    # before the stack: masking the stacked table fused the select into the transpose (slower, BENCHMARKS.md).
    cols = list(rsu.T) + list(feats)
    for k, nb in enumerate(neighbours):
        j = jnp.maximum(nb.slot, 0)
        dx = take(veh.x, j) - veh.x
        present = nb.exists & (jnp.abs(dx) <= params.v2x.v2v_range)
        values = [take(f, j) for f in feats] + [dx / params.v2x.v2v_range]
        cols += [jnp.where(present, value, missing) for value, missing in zip(values, MISSING_NEIGHBOUR[k])]
    return jnp.stack([jnp.where(veh.active, col, 0.0) for col in cols]).T


@struct.dataclass
class V2XChannel:
    """RSU broadcasts as the AVs receive them: update period, latency in steps, per-vehicle packet loss."""

    history: jax.Array   # (latency + 1, 8) broadcasts of the last steps, newest first
    fresh: jax.Array     # (latency + 1,) bool, whether that step was an RSU update
    received: jax.Array  # (N, 8) last value each vehicle received

    @classmethod
    def init(cls, rsu, num_slots: int, latency_steps: int) -> "V2XChannel":
        return cls(history=jnp.broadcast_to(rsu, (latency_steps + 1, NUM_RSU)),
                   fresh=jnp.ones((latency_steps + 1,), bool),
                   received=jnp.broadcast_to(rsu, (num_slots, NUM_RSU)))

    def update(self, key, params: SimParams, rsu, step, period_steps: int, joined, lossy: bool = True) -> "V2XChannel":
        """Broadcast ``rsu`` if ``step`` is an update step; deliver the broadcast of ``latency`` steps ago.

        ``joined``: (N,) slots that entered this step and start from the delivered value. ``lossy`` False
        (static) skips drawing packet losses when the configured loss is 0.
        """
        is_update = (step % period_steps) == 0
        history = jnp.concatenate([rsu[None], self.history[:-1]])
        fresh = jnp.concatenate([is_update[None], self.fresh[:-1]])
        delivered, arrives = history[-1], fresh[-1]
        if lossy:
            kept = jax.random.bernoulli(key, 1.0 - params.v2x.packet_loss, (self.received.shape[0],))
        else:
            kept = jnp.ones((self.received.shape[0],), bool)
        take = (arrives & kept) | joined
        received = jnp.where(take[:, None], delivered, self.received)
        return V2XChannel(history=history, fresh=fresh, received=received)
