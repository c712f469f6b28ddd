"""Hybrid actions: decoding into vehicle control, and the action profiler. One definition for both simulators.

An action per slot is a discrete ``kind`` (``methods.LEFT`` .. ``KEEP``) with the continuous parameters
``accel`` (m/s^2, clipped to [agent.accel_min, agent.accel_max]) and ``gap`` (m, clipped to
[agent.gap_min, agent.gap_max]), as the P-DQN actor outputs them for every kind.

- left/right: a lane-change request carried out after movement without safety checks (SUMO
  laneChangeMode 0); longitudinal control stays IDM with the vehicle's gap setting.
- accelerate(a): next speed ``clip(v + a dt, 0, speed_limit)``, applied exactly (speedMode 32). With
  ``agent.jerk_limit`` J > 0, a is first capped at ``max(a_prev, 0) + J dt`` (a_prev: the acceleration realised
  in the step before; out of braking it may go straight to J dt) and at ``sqrt(2 J (speed_limit - v))``, from which a falls to 0 at jerk J just as the vehicle
  reaches the speed limit; a lower a (braking) passes unchanged, so the limit never delays braking.
- gap(g): the vehicle's IDM minimum gap s0 becomes g and stays until changed; IDM drives.
- keep: IDM with the current gap setting, no lane change.

A kind outside 0..4 is refused where it enters: ``check_kinds`` raises a ``ValueError`` naming the range for
concrete arrays (``MergeEnv.act``/``step`` called outside ``jit``, the SUMO twin's ``step``, the PettingZoo
face); inside ``jit``, where values cannot be checked without a host round trip, the profiler counts it as
``not_allowed`` and replaces it by keep (never by a neighbouring kind).

The profiler replaces an invalid action by keep and says why (``PROFILER_REASONS``): the method does not
allow it; there is no lane on that side at the vehicle's position (including the ramp before the merging
point); a mainline vehicle would move onto the acceleration lane; the target spot is occupied (the
vehicle would overlap the target-lane leader or follower).

The optional safety shield (``agent.shield``, off by default as in the paper) keeps the agents
collision-free under emergency braking, without forbidding tight merges that LC2013 would refuse:
- a lane change is invalid (``unsafe``) unless the new leader could brake at ``driver.emergency_decel``
  without the agent hitting it, and likewise the agent ahead of the new follower
  (``emergency_gap``: v_f dt + (v_f^2 - v_l^2) / (2 b_e), at least 0);
- accelerate(a) is capped at the speed from which the agent can still stop behind its own-lane leader
  (and, on lane 0, before the dead end) at ``emergency_decel`` (``emergency_safe_speed``, Krauss's v_safe).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from zmerge_jax.dynamics.gather import take
from zmerge_jax.dynamics.neighbours import KeyLayout, find_neighbours
from zmerge_jax.methods import ACCELERATE, ACTION_NAMES, GAP, KEEP, LEFT, NUM_ACTIONS, RIGHT, MethodSpec
from zmerge_jax.road import lanes_adjacent
from zmerge_jax.types import SimParams, VehicleControl, VehicleState
from zmerge_jax.v2x import EGO_SLICE, NEIGHBOUR_ORDER, NUM_EGO, NUM_NEIGHBOUR_FEATURES, NUM_RSU

PROFILER_REASONS = ("not_allowed", "no_lane", "onto_accel_lane", "occupied", "unsafe")


class HybridAction(NamedTuple):
    kind: jax.Array   # (N,) int32 in 0..4
    accel: jax.Array  # (N,) m/s^2
    gap: jax.Array    # (N,) m


class AgentLimits(NamedTuple):
    accel_min: float
    accel_max: float
    gap_min: float
    gap_max: float
    shield: bool = False  # the safety shield (module docstring)
    jerk_limit: float = 0.0  # m/s^3, accelerate's rising-jerk limit and eased approach to the speed limit; 0 = off


def check_kinds(kind, agents=None, where: str = "action.kind") -> None:
    """Raise ``ValueError`` if a concrete ``kind`` (of the ``agents``, when given) is outside 0..4.

    Traced values (inside ``jit``/``vmap``) pass unchecked: there ``profile`` refuses them (module docstring).
    """
    if isinstance(kind, jax.core.Tracer) or isinstance(agents, jax.core.Tracer):
        return
    kind = np.asarray(kind)
    bad = ~np.isin(kind, np.arange(NUM_ACTIONS))  # also a fractional or NaN kind
    if agents is not None:
        bad = bad & np.broadcast_to(np.asarray(agents, bool), bad.shape)
    if np.any(bad):
        where_bad = np.flatnonzero(bad.ravel())
        raise ValueError(f"{where} must be an integer in 0..{NUM_ACTIONS - 1} ({', '.join(ACTION_NAMES)}); got "
                         f"{kind.ravel()[where_bad[:3]].tolist()} at flat index {where_bad[:3].tolist()}")


def emergency_gap(v_follower, v_leader, b_emergency, dt):
    """Bumper gap (m) the follower needs so that both braking at ``b_emergency`` never touch."""
    return jnp.maximum(v_follower * dt + (jnp.square(v_follower) - jnp.square(v_leader)) / (2.0 * b_emergency), 0.0)


def emergency_safe_speed(gap, v_leader, b_emergency, dt):
    """The highest next speed from which one can still stop ``gap`` metres behind a leader braking at
    ``b_emergency`` (Krauss's v_safe with reaction time dt)."""
    bt = b_emergency * dt
    return jnp.maximum(-bt + jnp.sqrt(jnp.maximum(bt * bt + jnp.square(v_leader) + 2.0 * b_emergency * gap, 0.0)), 0.0)


def profile(params: SimParams, layout: KeyLayout, veh: VehicleState, sorted_keys, action: HybridAction,
            agents, spec: MethodSpec, neighbours=None, shield: bool = False):
    """Return (checked kind (N,), reason counts dict of int32 scalars); invalid actions become KEEP.

    ``neighbours`` may pass ``v2x.neighbour_slots`` of this state (the observation's) to skip a search.
    ``shield`` (static) adds the ``unsafe`` test of the safety shield.
    """
    road, d = params.road, params.driver
    slots = jnp.arange(veh.x.shape[-1], dtype=jnp.int32)
    raw = action.kind.astype(jnp.int32)
    in_range = (raw >= 0) & (raw < NUM_ACTIONS)
    kind = jnp.where(in_range, raw, KEEP)  # an out-of-range kind is refused (counted as not_allowed), not clipped
    allowed = spec.action_mask[kind] & in_range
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
    bad_unsafe = jnp.zeros_like(bad_occupied)
    if shield:
        b, dt = d.emergency_decel, params.sim.step_length
        lead_v, foll_v = veh.v[jnp.maximum(lead.slot, 0)], veh.v[jnp.maximum(foll.slot, 0)]
        lead_ok = ~lead.exists | (lead_back - veh.x >= emergency_gap(veh.v, lead_v, b, dt))
        foll_ok = ~foll.exists | (veh.x - d.length - foll_front >= emergency_gap(foll_v, veh.v, b, dt))
        bad_unsafe = agents & allowed & wants_lc & exists & ~onto_accel & ~occupied & ~(lead_ok & foll_ok)
    invalid = bad_allowed | bad_lane | bad_accel_lane | bad_occupied | bad_unsafe
    counts = dict(not_allowed=jnp.sum(bad_allowed), no_lane=jnp.sum(bad_lane),
                  onto_accel_lane=jnp.sum(bad_accel_lane), occupied=jnp.sum(bad_occupied),
                  unsafe=jnp.sum(bad_unsafe))
    return jnp.where(invalid, KEEP, kind), counts


class ObsGeometry(NamedTuple):
    """What ``feasible_kinds`` needs besides the observation: static numbers of the configuration."""
    num_lanes: int          # lanes including lane 0 (ramp + acceleration lane)
    v2v_range: float        # m, the observation's distance scale
    length: float           # m, vehicle length
    speed_limit: float      # m/s, the observation's speed scale
    emergency_decel: float  # m/s^2 (the shield's braking)
    step_length: float      # s
    shield: bool

    @classmethod
    def from_config(cls, cfg) -> "ObsGeometry":
        return cls(cfg.road.num_lanes, cfg.v2x.v2v_range, cfg.driver.length, cfg.road.speed_limit,
                   cfg.driver.emergency_decel, cfg.sim.step_length, cfg.agent.shield)


def feasible_kinds(obs, geo: ObsGeometry):
    """(..., 5) bool: the discrete actions ``profile`` would carry out for an agent, read from its observation
    (..., 42) alone (v2x.observe's layout): every kind but the lane changes always; left/right where the target
    lane is beside the agent (lane from the ego lane, the ramp joined once the time to the MP is <= 0, never onto
    the acceleration lane from the mainline), not occupied by the target lane's leader or follower (their
    distance, within ``length``) and, with the shield, with the emergency gaps to both (their speeds). The
    method's own mask is applied by the caller. Within float rounding of the observation's normalisation this
    is the profiler's verdict (tests/test_mask_infeasible.py measures the agreement)."""
    ego = obs[..., EGO_SLICE]
    lane = jnp.round(ego[..., 2] * max(geo.num_lanes - 1, 1)).astype(jnp.int32)
    joined = ego[..., 3] <= 0.0  # x >= merge_start: the sign of the time to the MP is kept by its clipping
    v = ego[..., 0] * geo.speed_limit

    def side_ok(name_leader: str, target):
        k = NEIGHBOUR_ORDER.index(name_leader)
        base = NUM_RSU + NUM_EGO + NUM_NEIGHBOUR_FEATURES * k
        lead, foll = obs[..., base:base + NUM_NEIGHBOUR_FEATURES], obs[..., base + NUM_NEIGHBOUR_FEATURES:
                                                                          base + 2 * NUM_NEIGHBOUR_FEATURES]
        lead_there, foll_there = lead[..., 2] >= 0.0, foll[..., 2] >= 0.0  # lane -1 marks a missing neighbour
        lead_gap = lead[..., 4] * geo.v2v_range - geo.length   # back of the leader - agent's front
        foll_gap = -foll[..., 4] * geo.v2v_range - geo.length  # agent's back - follower's front
        free = ~((lead_there & (lead_gap < 0.0)) | (foll_there & (foll_gap < 0.0)))
        if geo.shield:
            b, dt = geo.emergency_decel, geo.step_length
            v_lead, v_foll = lead[..., 0] * geo.speed_limit, foll[..., 0] * geo.speed_limit
            free = free & (~lead_there | (lead_gap >= emergency_gap(v, v_lead, b, dt))) \
                & (~foll_there | (foll_gap >= emergency_gap(v_foll, v, b, dt)))
        beside = (target >= 1) & (target < geo.num_lanes) & ((jnp.minimum(lane, target) >= 1) | joined)
        return beside & free

    left = side_ok("left_leader", lane + 1)
    right = side_ok("right_leader", lane - 1)  # target 0 from the mainline is refused (onto_accel_lane)
    always = jnp.ones_like(left)
    by_kind = {LEFT: left, RIGHT: right, ACCELERATE: always, GAP: always, KEEP: always}
    return jnp.stack([by_kind[k] for k in range(NUM_ACTIONS)], axis=-1)


def decode(params: SimParams, veh: VehicleState, kind, action: HybridAction, agents, spec: MethodSpec,
           limits: AgentLimits, leader=None):
    """Checked actions -> (VehicleControl, new per-vehicle min_gap).

    With ``limits.shield`` the own-lane ``leader`` (a ``Neighbour`` of (N,)) caps accelerate's speed.
    """
    dt = params.sim.step_length
    accel = jnp.clip(action.accel, limits.accel_min, limits.accel_max)
    if limits.jerk_limit > 0.0:  # static: the module docstring's accelerate(a)
        j = limits.jerk_limit
        ease = jnp.sqrt(2.0 * j * jnp.maximum(params.road.speed_limit - veh.v, 0.0))
        accel = jnp.minimum(accel, jnp.minimum(jnp.maximum(veh.accel, 0.0) + j * dt, ease))
    gap = jnp.clip(action.gap, limits.gap_min, limits.gap_max)
    speed = jnp.clip(veh.v + accel * dt, 0.0, params.road.speed_limit)
    if limits.shield:
        d, road = params.driver, params.road
        li = jnp.maximum(leader.slot, 0)
        lead_gap = veh.x[li] - d.length - veh.x
        cap = jnp.where(leader.exists, emergency_safe_speed(lead_gap, veh.v[li], d.emergency_decel, dt), jnp.inf)
        end_cap = emergency_safe_speed(road.accel_lane_end - veh.x, 0.0, d.emergency_decel, dt)
        cap = jnp.where(veh.lane == 0, jnp.minimum(cap, end_cap), cap)
        speed = jnp.minimum(speed, cap)
    lane_change = jnp.where(kind == LEFT, 1, jnp.where(kind == RIGHT, -1, 0)).astype(jnp.int32)
    control = VehicleControl(
        speed=speed,
        speed_mask=agents & (kind == ACCELERATE),
        lane_change=jnp.where(agents, lane_change, 0),
        lane_change_mask=agents & spec.lateral_by_agent,
    )
    min_gap = jnp.where(agents & (kind == GAP), gap, veh.min_gap)
    return control, min_gap
