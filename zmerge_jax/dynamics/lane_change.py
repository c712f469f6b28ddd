"""Lane changing close to SUMO's LC2013, vectorised over slots; runs after movement, once per step.

- Strategic: a ramp vehicle on the acceleration lane has to change left (LC2013's urgency, the blocker
  logic and the speed advice it gives itself and its lane-1 neighbours: ``strategic.py``); it changes where
  the gaps are safe (a non-urgent one only where the speed lane 1 offers, ``offered_speed``, is not below its own).
- Cooperative: a lane-1 vehicle asked to make room by such a merger changes left where it can, unless the
  change is more inconvenient than ``lc_cooperative`` (the relative speed loss, or its right speed-gain sum over
  the left threshold).
- Speed gain (LC2013): a mainline vehicle compares the speed each lane offers (``anticipated_speeds``, SUMO's
  ``anticipateFollowSpeed``: the largest safe speed behind the lane's leader, or the follow speed one step on from
  ``v + accel (1 - dt)`` where a leader on either lane accelerates; at most v0) by the relative gain
  ``(v_target - v_own) / max(v_target, 10 m/s)``. The left sum grows by ``dt x gain``, decays by half per second
  where the own lane is better and by 0.8 where both are equal; the right sum grows by ``dt x gain`` (of either
  sign) unless the own lane is 5 km/h better, where it decays by half. A change left needs the sum above
  ``speed_gain_threshold / lc_speed_gain`` and a positive gain, right ten times that (``lcSpeedGainRight`` 0.1),
  and the target lane running on for ``SPEED_GAIN_MIN_SECONDS`` at the own speed (LC2013's
  ``neighDist / max(0.1, v) > 20``, ``neighDist`` counted from the start of the stretch it is on:
  ``road.route_dist``).
- Keep right (LC2013, legacy acceptance time): with a right mainline lane at least as fast, the desire grows by
  ``dt * full_seconds / acceptance / keep_right_time``, ``acceptance = keep_right_acceptance_time * v0 /
  speed_limit * max(1, v)`` and ``full_seconds`` the time the right lane can be driven at v0 (its
  ``route_dist`` less the braking distance at v0, and the room up to a slower right leader less the secure
  gap), at most ``acceptance``; it changes right at ``desire * lc_keep_right >= 1``. On the default 320 m road
  this almost never fires at speed, as in SUMO.
- No overtaking on the right, ``driver.no_pass_right=lc2013`` (MSLCM_LC2013::_wantsChange, VARIANT_20
  noOvertakeRight; with ``follow`` the rule is in ``Simulator.plan_speeds`` instead): a vehicle that is not
  congested (``strategic.congested``), not ``overtake_right`` and not urgently leaving the acceleration lane, with
  a left-lane leader it is faster than (``deltaV = max(vMax - the left lane's vMax, v - v_leader) > 0``), is advised
  for the next step its safe following speed behind that leader where that needs no more than ``decel``, else
  ``max(v - decel dt, v_leader - HELP_OVERTAKE)``, and never below ``v_leader`` unless its left speed-gain desire
  is already at the threshold; that advice also bounds its own lane's speed in the left gain. Where following
  the leader with ``8 deltaV`` m less gap would need a lower speed, the desire to change left gets the impulse
  ``dt deltaV / max(vMax, 10)``, and such a vehicle may change left for speed without a positive gain (SUMO's
  ``changeLeftToAvoidOvertakeRight``; otherwise a speed-gain change needs a positive gain in this mode, as in SUMO).
- Safety (LC2013): blocked if the target-lane leader gap (minus own minGap) is below
  ``secure_gap(ego, leader) / lc_assertive`` or the follower gap (minus its minGap) is below
  ``secure_gap(follower, ego) / lc_assertive``. HVs never change onto lane 0.
- Simultaneous changes into one gap (same target lane and target leader): only the most downstream
  one goes this step (SUMO changes downstream vehicles first); the others retry next step.
- Controlled vehicles (AV hook): their requests are carried out without safety checks where the
  target lane exists (SUMO laneChangeMode 0); they make no changes of their own.

The LC2013 accumulators are an approximation of SUMO's; ``notebooks/`` measures the gap.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from zmerge_jax.dynamics import idm, krauss, strategic
from zmerge_jax.dynamics.gather import materialize_flags, scatter_max, take
from zmerge_jax.dynamics.neighbours import KeyLayout, Neighbour, lane_neighbours, restrict
from zmerge_jax.road import lanes_adjacent, route_dist
from zmerge_jax.types import SimParams, VehicleControl, VehicleState

SPEED_GAIN_MIN_SECONDS = 20.0  # MSLCM_LC2013: a speed-gain change needs the target lane for this long at the own speed
SPEED_GAIN_MIN_SPEED = 0.1     # m/s, ... with the speed floored at this
SPEED_GAIN_RIGHT = 0.1         # LC2013 lcSpeedGainRight (SUMO's default): the right threshold is the left's over this
SPEED_GAIN_RIGHT_MARGIN = 5.0 / 3.6  # m/s, LC2013: the right sum decays where the own lane is this much better


class LaneChangeResult(NamedTuple):
    direction: jax.Array         # (N,) int32 in {-1, 0, 1}, carried out this step
    speed_gain_left: jax.Array   # (N,)
    speed_gain_right: jax.Array  # (N,)
    keep_right: jax.Array        # (N,)
    merge_blocked: jax.Array     # (N,) bool
    lookahead_speed: jax.Array   # (N,)
    lc_advice: jax.Array         # (N,) speed advice for the next step (inf: none)
    coop_blocked: jax.Array      # (N,) bool, a cooperative change left blocked by that lane's leader


def _take(values, nb: Neighbour, fill):
    return jnp.where(nb.exists, take(values, jnp.maximum(nb.slot, 0)), fill)


def speed_gain_threshold(d):
    """LC2013's left speed-gain threshold, ``speed_gain_threshold / lc_speed_gain`` (the right one is this over
    ``SPEED_GAIN_RIGHT``)."""
    return d.speed_gain_threshold / jnp.maximum(d.lc_speed_gain, 1e-9)


def anticipated_speeds(params: SimParams, veh: VehicleState, v0, leader: Neighbour, dist, stop_free,
                       model: str = "idm"):
    """LC2013's ``anticipateFollowSpeed`` behind ``leader``, both branches: ``(follow, safe)``.

    ``follow`` (taken where a leader on either of the two lanes compared accelerates): the car-following speed one
    step on from ``v + accel (1 - dt)`` (``maxSpeed1s``) behind ``leader``, or behind a standing obstacle ``dist``
    ahead where there is none; ``safe`` (otherwise): the largest safe speed on insertion terms
    (``maximumSafeFollowSpeed`` behind the leader, ``maximumSafeStopSpeed`` for ``dist``). ``dist`` is the lane's
    ``route_dist`` and ``stop_free`` its ``maximumSafeStopSpeed`` (``_stop_speed_of_stretch``: one per slot, the
    same for every lane);
    ``offered_speed`` picks the branch and caps it at v0."""
    d = params.driver
    dt = params.sim.step_length
    bumper = jnp.where(leader.exists, _take(veh.x, leader, 0.0) - d.length - veh.x, dist + veh.min_gap)
    v_l = _take(veh.v, leader, 0.0)
    v1s = veh.v + d.accel * (1.0 - dt)
    if model == "krauss":
        follow = krauss.follow_speed(d, v1s, bumper, v_l, True, veh.min_gap, dt)
    else:
        follow = idm.follow_speed(d, v1s, bumper, v_l, True, v0, veh.min_gap, dt, idm.free_term(d, v1s, v0))
    safe = jnp.where(leader.exists, krauss.safe_follow_speed(d, veh.v, bumper - veh.min_gap, v_l, dt, on_insertion=True),
                     stop_free)
    return follow, safe


def offered_speed(speeds, accelerating, v0):
    """The speed a lane offers (LC2013's ``thisLaneVSafe`` / ``neighLaneVSafe``) from ``anticipated_speeds``."""
    follow, safe = speeds
    return jnp.minimum(v0, jnp.where(accelerating, follow, safe))


def _accelerates(veh: VehicleState, nb: Neighbour):
    """Whether ``nb`` exists and has a positive acceleration (LC2013's ``acceleratingLeader`` takes either lane's)."""
    return nb.exists & (_take(veh.accel, nb, 0.0) > 0.0)


def _stop_speed_of_stretch(params: SimParams, x):
    """``maximumSafeStopSpeed`` for ``route_dist`` at ``x``: computed for the three stretches' lengths (main, merge,
    out) and picked per slot, as ``route_dist`` takes only those three values."""
    d, road = params.driver, params.road
    dt = params.sim.step_length
    stretches = route_dist(road, jnp.stack([jnp.zeros_like(road.merge_start), road.merge_start, road.accel_lane_end]))
    speeds = krauss.safe_stop_speed(stretches, d.decel, d.tau, dt)
    return jnp.where(x < road.merge_start, speeds[0], jnp.where(x < road.accel_lane_end, speeds[1], speeds[2]))


def is_safe(params: SimParams, veh: VehicleState, leader: Neighbour, follower: Neighbour, model: str = "idm"):
    """LC2013's gap test against the target-lane leader and follower (gaps exclude minGap)."""
    lead_ok, foll_ok = gap_tests(params, veh, leader, follower, model)
    return lead_ok & foll_ok


def model_secure_gap(params: SimParams, v, v_leader, model: str = "idm"):
    """The car-following model's secure gap (``model``, static: ``driver.model``), as lane changing uses it."""
    d = params.driver
    return krauss.secure_gap(d, v, v_leader, params.sim.step_length) if model == "krauss" else idm.secure_gap(d, v, v_leader)


def gap_tests(params: SimParams, veh: VehicleState, leader: Neighbour, follower: Neighbour, model: str = "idm"):
    """(leader gap safe, follower gap safe): MSLaneChanger::checkChange at the current speeds; the secure gap is
    the car-following model's (``model``, static: ``driver.model``)."""
    d = params.driver
    lead_gap = _take(veh.x, leader, 0.0) - d.length - veh.x - veh.min_gap
    lead_need = model_secure_gap(params, veh.v, _take(veh.v, leader, 0.0), model) / d.lc_assertive
    foll_x = _take(veh.x, follower, 0.0)
    foll_v = _take(veh.v, follower, 0.0)
    foll_gap = veh.x - d.length - foll_x - _take(veh.min_gap, follower, 0.0)
    foll_need = model_secure_gap(params, foll_v, veh.v, model) / d.lc_assertive
    lead_ok = ~leader.exists | ((lead_gap >= lead_need) & (lead_gap >= 0.0))
    foll_ok = ~follower.exists | ((foll_gap >= foll_need) & (foll_gap >= 0.0))
    return lead_ok, foll_ok


def no_pass_right_advice(params: SimParams, veh: VehicleState, l_lead: Neighbour, left_adj, exempt, v0, free,
                         model: str = "idm"):
    """SUMO's no-overtaking-on-the-right rule (MSLCM_LC2013::_wantsChange, VARIANT_20; module docstring), per
    slot: ``(applies, advice, impulse, delta_v)``, the advice a next-step speed (inf where it does not apply).

    ``l_lead``: the left-lane leader (restricted to adjacent lanes); ``left_adj``: a left lane exists beside;
    ``exempt``: vehicles that urgently leave the acceleration lane (SUMO's urgent strategic branch skips the
    rule); ``model`` (static): the car-following model whose follow speed is compared."""
    d, road = params.driver, params.road
    dt = params.sim.step_length
    v = veh.v
    v_l = _take(veh.v, l_lead, 0.0)
    gap = _take(veh.x, l_lead, 0.0) - d.length - veh.x   # bumper gap; negative where the leader is alongside
    # every lane has the road's one speed limit, so the lanes' vMax differ by 0 here
    v_max_own = v_max_left = v0
    delta_v = jnp.maximum(v_max_own - v_max_left, v - v_l)
    avoid = (d.overtake_right < 0.5) & ~strategic.congested(d, road.speed_limit, v)
    applies = avoid & veh.active & left_adj & l_lead.exists & ~exempt & (delta_v > 0)

    def follow(g):
        if model == "krauss":  # static
            return krauss.follow_speed(d, v, g, v_l, True, veh.min_gap, dt)
        return idm.follow_speed(d, v, g, v_l, True, v0, veh.min_gap, dt, free)

    v_follow = follow(gap)
    v_max_decel = strategic.min_next_speed(d, v, dt)
    v_safe = jnp.where(v_follow >= v_max_decel, v_follow,
                       jnp.maximum(v_max_decel, v_l - strategic.HELP_OVERTAKE))
    threshold = speed_gain_threshold(d)
    wants_left = (veh.speed_gain_left >= threshold) & (d.lc_speed_gain > 0)
    v_safe = jnp.where(wants_left, v_safe, jnp.maximum(v_safe, v_l))
    impulse = applies & (follow(gap - 8.0 * delta_v) < v_safe)
    return applies, jnp.where(applies, v_safe, jnp.inf), impulse, delta_v


def lane_changes(params: SimParams, layout: KeyLayout, veh: VehicleState, sorted_keys,
                 control: VehicleControl, model: str = "idm", accel_slots: int = 0,
                 no_pass_right: str = "lc2013") -> LaneChangeResult:
    """Decide this step's lane changes on the post-movement state (``sorted_keys`` matches ``veh``).

    ``accel_slots`` (static): at least the number of vehicles the acceleration lane holds at once
    (``strategic.accel_lane_capacity``); the strategic advice is computed for that many of lane 0's most
    downstream vehicles and one more of lane 1's from the merging point on, where that is at most
    ``strategic.CANDIDATE_SHARE`` of the slots (else, and with 0, for every slot). ``no_pass_right`` (static,
    ``driver.no_pass_right``): with ``lc2013`` the no-overtaking-on-the-right advice is given here."""
    d, road = params.driver, params.road
    dt = params.sim.step_length
    num_lanes = layout.num_lanes
    slots = jnp.arange(veh.x.shape[-1], dtype=jnp.int32)
    lane, x = veh.lane, veh.x
    v0 = idm.desired_speed(d, road.speed_limit)

    left_lane, right_lane = lane + 1, lane - 1
    left_adj = veh.active & lanes_adjacent(road, lane, left_lane, x, num_lanes)
    right_adj = veh.active & lanes_adjacent(road, lane, right_lane, x, num_lanes)

    own_lead, _, l_lead, l_foll, r_lead, r_foll = lane_neighbours(layout, sorted_keys, (1, -1))
    l_lead, l_foll = restrict(l_lead, left_adj), restrict(l_foll, left_adj)
    r_lead, r_foll = restrict(r_lead, right_adj), restrict(r_foll, right_adj)

    # --- desires -------------------------------------------------------------------------------
    hv = ~control.lane_change_mask
    on_accel_lane = veh.active & (lane == 0) & (x >= road.merge_start)
    strategic_left = on_accel_lane & left_adj
    lookahead = jnp.where(veh.active, strategic.update_lookahead(veh.lookahead_speed, veh.v, dt,
                                                                  strategic.on_ramp(road, lane, x)), 0.0)
    urgent, remaining, left_space = strategic.urgency(params, veh, lookahead, strategic_left & hv)
    lead_ok_l, foll_ok_l = gap_tests(params, veh, l_lead, l_foll, model)
    n = veh.x.shape[-1]
    if 0 < accel_slots <= strategic.CANDIDATE_SHARE * n:  # static: the acceleration lane's, and lane 1's beside it
        q, q_valid = strategic.downstream_of_lane(layout, sorted_keys, 0, accel_slots)
        q1, q1_valid = strategic.lane_from(layout, sorted_keys, 1, road.merge_start, min(accel_slots + 1, n))
    else:
        q, q_valid = q1, q1_valid = slots, jnp.ones((n,), bool)
    lc2013 = no_pass_right == "lc2013"  # static
    advice = strategic.merge_advice(params, veh, q, q_valid, urgent, remaining, left_space, l_lead, l_foll, lead_ok_l,
                                    foll_ok_l, v0, idm.free_term(d, veh.v, v0), congested_limit=lc2013)
    mainline = veh.active & (lane >= 1)
    hv_right_ok = right_adj & (right_lane >= 1)  # HVs never move onto the acceleration lane

    free = idm.free_term(d, veh.v, v0)
    route = route_dist(road, x)
    stop_free = _stop_speed_of_stretch(params, x)
    own = anticipated_speeds(params, veh, v0, own_lead, route, stop_free, model)
    acc_own = _accelerates(veh, own_lead)
    acc_l, acc_r = acc_own | _accelerates(veh, l_lead), acc_own | _accelerates(veh, r_lead)
    v_own_l, v_own_r = offered_speed(own, acc_l, v0), offered_speed(own, acc_r, v0)
    v_left = offered_speed(anticipated_speeds(params, veh, v0, l_lead, route, stop_free, model), acc_l, v0)
    v_right = offered_speed(anticipated_speeds(params, veh, v0, r_lead, route, stop_free, model), acc_r, v0)
    prev_left = veh.speed_gain_left
    if lc2013:
        np_applies, np_advice, np_impulse, np_delta_v = no_pass_right_advice(
            params, veh, l_lead, left_adj, urgent & strategic_left & hv, v0, free, model)
        v_own_left = jnp.where(np_applies, jnp.minimum(v_own_l, np_advice), v_own_l)  # LC2013's thisLaneVSafe
        prev_left = prev_left + jnp.where(np_impulse, dt * np_delta_v / jnp.maximum(
            v0, strategic.RELGAIN_NORMALIZATION_MIN_SPEED), 0.0)
    else:
        v_own_left = v_own_l
    # LC2013: relativeGain = (neighLaneVSafe - thisLaneVSafe) / max(neighLaneVSafe, 10 m/s); left: the sum decays by
    # half per second where this lane is better, by 0.8 where both are equal, else grows by dt x the gain; right:
    # it decays by half where this lane is 5 km/h better, else grows by dt x the gain (of either sign)
    norm = strategic.RELGAIN_NORMALIZATION_MIN_SPEED
    left_ok = mainline & left_adj
    right_ok = mainline & hv_right_ok
    gain_left = jnp.where(left_ok, (v_left - v_own_left) / jnp.maximum(v_left, norm), 0.0)
    gain_right = jnp.where(right_ok, (v_right - v_own_r) / jnp.maximum(v_right, norm), 0.0)
    sg_left = jnp.where(v_own_left > v_left, prev_left * 0.5 ** dt,
                        jnp.where(v_own_left == v_left, prev_left * 0.8 ** dt, prev_left + dt * gain_left))
    sg_left = jnp.where(left_ok, sg_left, prev_left)  # a side LC2013 does not examine keeps its sum
    sg_right = jnp.where(v_own_r - SPEED_GAIN_RIGHT_MARGIN > v_right, veh.speed_gain_right * 0.5 ** dt,
                         veh.speed_gain_right + dt * gain_right)
    sg_right = jnp.where(right_ok, sg_right, veh.speed_gain_right)
    threshold = speed_gain_threshold(d)
    threshold_right = threshold / SPEED_GAIN_RIGHT
    # LC2013 changes for speed only where the target lane runs on for SPEED_GAIN_MIN_SECONDS at the own speed
    lasts = route / jnp.maximum(SPEED_GAIN_MIN_SPEED, veh.v) > SPEED_GAIN_MIN_SECONDS
    gains = gain_left > idm.NUMERICAL_EPS  # LC2013: a speed-gain change left needs a positive gain,
    if lc2013:  # ... or the impulse of the no-overtaking-on-the-right rule (changeLeftToAvoidOvertakeRight)
        gains = gains | np_impulse
    speed_left = (sg_left > threshold) & (d.lc_speed_gain > 0) & lasts & gains
    speed_right = (sg_right > threshold_right) & (d.lc_speed_gain > 0) & lasts

    # keep right, LC2013's legacy acceptance time (lcKeepRightAcceptanceTime -1): the seconds the right lane can be
    # driven at full speed (its length to the exit less the braking distance, and the room up to a slower leader)
    # over ``keep_right_acceptance_time x v0 / speed_limit x max(1, v)``
    acceptance = d.keep_right_acceptance_time * v0 / road.speed_limit * jnp.maximum(1.0, veh.v)
    full_gap = jnp.maximum(0.0, route - strategic.brake_gap(d, v0, dt))
    full_seconds = jnp.minimum(acceptance, full_gap / v0)
    r_v = _take(veh.v, r_lead, 0.0)
    slow_right = r_lead.exists & (r_v < v0)
    r_gap = _take(x, r_lead, 0.0) - d.length - x - veh.min_gap
    lead_gap = jnp.maximum(0.0, jnp.minimum(full_gap, r_gap - model_secure_gap(params, v0, r_v, model)))
    full_seconds = jnp.where(slow_right, jnp.minimum(full_seconds, lead_gap / jnp.maximum(v0 - r_v, idm.NUMERICAL_EPS)),
                             full_seconds)
    right_acceptable = mainline & hv_right_ok & (v_right >= v_own_r)
    keep_right = jnp.where(right_acceptable, veh.keep_right + dt * full_seconds / acceptance / d.keep_right_time, 0.0)
    keep_right_go = keep_right * d.lc_keep_right >= 1.0

    # cooperative: asked to make room by an urgent merger (LC2013 amBlockingFollower), unless inconvenient
    # LC2013: the relative speed loss of the change, or the wish to change the other way (examining left: right's sum
    # over the left threshold)
    rel_loss = jnp.where(v_own_left == 0.0, 0.0, (v_own_left - v_left) / jnp.maximum(jnp.maximum(v_own_left, v_left),
                                                                                   idm.NUMERICAL_EPS))
    inconvenience = jnp.minimum(1.0, jnp.maximum(rel_loss, sg_right / threshold))
    help_left = mainline & left_adj & advice.blocking_follower & (inconvenience <= d.lc_cooperative)
    strategic_go = strategic_left & (urgent | (v_left >= veh.v))
    want_left = strategic_go | help_left | (mainline & left_adj & speed_left)
    want_right = ~want_left & mainline & hv_right_ok & (speed_right | keep_right_go)

    # --- safety and one change per gap ---------------------------------------------------------
    safe_left = lead_ok_l & foll_ok_l
    safe_right = is_safe(params, veh, r_lead, r_foll, model)
    # stored once: each is read by several of the outputs below, and XLA would recompute its chain (the anticipated
    # speeds, gap tests and desires) in every output's fusion (BENCHMARKS.md 2026-12-22, session 22)
    strategic_go, help_left, want_left, want_right, safe_left, safe_right, lead_ok_l = materialize_flags(
        strategic_go, help_left, want_left, want_right, safe_left, safe_right, lead_ok_l)
    blocked_now = hv & strategic_go & ~safe_left
    pieces = [(advice.dest, advice.value),
              strategic.slow_down_for_blocked(params, veh, q1, q1_valid, blocked_now, r_lead, v0, free)]
    if lc2013:
        pieces.append((slots, np_advice))
    go_left = hv & want_left & safe_left
    go_right = hv & want_right & safe_right
    direction = jnp.where(go_left, 1, jnp.where(go_right, -1, 0)).astype(jnp.int32)

    target_leader = jnp.where(go_left, jnp.where(l_lead.exists, l_lead.slot, n),
                              jnp.where(r_lead.exists, r_lead.slot, n))
    gap_id = jnp.where(direction != 0, (lane + direction) * (n + 1) + target_leader, num_lanes * (n + 1))
    rank = layout.pack(jnp.zeros_like(lane), x, slots)  # downstream first; ties by slot
    best = scatter_max(jnp.full((num_lanes * (n + 1) + 1,), -1, jnp.int32), gap_id, jnp.where(direction != 0, rank, -1))
    direction = jnp.where(take(best, gap_id) == rank, direction, 0)

    # --- controlled vehicles -------------------------------------------------------------------
    req = jnp.clip(control.lane_change, -1, 1)
    req_ok = veh.active & (req != 0) & jnp.where(req > 0, left_adj, right_adj)
    direction = jnp.where(control.lane_change_mask, jnp.where(req_ok, req, 0), direction).astype(jnp.int32)

    changed = direction != 0
    if lc2013:  # the merger behind one that has just got in (SUMO's sequential changer; strategic.behind_changed_leader)
        lead_ok_own, _ = gap_tests(params, veh, own_lead, own_lead, model)
        pieces.append(strategic.behind_changed_leader(params, veh, q, q_valid, own_lead, lead_ok_own, direction == 1,
                                                      urgent & strategic_left & hv, remaining, left_space, v0, free))
    lc_advice = strategic.collect(n, *pieces)
    blocked = strategic_left & hv & ~changed
    zero = jnp.zeros_like(sg_left)
    return LaneChangeResult(
        direction=direction,
        speed_gain_left=jnp.where(changed | ~veh.active, zero, sg_left),
        speed_gain_right=jnp.where(changed | ~veh.active, zero, sg_right),
        keep_right=jnp.where(changed | ~veh.active, zero, keep_right),
        merge_blocked=blocked,
        lookahead_speed=jnp.where(changed | ~veh.active, zero, lookahead),
        lc_advice=jnp.where(changed | ~veh.active, jnp.inf, lc_advice),
        # LC2013 _patchSpeed: a cooperative change blocked by the target lane's leader (docs/sim2sim.md 6.11)
        # not beside the acceleration lane: there SUMO's check of the right (a dead end) returns a strategic "stay",
        # and _patchSpeed's strategic branch (vWanted) comes before the cooperative one (docs/sim2sim.md 6.12)
        coop_blocked=hv & help_left & ~strategic_go & ~lead_ok_l & ~changed & ~(right_adj & (lane == 1)),
    )

