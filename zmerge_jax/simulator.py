"""The fast merge-segment simulator: ``reset(key, params)`` and ``step(key, state, params, control)``.

One step follows SUMO's order (docs/sumo_reference.md): every vehicle plans its speed on the previous
state (synchronous update), all move (Euler), collisions are detected and removed, exits leave,
lane changes run once, new arrivals are inserted where safe, and a second collision check follows
the lane changes. Everything is jit-compiled, shapes are fixed (vehicle slots with an ``active``
mask), and ``params`` is a pytree of float32 leaves, so any parameter can be vmapped.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from zmerge_jax.accounting import ramp_events, stops
from zmerge_jax.config import Config
from zmerge_jax.dynamics import idm, krauss, strategic
from zmerge_jax.dynamics.gather import take
from zmerge_jax.dynamics.insertion import insert_arrivals
from zmerge_jax.dynamics.lane_change import lane_changes
from zmerge_jax.dynamics.neighbours import (INACTIVE_KEY, KeyLayout, Neighbour, compact, lane_neighbours,
                                            next_edge_leaders, own_lane_neighbours, restrict, sort_keys)
from zmerge_jax.road import lanes_adjacent
from zmerge_jax.types import Counters, SimParams, SimState, StepEvents, VehicleControl, VehicleState, make_params


@dataclass(frozen=True)
class Simulator:
    """Static half of the configuration (array sizes); the traced half is ``SimParams``."""

    num_slots: int = 128
    num_lanes: int = 3
    key_slots: int = 0      # slots the packed keys are laid out for (0: num_slots); a view keeps its road's
    # Batching of several roads on compacted slot views: read only by ``zmerge_jax.batching`` (``compaction``)
    view_slots: int = 0     # slots of a compacted view (0: off)
    small_view_slots: int = 0  # a smaller view, tried first (0: off)
    view_min_envs: int = 64
    large_share: float = 0.125
    block_envs: int = 0     # ``ChunkedRollout``: environments per block of a chunk (0: all at once)
    driver_model: str = "idm"   # driver.model: the human drivers' car following (idm | krauss)
    depart_speed: str = "max"   # traffic.depart_speed: insertion at the highest safe speed or only at the desired one
    accel_slots: int = 0    # vehicles the acceleration lane holds at most (strategic.accel_lane_capacity; 0: all slots)
    cap_av_accel: bool = False  # agent.cap_idm_accel: the AVs' own car following takes types.av_accel (plan_speeds)
    no_pass_right: str = "lc2013"  # driver.no_pass_right: follow (plan_speeds) | lc2013 (lane_change.no_pass_right_advice)

    @classmethod
    def from_config(cls, cfg: Config) -> tuple["Simulator", SimParams]:
        c = cfg.sim
        sim = cls(num_slots=cfg.traffic.max_vehicles, num_lanes=cfg.road.num_lanes, view_slots=c.view_slots,
                  small_view_slots=c.small_view_slots,
                  view_min_envs=c.view_min_envs, large_share=c.view_large_share, block_envs=c.block_envs,
                  driver_model=cfg.driver.model, depart_speed=cfg.traffic.depart_speed,
                  cap_av_accel=cfg.agent.cap_idm_accel, no_pass_right=cfg.driver.no_pass_right,
                  accel_slots=strategic.accel_lane_capacity(cfg.road.accel_lane_end - cfg.road.merge_start,
                                                            cfg.surrogate.apply(cfg.driver).length))
        if cfg.road.length + 50.0 > sim.layout.max_x:
            raise ValueError(f"road.length {cfg.road.length} too long for the packed keys (max {sim.layout.max_x:.0f} m)")
        return sim, make_params(cfg)

    @property
    def layout(self) -> KeyLayout:
        return KeyLayout.make(self.key_slots or self.num_slots, self.num_lanes)

    # ----------------------------------------------------------------------------------------------
    def reset(self, key: jax.Array, params: SimParams) -> SimState:
        """An empty road (traffic builds up from the warm-up zone). ``key`` is unused but kept for the API."""
        del key
        n = self.num_slots
        zf = jnp.zeros((n,), jnp.float32)
        zb = jnp.zeros((n,), bool)
        zi = jnp.zeros((n,), jnp.int32)
        veh = VehicleState(active=zb, vehicle_id=zi - 1, x=zf, v=zf, accel=zf, lane=zi, is_av=zb, from_ramp=zb,
                           min_gap=zf + params.driver.min_gap, speed_gain_left=zf, speed_gain_right=zf,
                           keep_right=zf, merge_blocked=zb, lookahead_speed=zf,
                           lc_advice=zf + jnp.inf, coop_blocked=zb, stopped=zb, lane_changes=zi, depart_step=zi)
        z = jnp.zeros((), jnp.int32)
        counters = Counters(**{name: z for name in Counters.__dataclass_fields__})
        return SimState(vehicles=veh, sorted_keys=jnp.full((n,), INACTIVE_KEY, jnp.int32),  # = the sort of an empty road
                        backlog=jnp.zeros((self.num_lanes,), jnp.int32), step=z, next_id=z, counters=counters)

    def state_from_arrays(self, params: SimParams, x, v, lane, is_av=None, from_ramp=None, min_gap=None,
                          accel=None) -> SimState:
        """A state holding the given vehicles in the first slots (hand-built scenarios, SUMO snapshots).

        ``x``, ``v``, ``lane`` (and the optional per-vehicle fields) are length-K sequences, K <= num_slots.
        """
        x = jnp.asarray(x, jnp.float32)
        k = x.shape[0]
        if k > self.num_slots:
            raise ValueError(f"{k} vehicles do not fit {self.num_slots} slots")
        pad = self.num_slots - k

        def padded(values, default, dtype):
            values = jnp.broadcast_to(jnp.asarray(default if values is None else values, dtype), (k,))
            return jnp.concatenate([values, jnp.zeros((pad,), dtype)])

        lane_arr = jnp.asarray(lane, jnp.int32)
        state = self.reset(jax.random.PRNGKey(0), params)
        veh = state.vehicles.replace(
            active=padded(True, True, bool),
            vehicle_id=jnp.concatenate([jnp.arange(k, dtype=jnp.int32), jnp.full((pad,), -1, jnp.int32)]),
            x=padded(x, 0.0, jnp.float32), v=padded(v, 0.0, jnp.float32), lane=padded(lane_arr, 0, jnp.int32),
            accel=padded(accel, 0.0, jnp.float32),
            is_av=padded(is_av, False, bool),
            from_ramp=padded(from_ramp if from_ramp is not None else lane_arr == 0, False, bool),
            min_gap=jnp.concatenate([jnp.broadcast_to(jnp.asarray(params.driver.min_gap if min_gap is None else min_gap,
                                                                  jnp.float32), (k,)),
                                     jnp.full((pad,), params.driver.min_gap, jnp.float32)]),
        )
        keys = sort_keys(self.layout, veh.active, veh.lane, veh.x)
        return state.replace(vehicles=veh, sorted_keys=keys, next_id=jnp.asarray(k, jnp.int32),
                             counters=state.counters.replace(inserted=jnp.asarray(k, jnp.int32)))

    # ----------------------------------------------------------------------------------------------
    def plan_speeds(self, params: SimParams, veh: VehicleState, sorted_keys, control: VehicleControl,
                    key: jax.Array | None = None):
        """Next speed of every slot from the current state (SUMO planMove + finalizeSpeed).

        Returns ``(v_next, leader, follower)``, the own-lane neighbours being those of ``sorted_keys``.
        ``key``: the dawdling draws of ``driver_model="krauss"`` (unused by IDM).
        """
        d, road = params.driver, params.road
        dt = params.sim.step_length
        layout = self.layout
        v, x, lane = veh.v, veh.x, veh.lane
        v0 = idm.desired_speed(d, road.speed_limit)
        # a vehicle's own car-following terms: with agent.cap_idm_accel the AVs' accel is av_accel (static: off, the
        # program is the one without it)
        d_own = d.of_vehicles(veh.is_av) if self.cap_av_accel else d

        lead, foll, l_lead, l_foll = lane_neighbours(layout, sorted_keys, (1,))
        free = idm.free_term(d, v, v0)
        left_ok = veh.active & lanes_adjacent(road, lane, lane + 1, x, self.num_lanes)
        l_lead, l_foll = restrict(l_lead, left_ok), restrict(l_foll, left_ok)

        def gap_to(nb):
            return take(veh.x, jnp.maximum(nb.slot, 0)) - d.length - x

        def speed_of(nb):
            return take(veh.v, jnp.maximum(nb.slot, 0))

        use_krauss = self.driver_model == "krauss"  # static: one model is compiled

        def follow_speed(v_ego, gap, v_leader, has_leader, s0, free_ego):
            if use_krauss:
                return krauss.follow_speed(d_own, v_ego, gap, v_leader, has_leader, s0, dt)
            return idm.follow_speed(d_own, v_ego, gap, v_leader, has_leader, v0, s0, dt, free_ego)

        # SUMO's leader on the ramp includes a merger that changed lanes with its rear still on the ramp: the new
        # lane has no predecessor there, so SUMO keeps it on the ramp lane (``enterLaneAtLaneChange``) until its
        # rear leaves it (docs/sim2sim.md 6.12)
        straddles = (veh.active & veh.from_ramp & (lane >= 1) & (x >= road.merge_start)
                     & (x - d.length < road.merge_start))
        p_slot = jnp.argmin(jnp.where(straddles, x, jnp.inf)).astype(jnp.int32)
        behind = (lane == 0) & (x < road.merge_start) & take(straddles, p_slot)
        nearer = behind & (~lead.exists | (take(x, p_slot) < take(x, jnp.maximum(lead.slot, 0))))
        car_lead = Neighbour(jnp.where(nearer, p_slot, lead.slot), lead.exists | nearer)
        v_follow = follow_speed(v, gap_to(car_lead), speed_of(car_lead), car_lead.exists, veh.min_gap, free)
        # and the last vehicle on the next edge of its lane (SUMO's planMove looks that far at any speed)
        next_exists, next_x, next_v = next_edge_leaders(layout, sorted_keys, lane, x,
                                                        (road.merge_start, road.accel_lane_end), (x, v))
        v_follow = jnp.minimum(v_follow, jnp.where(
            next_exists, follow_speed(v, next_x - d.length - x, next_v, True, veh.min_gap, free), jnp.inf))
        lane_end = road.accel_lane_end - x
        v_stop = jnp.where(lane == 0, krauss.stop_speed(d_own, v, lane_end, dt) if use_krauss
                           else idm.stop_speed(d_own, v, lane_end, v0, dt, free), jnp.inf)
        comfortable = v - d.decel * dt

        v_safe = jnp.minimum(v_follow, v_stop)
        if self.no_pass_right == "follow":  # static; with "lc2013" the rule is speed advice (lane_change.py)
            # No overtaking on the right: brake behind a slower left-lane leader unless congested.
            v_left = jnp.maximum(follow_speed(v, gap_to(l_lead), speed_of(l_lead), True, veh.min_gap, free),
                                 comfortable)
            no_pass = (d.overtake_right < 0.5) & (v > d.congested_speed) & (lane >= 1)
            follow_left = l_lead.exists & (gap_to(l_lead) > 0.0) & no_pass
            v_safe = jnp.minimum(v_safe, jnp.where(follow_left, v_left, jnp.inf))
        if use_krauss:
            v_next = krauss.finalize_speed(d_own, v, v_safe, v0, dt, key)
        else:
            v_next = idm.finalize_speed(d_own, v, v_safe, v0, dt)
        # LC2013 speed advice of the last lane-change phase (mergers and their neighbours; dynamics/strategic.py)
        v_next = strategic.patch_speed(d, v_next, veh.lc_advice, v, veh.coop_blocked, dt)
        v_next = jnp.where(control.speed_mask, jnp.maximum(control.speed, 0.0), v_next)
        return jnp.where(veh.active, v_next, 0.0), lead, foll

    def detect_collisions(self, params: SimParams, veh: VehicleState, leader: Neighbour, follower: Neighbour):
        """(N,) bool: vehicles whose gap to their own-lane leader or follower is below factor x minGap.

        ``leader``/``follower`` are the own-lane neighbours in an order that matches ``veh`` up to overlaps
        (movement keeps the order within a lane until two vehicles overlap, which is what is detected).
        """
        length, factor = params.driver.length, params.sim.collision_min_gap_factor
        li, fi = jnp.maximum(leader.slot, 0), jnp.maximum(follower.slot, 0)
        hit_ahead = leader.exists & (take(veh.x, li) - length - veh.x < factor * veh.min_gap)
        hit_behind = follower.exists & (veh.x - length - take(veh.x, fi) < factor * take(veh.min_gap, fi))
        return veh.active & (hit_ahead | hit_behind)

    # ----------------------------------------------------------------------------------------------
    def step(self, key: jax.Array, state: SimState, params: SimParams,
             control: VehicleControl | None = None) -> tuple[SimState, StepEvents]:
        """Advance one step of ``params.sim.step_length`` seconds; returns the new state and its events."""
        if control is None:
            control = VehicleControl.none(self.num_slots)
        layout = self.layout
        road = params.road
        dt = params.sim.step_length
        veh = state.vehicles

        # 1. Movement (synchronous, Euler).
        key_dawdle = None
        if self.driver_model == "krauss":  # static; IDM draws nothing here, so its keys stay as they were
            key, key_dawdle = jax.random.split(key)
        v_next, leader, follower = self.plan_speeds(params, veh, state.sorted_keys, control, key_dawdle)
        x_next = jnp.where(veh.active, veh.x + v_next * dt, veh.x)
        accel = jnp.where(veh.active, (v_next - veh.v) / dt, 0.0)
        veh = veh.replace(x=x_next, v=v_next, accel=accel)
        # Order within a lane survives movement except where vehicles overlap (a collision).
        moved_keys = take(layout.keys(veh.active, veh.lane, veh.x), layout.slot(state.sorted_keys))
        moved_keys = jnp.where(state.sorted_keys == INACTIVE_KEY, state.sorted_keys, moved_keys)
        collided_move = self.detect_collisions(params, veh, leader, follower)
        dead_end = veh.active & (veh.lane == 0) & (veh.x > road.accel_lane_end)
        collided_move = collided_move | dead_end
        exited = veh.active & (veh.lane >= 1) & (veh.x >= road.length) & ~collided_move
        stopped, newly_stopped = stops(road.merge_start, params.metrics.stop_speed, veh.active, veh.lane, veh.x, veh.v,
                                       veh.stopped)
        gone = collided_move | exited
        veh = veh.replace(active=veh.active & ~gone, stopped=stopped)
        lane_moved, remaining = veh.lane, veh.active
        keys = compact(moved_keys, ~take(gone, layout.slot(moved_keys)) & (layout.lane(moved_keys) < self.num_lanes))

        # 2. Lane changes (once, after movement).
        lc = lane_changes(params, layout, veh, keys, control, self.driver_model, self.accel_slots, self.no_pass_right)
        new_lane = veh.lane + lc.direction
        veh = veh.replace(lane=new_lane, speed_gain_left=lc.speed_gain_left, speed_gain_right=lc.speed_gain_right,
                          keep_right=lc.keep_right, merge_blocked=lc.merge_blocked,
                          lookahead_speed=lc.lookahead_speed, lc_advice=lc.lc_advice, coop_blocked=lc.coop_blocked,
                          lane_changes=veh.lane_changes + (lc.direction != 0))

        # 3. Insertion of new arrivals (Poisson per lane, backlog, as fast as safe).
        key_arrive, key_type = jax.random.split(key)
        free = ~veh.active & ~state.vehicles.active
        veh, backlog, inserted, arrivals, next_id, starved = insert_arrivals(
            key_arrive, key_type, params, veh, state.backlog, state.next_id, state.step, self.num_lanes, free,
            model=self.driver_model, depart_speed=self.depart_speed)

        # 4. Collision check after lane changes, on a fresh sort (kept for the next step).
        keys = sort_keys(layout, veh.active, veh.lane, veh.x)
        collided_lc = self.detect_collisions(params, veh, *own_lane_neighbours(layout, keys))
        veh = veh.replace(active=veh.active & ~collided_lc)
        keys = compact(keys, ~take(collided_lc, layout.slot(keys)) & (layout.lane(keys) < self.num_lanes))

        collided = collided_move | collided_lc
        merged, merge_success, ramp_failed = ramp_events(veh.from_ramp, lane_moved, veh.lane, remaining, veh.stopped,
                                                         newly_stopped, collided, collided_lc)
        counters = state.counters.add(inserted=inserted, exited=exited, collided=collided, is_av=veh.is_av,
                                      from_ramp=veh.from_ramp, merged=merged, merge_success=merge_success,
                                      ramp_failed=ramp_failed, lane_change=lc.direction,
                                      slot_starved=jnp.sum(starved).astype(jnp.int32))
        events = StepEvents(exited=exited, collided=collided, merged=merged, merge_success=merge_success,
                            lane_change=lc.direction, inserted=inserted, arrivals=arrivals)
        new_state = SimState(vehicles=veh, sorted_keys=keys, backlog=backlog, step=state.step + 1,
                             next_id=next_id, counters=counters)
        return new_state, events
