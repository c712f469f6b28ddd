"""Hybrid actions: decoding into vehicle control, and the action profiler. One definition for both simulators.

An action per slot is a discrete ``kind`` (``methods.LEFT`` .. ``KEEP``) with the continuous parameters
``accel`` (m/s^2, clipped to [agent.accel_min, agent.accel_max]) and ``gap`` (m, clipped to
[agent.gap_min, agent.gap_max]), as the P-DQN actor outputs them for every kind.

- left/right: a lane-change request carried out after movement without safety checks (SUMO
  laneChangeMode 0); longitudinal control stays IDM with the vehicle's gap setting.
- accelerate(a): next speed ``clip(v + a dt, 0, speed_limit)``, applied exactly (speedMode 32).
- gap(g): the vehicle's IDM minimum gap s0 becomes g and stays until changed; IDM drives.
- keep: IDM with the current gap setting, no lane change.

The profiler replaces an invalid action by keep and says why (``PROFILER_REASONS``): the method does not
allow it; there is no lane on that side at the vehicle's position (including the ramp before the merging
point); a mainline vehicle would move onto the acceleration lane; the target spot is occupied (the
vehicle would overlap the target-lane leader or follower).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from zmerge_jax.dynamics.gather import take
from zmerge_jax.dynamics.neighbours import KeyLayout, find_neighbours
from zmerge_jax.methods import ACCELERATE, GAP, KEEP, LEFT, RIGHT, MethodSpec
from zmerge_jax.road import lanes_adjacent
from zmerge_jax.types import SimParams, VehicleControl, VehicleState

PROFILER_REASONS = ("not_allowed", "no_lane", "onto_accel_lane", "occupied")


class HybridAction(NamedTuple):
    kind: jax.Array   # (N,) int32 in 0..4
    accel: jax.Array  # (N,) m/s^2
    gap: jax.Array    # (N,) m


class AgentLimits(NamedTuple):
    accel_min: float
    accel_max: float
    gap_min: float
    gap_max: float


def profile(params: SimParams, layout: KeyLayout, veh: VehicleState, sorted_keys, action: HybridAction,
            agents, spec: MethodSpec, neighbours=None):
    """Return (checked kind (N,), reason counts dict of int32 scalars); invalid actions become KEEP.

    ``neighbours`` may pass ``v2x.neighbour_slots`` of this state (the observation's) to skip a search.
    """
    road, d = params.road, params.driver
    slots = jnp.arange(veh.x.shape[-1], dtype=jnp.int32)
    kind = jnp.clip(action.kind.astype(jnp.int32), 0, 4)
    allowed = spec.action_mask[kind]
    side = jnp.where(kind == LEFT, 1, -1)
    target = veh.lane + side
    wants_lc = (kind == LEFT) | (kind == RIGHT)
    exists = lanes_adjacent(road, veh.lane, target, veh.x, layout.num_lanes) & (target >= 0) & (target < layout.num_lanes)
    onto_accel = (kind == RIGHT) & (veh.lane >= 1) & (target == 0) & exists
    if neighbours is None:
        lead, foll = find_neighbours(layout, sorted_keys, veh.x, slots, target, agents & wants_lc & exists)
    else:
        _, _, l_lead, l_foll, r_lead, r_foll = neighbours
        left = kind == LEFT
        lead = jax.tree.map(lambda a, b: jnp.where(left, a, b), l_lead, r_lead)
        foll = jax.tree.map(lambda a, b: jnp.where(left, a, b), l_foll, r_foll)
        check = agents & wants_lc & exists
        lead, foll = lead._replace(exists=lead.exists & check), foll._replace(exists=foll.exists & check)
    lead_back = take(veh.x, jnp.maximum(lead.slot, 0)) - d.length
    foll_front = take(veh.x, jnp.maximum(foll.slot, 0))
    occupied = (lead.exists & (lead_back < veh.x)) | (foll.exists & (foll_front > veh.x - d.length))
    bad_allowed = agents & ~allowed
    bad_lane = agents & allowed & wants_lc & ~exists
    bad_accel_lane = agents & allowed & onto_accel
    bad_occupied = agents & allowed & wants_lc & exists & ~onto_accel & occupied
    invalid = bad_allowed | bad_lane | bad_accel_lane | bad_occupied
    counts = dict(not_allowed=jnp.sum(bad_allowed), no_lane=jnp.sum(bad_lane),
                  onto_accel_lane=jnp.sum(bad_accel_lane), occupied=jnp.sum(bad_occupied))
    return jnp.where(invalid, KEEP, kind), counts


def decode(params: SimParams, veh: VehicleState, kind, action: HybridAction, agents, spec: MethodSpec,
           limits: AgentLimits):
    """Checked actions -> (VehicleControl, new per-vehicle min_gap)."""
    dt = params.sim.step_length
    accel = jnp.clip(action.accel, limits.accel_min, limits.accel_max)
    gap = jnp.clip(action.gap, limits.gap_min, limits.gap_max)
    speed = jnp.clip(veh.v + accel * dt, 0.0, params.road.speed_limit)
    lane_change = jnp.where(kind == LEFT, 1, jnp.where(kind == RIGHT, -1, 0)).astype(jnp.int32)
    control = VehicleControl(
        speed=speed,
        speed_mask=agents & (kind == ACCELERATE),
        lane_change=jnp.where(agents, lane_change, 0),
        lane_change_mask=agents & spec.lateral_by_agent,
    )
    min_gap = jnp.where(agents & (kind == GAP), gap, veh.min_gap)
    return control, min_gap
