"""LC2013's strategic change off the acceleration lane: urgency, the blocker logic and the speed advice.

Read from SUMO's ``MSLCM_LC2013`` (``_wantsChange``, ``informLeader``, ``informFollower``, ``_patchSpeed``)
and ``MSLaneChanger::checkChange``; docs/model.md describes the model and docs/sim2sim.md measures it.
Everything is elementwise over vehicle slots (one environment; vmap for more); a merger's neighbours are
its leader and follower in lane 1.

- **Look-ahead speed** (``myLookAheadSpeed``): rises with the speed at once and decays towards it by
  ``1 - LOOK_AHEAD_SPEED_MEMORY`` per second; reset to 0 by a lane change.
- **Urgency**: a ramp vehicle on the acceleration lane has to change left; the change is *urgent* when the
  usable distance (to the dead end, less the occupation of lane 1 there) is below the look-ahead distance
  ``look-ahead speed x LOOK_FORWARD x lc_strategic x lc_lookahead_left + 2 (length + minGap)``. Its
  remaining time is ``max(dt, distance to the dead end / look-ahead speed / URGENCY)``. A non-urgent one
  changes only where lane 1 is not slower (LC2013's "change towards the best lane" without speed loss).
- **informLeader** (an urgent merger): its planned speed is at most its stop speed for the dead end. Blocked by
  the lane-1 leader, it overtakes only where it is faster, the road is congested (below 60 km/h: no passing
  on the right otherwise) and there is room and time for it; otherwise it slows to fall in behind that
  leader (at least ``MIN_FALLBEHIND`` m/s^2 spread over the remaining time, at most ``decel``). Not blocked
  by the leader, it keeps a safe following speed behind it.
- **informFollower** (an urgent merger blocked by its lane-1 follower, unless it overtakes the leader): the
  follower is asked to (a) let it cut in while it is ``HELP_OVERTAKE`` faster and will open the gap in the
  remaining time, (b) brake (at most ``decel``) to follow the merger where braking for one second would open
  a secure gap, (c) brake at ``decel`` where the gap will open within the remaining time, or else (d) keep
  its speed (or the merger's + ``HELP_OVERTAKE`` where that is higher) and pass, while the merger slows to let it pass.
  Blocked only by the leader, it asks the follower for a safe following speed behind it. The merger's own
  advices (fall in behind, slow to be passed) are tested against the usable range each on its own.
- **Behind a changed leader** (``behind_changed_leader``): SUMO's lane changer goes from the most downstream
  vehicle upstream and moves each at once; an urgent merger whose acceleration-lane leader changes left in
  this step plans against it as its new lane-1 leader, as SUMO's does.
- **Patch speed**: every vehicle takes the lowest advice within ``[max(0, v - decel dt), vMax]`` (vMax:
  its car-following speed), blended ``lc_cooperative_speed x advice + (1 - lc_cooperative_speed) x vMax``;
  advice outside that range is ignored (so a follower never brakes harder than ``decel`` for a merger).
- **slowDownForBlocked**: a lane-1 vehicle on the merging zone slower than ``decel``'s number in m/s (SUMO
  1.28's ``getSpeed() < getMaxDecel()``: 4.5 m/s by default, measured) follows the blocked merger just
  ahead of it on the acceleration lane (and the most downstream one) as if it were in its own lane: slow
  queues let standing mergers in.
- A lane-1 vehicle that is asked as a blocking follower changes left to make room where it can
  (cooperative change; ``lane_change.py``), unless that is more inconvenient than ``lc_cooperative``.

Secure gaps are IDM's (``idm.secure_gap``) divided by ``lc_assertive`` (``lane_change.is_safe``), at any speed: a
standing merger needs a follower gap of ``secure_gap(v_follower, 0)`` and no leader gap beyond minGap.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from zmerge_jax.dynamics import idm
from zmerge_jax.dynamics.gather import argmax_first, scatter_min, take
from zmerge_jax.dynamics.neighbours import KeyLayout, Neighbour, count_at_most
from zmerge_jax.types import DriverParams, SimParams, VehicleState

# MSLCM_LC2013's constants (#defines there, not vType parameters)
LOOK_FORWARD = 10.0                 # s, look-ahead time of the strategic distance
LOOK_AHEAD_SPEED_MEMORY = 0.9       # per second
URGENCY = 2.0                       # the remaining time is divided by it
HELP_OVERTAKE = 10.0 / 3.6          # m/s, speed margin to cut in without help / to be passed
MIN_FALLBEHIND = 7.0 / 3.6          # m/s^2, least deceleration to fall in behind a blocking leader
HELP_DECEL_FACTOR = 1.0             # a helping follower assumes this x its decel
CUT_IN_LEFT_SPEED_THRESHOLD = 27.0  # m/s
MAX_ONRAMP_LENGTH = 200.0           # m, a longer acceleration lane is not treated as an on-ramp
POSITION_EPS = 0.1                  # m, SUMO's POSITION_EPS
RELGAIN_NORMALIZATION_MIN_SPEED = 10.0  # m/s, floor of the speed that normalises a relative speed gain
CONGESTED_SPEED_LIMIT = 60.1 / 3.6  # m/s, MSVehicle::congested: on a lane limited below this a vehicle is congested
# The advice is computed on the acceleration lane's candidates only where they are at most this share of the
# slots: on a 32-slot view the gathers cost more than they save (one run, BENCHMARKS.md 2026-12-16)
CANDIDATE_SHARE = 0.25


class MergeAdvice(NamedTuple):
    """LC2013 speed advice for the next step, as (slot, speed) pairs for ``collect``, and who was asked."""

    dest: jax.Array                # (M,) int32 slot each advice is for (>= N: none)
    value: jax.Array               # (M,) advised next speed, only advice >= that slot's vMin (inf: none)
    blocking_follower: jax.Array   # (N,) bool, asked as the blocking follower of an urgent merger


def update_lookahead(lookahead, v, dt, on_ramp=False):
    """LC2013's ``myLookAheadSpeed`` after one step at speed ``v``; 0 ``on_ramp``: on a single-lane edge (the on-ramp)
    SUMO runs no lane changer, and ``_patchSpeed`` resets the model there each step (``changed()``), so a merger's
    look-ahead speed starts from its speed where the acceleration lane begins, not from its insertion speed."""
    memory = 1.0 - (1.0 - LOOK_AHEAD_SPEED_MEMORY) * dt
    updated = jnp.where(v > lookahead, v, jnp.maximum(0.0, memory * lookahead + (1.0 - memory) * v))
    return jnp.where(on_ramp, 0.0, updated)


def on_ramp(road, lane, x):
    """(N,) on the on-ramp edge (lane 0 before the merging point), where SUMO has no lane changer."""
    return (lane == 0) & (x < road.merge_start)


def brake_gap(d: DriverParams, v, dt):
    """MSCFModel::brakeGap (Euler): distance to stop braking at ``decel`` step by step, plus ``v tau``."""
    reduction = d.decel * dt
    n = jnp.floor(v / reduction)
    return dt * (n * v - reduction * n * (n + 1.0) / 2.0) + v * d.tau


def congested(d: DriverParams, speed_limit, v, with_limit: bool = True):
    """MSVehicle::congested: below ``congested_speed`` (60 km/h), or (``with_limit``, static) on a lane whose
    speed limit is below 60.1 km/h; passing on the right is allowed then."""
    slow = v < d.congested_speed
    return (slow | (speed_limit < CONGESTED_SPEED_LIMIT)) if with_limit else slow


def min_next_speed(d: DriverParams, v, dt):
    """MSCFModel::minNextSpeed: ``max(0, v - decel dt)``."""
    return jnp.maximum(0.0, v - d.decel * dt)


def _follow(d, v, net_gap, v_leader, v0, s0, dt, free):
    """SUMO's followSpeed for a gap that excludes ``s0`` (the IDM here takes the bumper gap)."""
    return idm.follow_speed(d, v, net_gap + s0, v_leader, True, v0, s0, dt, free)


