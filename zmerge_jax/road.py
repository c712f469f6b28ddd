"""Road geometry from the parameters: which lanes exist where, and which lanes are side by side.

Lane 0 is the on-ramp (x in [ramp_start, merge_start]) and then the acceleration lane
(x in [merge_start, accel_lane_end]), a dead end. Lanes 1.. are the mainline over [0, length].
Before the merging point the ramp does not interact with the mainline.
"""
from __future__ import annotations

import jax.numpy as jnp

from zmerge_jax.types import RoadParams


def lane_exists(road: RoadParams, lane, x, num_lanes: int):
    """True where ``lane`` exists at front position ``x``."""
    mainline = (lane >= 1) & (lane < num_lanes)
    ramp = (lane == 0) & (x >= road.ramp_start) & (x <= road.accel_lane_end)
    return mainline | ramp


def lanes_adjacent(road: RoadParams, lane, other, x, num_lanes: int):
    """True where ``lane`` and ``other`` are neighbours at ``x`` (a lane change between them is possible)."""
    near = jnp.abs(lane - other) == 1
    both = lane_exists(road, lane, x, num_lanes) & lane_exists(road, other, x, num_lanes)
    ramp_joined = (jnp.minimum(lane, other) >= 1) | (x >= road.merge_start)
    return near & both & ramp_joined


def lane_start(road: RoadParams, lane):
    """x at which vehicles are inserted on ``lane`` (back bumper there)."""
    return jnp.where(lane == 0, road.ramp_start, 0.0)


def route_dist(road: RoadParams, x):
    """LC2013's ``neighDist`` / ``currentDist`` on a mainline lane at front position ``x``: the length that lane
    runs to the exit counted from the start of the stretch ``x`` lies on (SUMO's best-lanes length from the start
    of the current edge: ``main`` [0, merge_start), ``merge`` [merge_start, accel_lane_end), ``out``, as the twin
    builds them, sumo_validate/network.py)."""
    start = jnp.where(x < road.merge_start, 0.0, jnp.where(x < road.accel_lane_end, road.merge_start, road.accel_lane_end))
    return road.length - start