def _planned_speed(d: DriverParams, v, left_space, v0, dt, free):
    """informLeader's ``plannedSpeed``: the merger's speed, at most its stop speed for the dead end ``left_space``
    ahead."""
    return jnp.minimum(v, idm.stop_speed(d, v, left_space, v0, dt, free))


def _behind_leader(d: DriverParams, v, planned, gap_l, v_l, a_l, remaining, v0, s0, dt, free):
    """informLeader's speeds behind the lane-1 leader at ``gap_l`` (excluding ``s0``): ``target``, the safe
    following speed (at least vMin), and ``fall``, falling in behind it (at least ``MIN_FALLBEHIND`` m/s^2 spread
    over the ``remaining`` seconds, at most ``decel``, no faster than ``planned``)."""
    neigh_next_speed = v_l - dt * jnp.maximum(1.0, -a_l)
    neigh_next_gap = gap_l + dt * (neigh_next_speed - planned)
    target = jnp.maximum(min_next_speed(d, v, dt), _follow(d, v, neigh_next_gap, neigh_next_speed, v0, s0, dt, free))
    fall_decel = jnp.minimum(d.decel, jnp.maximum(MIN_FALLBEHIND, (v - target) / remaining))
    return target, jnp.minimum(planned, jnp.maximum(0.0, v - fall_decel * dt))


def lookahead_distance(d: DriverParams, lookahead, min_gap):
    """LC2013's ``laDist`` for a change to the left: ``look-ahead speed x LOOK_FORWARD x lc_strategic x
    lc_lookahead_left + 2 (length + minGap)``."""
    return lookahead * LOOK_FORWARD * d.lc_strategic * d.lc_lookahead_left + 2.0 * (d.length + min_gap)


def urgency(params: SimParams, veh: VehicleState, lookahead, wants: jax.Array):
    """(urgent (N,), remaining seconds (N,), distance to the dead end (N,)) of vehicles that ``wants`` to leave
    the acceleration lane; the look-ahead speed is the updated one."""
    d, road = params.driver, params.road
    left_space = road.accel_lane_end - veh.x
    in_zone = veh.active & (veh.lane == 1) & (veh.x > road.merge_start) & (veh.x <= road.accel_lane_end)
    occupation = jnp.sum(jnp.where(in_zone, d.length + veh.min_gap, 0.0))
    la_dist = lookahead_distance(d, lookahead, veh.min_gap)
    urgent = wants & (d.lc_strategic >= 0) & (left_space - occupation < la_dist)
    remaining = jnp.maximum(params.sim.step_length, left_space / jnp.maximum(lookahead, idm.NUMERICAL_EPS) / URGENCY)
    return urgent, remaining, left_space


def accel_lane_capacity(lane_length: float, vehicle_length: float) -> int:
    """Most vehicles that fit on an acceleration lane of ``lane_length`` m at once: vehicles of one lane do not
    overlap (an overlap is removed as a collision before the lane changes), so at most one per
    ``vehicle_length`` m, plus one at the far end. Static: sizes the candidates of ``merge_advice``."""
    return int(math.floor(lane_length / vehicle_length)) + 1


def downstream_of_lane(layout: KeyLayout, sorted_keys, lane: int, k: int):
    """(slots (k,), valid (k,)): the ``k`` most downstream vehicles of ``lane`` in ``sorted_keys`` (upstream
    first); ``valid`` is False where the lane holds fewer (those slots are 0)."""
    lane_unit = 1 << (layout.x_bits + layout.slot_bits)
    end = count_at_most(sorted_keys, jnp.asarray((lane + 1) * lane_unit - 1, jnp.int32))  # entries of lanes <= lane
    start = count_at_most(sorted_keys, jnp.asarray(lane * lane_unit - 1, jnp.int32)) if lane > 0 else 0
    pos = end - k + jnp.arange(k, dtype=jnp.int32)
    valid = pos >= start
    return jnp.where(valid, layout.slot(take(sorted_keys, jnp.maximum(pos, 0))), 0), valid


def lane_from(layout: KeyLayout, sorted_keys, lane: int, x, k: int):
    """(slots (k,), valid (k,)): the first ``k`` vehicles of ``lane`` in ``sorted_keys`` at or ahead of ``x``
    (from its quantum on, upstream first); ``valid`` is False past the lane's last one."""
    n = sorted_keys.shape[-1]
    first_key = layout.pack(jnp.asarray(lane, jnp.int32), jnp.asarray(x), jnp.asarray(0, jnp.int32))
    pos = count_at_most(sorted_keys, first_key - 1) + jnp.arange(k, dtype=jnp.int32)
    keys = take(sorted_keys, jnp.minimum(pos, n - 1))
    valid = (pos < n) & (layout.lane(keys) == lane)
    return jnp.where(valid, layout.slot(keys), 0), valid


def merge_advice(params: SimParams, veh: VehicleState, q, q_valid, urgent, remaining, left_space, lead: Neighbour,
                 foll: Neighbour, lead_ok, foll_ok, v0, free, congested_limit: bool = False) -> MergeAdvice:
    """informLeader / informFollower of every ``urgent`` merger (module docstring), as next-step advice.

    ``q`` (K,): the slots that may be urgent (every urgent slot must be among them where ``q_valid``; e.g. the
    acceleration lane's, ``downstream_of_lane``): the advice is computed on these K, for ``collect`` to
    scatter to the N slots. The other arguments are per slot (N,): ``lead``/``foll`` the lane-1 leader and follower of
    each slot, ``lead_ok``/``foll_ok`` the gap tests, ``free`` the IDM free term. ``congested_limit`` (static,
    ``driver.no_pass_right=lc2013``): the congested test also takes the lane's speed limit (``congested``).
    """
    d = params.driver
    dt = params.sim.step_length
    n = veh.x.shape[-1]

    def at_q(values):
        return take(values, q)

    x, v, L, min_gap = at_q(veh.x), at_q(veh.v), d.length, at_q(veh.min_gap)
    urgent = q_valid & at_q(urgent)
    remaining, left_space, free_q = at_q(remaining), at_q(left_space), at_q(free)
    lead_exists, foll_exists = at_q(lead.exists), at_q(foll.exists)
    vmin = min_next_speed(d, v, dt)
    blocked_lead = urgent & lead_exists & ~at_q(lead_ok)
    blocked_foll = urgent & foll_exists & ~at_q(foll_ok)

    # --- informLeader ------------------------------------------------------------------------------
    planned = _planned_speed(d, v, left_space, v0, dt, free_q)
    li = jnp.maximum(at_q(lead.slot), 0)
    v_l, a_l = take(veh.v, li), take(veh.accel, li)
    gap_l = take(veh.x, li) - L - x - min_gap
    target, fall_speed = _behind_leader(d, v, planned, gap_l, v_l, a_l, remaining, v0, min_gap, dt, free_q)
    overtake_dist = jnp.maximum(0.0, gap_l + (L + take(veh.min_gap, li)) + L + idm.secure_gap(d, v_l, v))
    dv = planned - v_l
    overtake_time = jnp.where(dv > 0, overtake_dist / jnp.maximum(dv, idm.NUMERICAL_EPS), remaining + 1.0)
    is_congested = congested(d, params.road.speed_limit, v, congested_limit)
    cannot_overtake = ((dv < 0) | (~is_congested & (d.overtake_right < 0.5))
                       | (left_space - brake_gap(d, v, dt) < overtake_dist) | (remaining < overtake_time))
    slows = target < v
    own = jnp.where(blocked_lead & cannot_overtake, jnp.where(slows, fall_speed, target),
                    jnp.where(urgent & lead_exists & ~blocked_lead, target, jnp.inf))
    planned = jnp.where(blocked_lead & cannot_overtake & slows, fall_speed,
                        jnp.where(urgent & lead_exists & ~blocked_lead, jnp.minimum(target, planned), planned))
    overtakes = blocked_lead & ~cannot_overtake   # the leader is asked to keep its speed; no informFollower
    to_leader = jnp.where(overtakes, v_l, jnp.inf)

    # --- informFollower ----------------------------------------------------------------------------
    fi = jnp.maximum(at_q(foll.slot), 0)
    v_f, fmin_gap = take(veh.v, fi), take(veh.min_gap, fi)
    free_f = take(free, fi)
    gap_f = x - L - take(veh.x, fi) - fmin_gap
    p = jnp.maximum(planned, 0.0)
    asks = blocked_foll & ~overtakes
    cut_in = (p - v_f >= HELP_OVERTAKE) & (
        (idm.secure_gap(d, v_f, p) - gap_f) / remaining < p - v_f)
    help_decel = d.decel * HELP_DECEL_FACTOR
    neigh_new = jnp.maximum(0.0, v_f - help_decel * dt)
    neigh_new_1s = jnp.maximum(0.0, v_f - help_decel)
    dv_f = planned - neigh_new_1s
    decel_gap = gap_f + dv_f
    secure = idm.secure_gap(d, neigh_new_1s, p)
    coop_gap = gap_f - d.lc_cooperative_margin
    vsafe1 = jnp.maximum(neigh_new, _follow(d, v_f, coop_gap + dt * planned, planned, v0, fmin_gap, dt, free_f))
    vsafe = jnp.maximum(neigh_new, _follow(d, v_f, coop_gap + dt * (planned - vsafe1), planned, v0, fmin_gap, dt,
                                           free_f))
    brake_to_follow = (decel_gap > 0) & (decel_gap >= secure)
    brake_eventually = (dv_f > 0) & (dv_f * remaining > secure - decel_gap + POSITION_EPS)
    vhelp = jnp.maximum(v_f, v + HELP_OVERTAKE)
    slow_a_bit = (v_f > v) & ((planned > CUT_IN_LEFT_SPEED_THRESHOLD)
                              | (params.road.accel_lane_end - params.road.merge_start > MAX_ONRAMP_LENGTH))
    vhelp_slow = jnp.maximum(neigh_new, v + HELP_OVERTAKE)
    slow_then = slow_a_bit & ((v_f - v) / help_decel < remaining)
    vhelp = jnp.where(slow_a_bit, vhelp_slow, vhelp)
    to_follower = jnp.where(cut_in, p - HELP_OVERTAKE,
                            jnp.where(brake_to_follow, vsafe, jnp.where(brake_eventually, neigh_new, vhelp)))
    passed = asks & ~cut_in & ~brake_to_follow & ~brake_eventually & ~slow_then
    overtake_by_f = gap_f + (L + min_gap) + L + idm.secure_gap(d, p, vhelp)
    # a second advice of the merger's own (SUMO keeps each in myLCAccelerationAdvices and tests each against
    # [vMin, vMax] on its own: one below vMin is dropped without dropping the other)
    own_pass = jnp.where(passed, jnp.maximum(vhelp - overtake_by_f / remaining, v - d.decel * dt), jnp.inf)
    # blocked by the leader only: the follower keeps a safe speed behind the merger
    keep_behind = urgent & ~overtakes & foll_exists & ~blocked_foll & blocked_lead
    safe1 = _follow(d, v_f, gap_f + dt * planned, planned, v0, fmin_gap, dt, free_f)
    safe = _follow(d, v_f, gap_f + dt * (planned - safe1), planned, v0, fmin_gap, dt, free_f)
    to_follower = jnp.where(asks, to_follower, jnp.where(keep_behind, safe, jnp.inf))

    # --- collect: each slot keeps the lowest advice it can follow (>= its vMin), one scatter -----------
    def usable(adv, slot_min):
        return jnp.where(adv >= slot_min - 1e-6, adv, jnp.inf)

    dest = jnp.concatenate([jnp.where(urgent, q, n), jnp.where(overtakes, li, n), jnp.where(asks | keep_behind, fi, n)])
    values = jnp.concatenate([jnp.minimum(usable(own, vmin), usable(own_pass, vmin)),
                              usable(to_leader, min_next_speed(d, v_l, dt)),
                              usable(to_follower, min_next_speed(d, v_f, dt))])
    blocking = scatter_min(jnp.ones((n,), jnp.int32), jnp.where(asks, fi, n), jnp.zeros(q.shape, jnp.int32)) == 0
    return MergeAdvice(dest=dest, value=values, blocking_follower=blocking)


def behind_changed_leader(params: SimParams, veh: VehicleState, q, q_valid, own_lead: Neighbour, lead_ok,
                          changed_left, urgent, remaining, left_space, v0, free) -> tuple:
    """informLeader against the lane-1 leader that SUMO's sequential lane changer shows an urgent merger: its
    own-lane leader on the acceleration lane when that one changes left in this step.

    SUMO's ``MSLaneChanger`` decides vehicle by vehicle from the most downstream one and moves each at once,
    so a merger decides after its leader on the acceleration lane has moved into lane 1 right ahead of it, and
    follows it there (not blocked: a safe following speed; blocked: fall in behind it). This model decides all
    at once on the state before the changes; without this advice such a merger still plans against the lane-1
    leader beyond and starts past the vehicle that has just got in ahead of it (docs/sim2sim.md 6.10).
    Computed on the K slots ``q`` where ``q_valid`` (every urgent merger among them, as for ``merge_advice``);
    the rest is per slot (N,): ``own_lead`` each slot's leader in its own lane before the changes, ``lead_ok``
    the lane-change gap test against it as a lane-1 leader (``lane_change.gap_tests``), ``changed_left`` the
    changes left of this step. Returns ``(dest, value)`` (K,) for ``collect`` (inf: none; only advice >= the
    slot's vMin)."""
    d = params.driver
    dt = params.sim.step_length
    n = veh.x.shape[-1]
    li = jnp.maximum(take(own_lead.slot, q), 0)
    applies = (q_valid & take(urgent, q) & (take(veh.lane, q) == 0) & ~take(changed_left, q)
               & take(own_lead.exists, q) & take(changed_left, li))
    v, x, min_gap, free_q = take(veh.v, q), take(veh.x, q), take(veh.min_gap, q), take(free, q)
    planned = _planned_speed(d, v, take(left_space, q), v0, dt, free_q)
    gap = take(veh.x, li) - d.length - x - min_gap
    target, fall_speed = _behind_leader(d, v, planned, gap, take(veh.v, li), take(veh.accel, li), take(remaining, q),
                                        v0, min_gap, dt, free_q)
    advice = jnp.where(~take(lead_ok, q) & (target < v), fall_speed, target)
    ok = applies & (advice >= min_next_speed(d, v, dt) - 1e-6)
    return jnp.where(ok, q, n), jnp.where(ok, advice, jnp.inf)


def slow_down_for_blocked(params: SimParams, veh: VehicleState, q, q_valid, blocked, right_lead: Neighbour, v0,
                          free) -> tuple:
    """LC2013 ``slowDownForBlocked``: a slow lane-1 vehicle on the merging zone follows the blocked merger
    just ahead of it on the acceleration lane, and the most downstream blocked one, as if they were in its
    lane (``POSITION_EPS`` closer), while its speed in m/s is below ``decel``'s number (SUMO 1.28 compares
    ``getSpeed() < getMaxDecel()``, 4.5 m/s by default: measured on replayed traffic, docs/sim2sim.md 6.12; the
    model compared with ``decel x dt`` from 2026-12-20 to 6.12).

    ``q`` (K,): the slots that may be such a vehicle where ``q_valid`` (every lane-1 vehicle from the merging
    point to the dead end must be among them: ``lane_from``); ``blocked`` (N,): mergers that want to change
    and are blocked this step; ``right_lead`` (N,): each slot's nearest vehicle ahead on the lane to its
    right. Returns ``(dest, value)`` (K,) for ``collect`` (inf: no advice)."""
    d, road = params.driver, params.road
    dt = params.sim.step_length
    n = veh.x.shape[-1]
    x, v, min_gap, free = take(veh.x, q), take(veh.v, q), take(veh.min_gap, q), take(free, q)
    slow = q_valid & take(veh.active, q) & (take(veh.lane, q) == 1) & (x > road.merge_start) & (v < d.decel)
    first = argmax_first(jnp.where(blocked, veh.x, -jnp.inf))
    rl, rl_exists = jnp.maximum(take(right_lead.slot, q), 0), take(right_lead.exists, q)
    candidates = ((take(blocked, rl) & rl_exists, rl), (jnp.any(blocked) & (veh.x[first] > x), jnp.broadcast_to(first, q.shape)))
    advice = jnp.full(q.shape, jnp.inf)
    for ok, b in candidates:
        gap = take(veh.x, b) - d.length - x - min_gap
        v_sd = _follow(d, v, gap - POSITION_EPS, take(veh.v, b), v0, min_gap, dt, free)
        advice = jnp.where(slow & ok & (gap > POSITION_EPS), jnp.minimum(advice, v_sd), advice)
    return jnp.where(q_valid, q, n), jnp.where(advice >= min_next_speed(d, v, dt) - 1e-6, advice, jnp.inf)


def collect(n: int, *pieces) -> jax.Array:
    """(N,) the lowest advice per slot (inf: none) from ``(dest, value)`` pairs, in one scatter."""
    dest = jnp.concatenate([p[0] for p in pieces])
    value = jnp.concatenate([p[1] for p in pieces])
    return scatter_min(jnp.full((n,), jnp.inf, value.dtype), dest, value)


def patch_speed(d: DriverParams, v_next, advice, v, coop_blocked, dt):
    """LC2013 ``_patchSpeed``: the lowest usable advice at or below ``v_next`` (vMax), blended by the
    cooperative-speed weight; where there is none, a vehicle whose cooperative change was blocked by the target
    lane's leader (``coop_blocked``) takes ``(vMin + v_next) / 2`` (SUMO: "only minor adjustments in speed";
    docs/sim2sim.md 6.11), every other ``v_next``. (SUMO's other blocked-change terms, ``(vMax + vWanted) / 2``
    for a strategic change and for a cooperative one blocked by the follower, are ``v_next`` here: IDM wants vMax.)"""
    weight = jnp.clip(jnp.where(d.lc_cooperative_speed < 0, d.lc_cooperative, d.lc_cooperative_speed), 0.0, 1.0)
    advised = advice <= v_next
    blocked = jnp.where(coop_blocked, 0.5 * (min_next_speed(d, v, dt) + v_next), v_next)
    return jnp.where(advised, weight * advice + (1.0 - weight) * v_next, blocked)
