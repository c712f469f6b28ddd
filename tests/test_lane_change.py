"""Lane changing on hand-built states: strategic merges, safety, blocking at the dead end, mainline rules."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zmerge_jax.dynamics.neighbours import sort_keys
from zmerge_jax.types import VehicleControl

KEY = jnp.zeros((2,), jnp.uint32)


def run(small, params, state, steps, control=None):
    _, _, step = small
    history = []
    for i in range(steps):
        state, events = step(jax.random.PRNGKey(i), state, params, control)
        history.append((state, events))
    return state, history


@pytest.mark.parametrize("v_lane1, yields", [(0.3, True), (4.0, True), (5.0, False)])
def test_slow_down_for_blocked_only_below_decel_in_metres_per_second(small, quiet_params, v_lane1, yields):
    # SUMO 1.28's LC2013 compares the lane-1 vehicle's speed with getMaxDecel() itself (4.5 m/s here), not with
    # ACCEL2SPEED(decel) = 0.45 m/s: measured in replayed traffic (docs/sim2sim.md 6.12; a vehicle at 2.35 m/s took
    # the follow speed behind the blocked merger to 0.2 mm/s), pinned against SUMO in tests/test_sumo_replay.py.
    from zmerge_jax.dynamics import idm, strategic
    from zmerge_jax.dynamics.neighbours import lane_neighbours

    sim, _, _ = small
    d, road = quiet_params.driver, quiet_params.road
    assert float(d.decel) == pytest.approx(4.5)
    state = sim.state_from_arrays(quiet_params, [299.0, 280.0], [0.0, v_lane1], [0, 1])
    veh = state.vehicles
    r_lead = lane_neighbours(sim.layout, state.sorted_keys, (1, -1))[4]
    n = sim.num_slots
    v0 = idm.desired_speed(d, road.speed_limit)
    slots = jnp.arange(n, dtype=jnp.int32)
    blocked = slots == 0
    _, value = strategic.slow_down_for_blocked(quiet_params, veh, slots, jnp.ones((n,), bool), blocked, r_lead, v0,
                                               idm.free_term(d, veh.v, v0))
    assert bool(jnp.isfinite(value[1])) == yields
    assert not bool(jnp.isfinite(value[0]))   # the merger itself is on lane 0


def test_ramp_vehicle_merges_into_a_safe_gap(small, quiet_params):
    sim, _, _ = small
    # Lane-1 leader 40 m ahead and follower 30 m behind, all at 20 m/s: both gaps exceed the secure gap (20 m).
    state = sim.state_from_arrays(quiet_params, [230.0, 275.0, 195.0], [20.0, 20.0, 20.0], [0, 1, 1])
    new, [(_, events)] = run(small, quiet_params, state, 1)
    assert int(new.vehicles.lane[0]) == 1
    assert bool(events.merged[0]) and bool(events.merge_success[0])
    assert int(new.counters.ramp_success) == 1 and int(new.counters.ramp_failed) == 0


def test_ramp_vehicle_does_not_merge_into_an_unsafe_gap(small, quiet_params):
    sim, _, _ = small
    for follower_x, leader_x in [(210.0, 275.0),   # follower gap 12.5 m < secure gap 20 m
                                 (195.0, 245.0)]:  # leader gap 7.5 m < 20 m
        state = sim.state_from_arrays(quiet_params, [230.0, leader_x, follower_x], [20.0] * 3, [0, 1, 1])
        new, [(_, events)] = run(small, quiet_params, state, 1)
        assert int(new.vehicles.lane[0]) == 0
        assert bool(new.vehicles.merge_blocked[0]) and not bool(events.merged[0])


def test_blocked_merger_stops_before_the_dead_end_and_merges_when_a_gap_opens(small, quiet_params):
    sim, _, _ = small
    queue_x = np.arange(205.0, 320.0, 7.5)  # a standing queue on lane 1, bumper gaps 2.5 m
    x = np.concatenate([[255.0], queue_x])
    v = np.concatenate([[12.0], np.zeros_like(queue_x)])
    lane = np.concatenate([[0], np.ones_like(queue_x, dtype=int)])
    state = sim.state_from_arrays(quiet_params, x, v, lane)
    n = sim.num_slots
    hold = VehicleControl.none(n).replace(speed_mask=jnp.arange(n) >= 1)  # hold the queue at 0 m/s
    state, history = run(small, quiet_params, state, 150, hold)
    xs = np.array([float(s.vehicles.x[0]) for s, _ in history])
    lanes = np.array([int(s.vehicles.lane[0]) for s, _ in history])
    assert (lanes == 0).all()                       # never squeezed in
    assert xs.max() <= 300.0                        # never past the dead end
    assert float(state.vehicles.v[0]) < 0.01 and bool(state.vehicles.stopped[0])
    assert int(state.counters.collided) == 0
    # Open a gap beside it: drop the queued cars within 12 m of it.
    veh = state.vehicles
    gone = (veh.lane == 1) & (jnp.abs(veh.x - veh.x[0]) < 12.0)
    veh = veh.replace(active=veh.active & ~gone)
    state = state.replace(vehicles=veh, sorted_keys=sort_keys(sim.layout, veh.active, veh.lane, veh.x))
    state, history = run(small, quiet_params, state, 5, hold)
    assert int(state.vehicles.lane[0]) == 1
    merged = [bool(e.merged[0]) for _, e in history]
    assert any(merged)
    # It had stopped first, so it counts as a failed ramp vehicle, not a success.
    assert int(state.counters.ramp_failed) == 1 and int(state.counters.ramp_success) == 0


def test_blocked_merger_beside_a_moving_stream_stops_and_never_passes_the_dead_end(full):
    sim, params, _ = full
    # A dense stream held at 30 m/s on the mainline never leaves a secure gap for a slow merger.
    params = params.replace(traffic=params.traffic.replace(mainline_flow=jnp.float32(20000.0),
                                                           ramp_flow=jnp.float32(0.0)))
    x = np.concatenate([[240.0], np.arange(10.0, 320.0, 10.0)])
    lane = np.concatenate([[0], np.ones(31, dtype=int)])
    v = np.concatenate([[5.0], np.full(31, 30.0)])
    state = sim.state_from_arrays(params, x, v, lane)
    n = sim.num_slots
    hold = VehicleControl.none(n).replace(speed=jnp.full((n,), 30.0), speed_mask=jnp.arange(n) >= 1)
    state, history = run(full, params, state, 250, hold)
    xs = np.array([float(s.vehicles.x[0]) for s, _ in history])
    assert all(int(s.vehicles.lane[0]) == 0 for s, _ in history)
    # It brakes to fall in behind the cars beside it (LC2013) and comes to a stop on the acceleration lane.
    vs = np.array([float(s.vehicles.v[0]) for s, _ in history])
    assert xs.max() <= 300.0 and vs[-50:].max() < 0.5 and bool(state.vehicles.stopped[0])
    assert int(state.counters.collided) == 0


def test_only_the_most_downstream_of_two_mergers_takes_one_gap(small, quiet_params):
    sim, _, _ = small
    state = sim.state_from_arrays(quiet_params, [250.0, 235.0], [20.0, 20.0], [0, 0])
    new, _ = run(small, quiet_params, state, 1)
    assert [int(new.vehicles.lane[0]), int(new.vehicles.lane[1])] == [1, 0]


def test_no_lane_change_onto_the_acceleration_lane_from_the_mainline(small, quiet_params):
    sim, _, _ = small
    # A fast lane-1 car stuck behind a slow one, lane 2 blocked beside it, the acceleration lane empty.
    x = [205.0, 225.0, 200.0, 212.0, 224.0, 236.0]
    v = [25.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    lane = [1, 1, 2, 2, 2, 2]
    state = sim.state_from_arrays(quiet_params, x, v, lane)
    _, history = run(small, quiet_params, state, 60)
    for s, _ in history:
        on_lane0 = np.asarray(s.vehicles.active) & (np.asarray(s.vehicles.lane) == 0)
        assert not on_lane0.any()


def test_speed_gain_left_only_where_the_left_lane_lasts_20_seconds(small, quiet_params):
    sim, _, _ = small
    # Behind a slow car with a free left lane: LC2013 changes for speed only where the left lane runs on for 20 s
    # at its own speed (neighDist / v > 20, neighDist counted from the stretch's start: 320 m on the first
    # stretch, 120 m on the merging zone): it brakes first and changes below 16 m/s (6 m/s on the merging zone).
    n = sim.num_slots
    for x, v, lead_x, lead_v, top in [(20.0, 25.0, 60.0, 8.0, 16.0), (205.0, 20.0, 245.0, 2.0, 6.0)]:
        state = sim.state_from_arrays(quiet_params, [x, lead_x], [v, lead_v], [1, 1])
        hold = VehicleControl.none(n).replace(speed=jnp.full((n,), lead_v), speed_mask=jnp.arange(n) == 1)
        _, history = run(small, quiet_params, state, 100, hold)
        lanes = [int(s.vehicles.lane[0]) for s, _ in history]
        assert 2 in lanes
        assert float(history[lanes.index(2)][0].vehicles.v[0]) <= top


@pytest.mark.parametrize("leader_x, leader_accel, grows", [(300.0, -1.0, False), (140.0, 0.5, True)])
def test_speed_gain_compares_lc2013s_anticipated_speeds(small, quiet_params, leader_x, leader_accel, grows):
    # LC2013's anticipateFollowSpeed: with no leader accelerating, each lane's largest safe speed (here, 200 m behind
    # a braking leader and on the free left lane, both above v0, so equal: the left sum decays by 0.8 per second); with
    # an accelerating leader 40 m ahead, the follow speed one step on from v + a (1 - dt), lower than on the free left
    # lane: the sum grows. The IDM speed 1 s ahead (the model before) grew it in both (docs/sim2sim.md 6.13)
    from zmerge_jax.dynamics.lane_change import lane_changes

    sim, _, _ = small
    state = sim.state_from_arrays(quiet_params, [100.0, leader_x], [15.0, 14.0], [1, 1], accel=[0.0, leader_accel])
    veh = state.vehicles.replace(speed_gain_left=state.vehicles.speed_gain_left.at[0].set(0.1))
    lc = lane_changes(quiet_params, sim.layout, veh, state.sorted_keys, VehicleControl.none(sim.num_slots),
                      sim.driver_model, sim.accel_slots, sim.no_pass_right)
    dt = float(quiet_params.sim.step_length)
    if grows:
        assert float(lc.speed_gain_left[0]) > 0.1
    else:
        assert float(lc.speed_gain_left[0]) == pytest.approx(0.1 * 0.8 ** dt, rel=1e-5)


def test_keep_right_desire_is_lc2013s_legacy_acceptance(small, quiet_params):
    sim, _, _ = small
    d, road, dt = quiet_params.driver, quiet_params.road, float(quiet_params.sim.step_length)
    v0 = min(float(d.max_speed), float(d.speed_factor) * float(road.speed_limit))
    reduction = float(d.decel) * dt
    n = np.floor(v0 / reduction)
    brake_gap = dt * (n * v0 - reduction * n * (n + 1) / 2) + v0 * float(d.tau)  # MSCFModel::brakeGapEuler
    # Alone on the left lane at speed: the right lane can be driven at v0 for (320 m - brake gap) / v0 = 5.5 s
    # against an acceptance of 7 x v = 210 s, so the desire grows 40x slower than on an open road; SUMO's
    # vehicles do not return right on this road at speed (lanechange-output, docs/sim2sim.md 6.4).
    state = sim.state_from_arrays(quiet_params, [20.0], [30.0], [2])
    new, history = run(small, quiet_params, state, 1)
    v = float(new.vehicles.v[0])
    expected = dt * min(7.0 * max(1.0, v), (float(road.length) - brake_gap) / v0) / (7.0 * max(1.0, v)) / float(d.keep_right_time)
    assert float(new.vehicles.keep_right[0]) == pytest.approx(expected, rel=1e-4)
    _, history = run(small, quiet_params, state, 100)
    assert all(int(s.vehicles.lane[0]) == 2 for s, _ in history)
    # A right leader slower than v0 (and the same one ahead on the own lane, so that the right lane is as fast):
    # the room up to it less the secure gap at v0, over the speed difference, 4 s here, binds.
    state = sim.state_from_arrays(quiet_params, [20.0, 120.0, 120.0], [20.0, 25.0, 25.0], [2, 2, 1])
    new, _ = run(small, quiet_params, state, 1)
    x, v = np.asarray(new.vehicles.x, np.float64), np.asarray(new.vehicles.v, np.float64)
    room = x[2] - float(d.length) - x[0] - float(d.min_gap)
    secure = max(0.0, v0 * float(d.tau) + v0 * (v0 - v[2]) / (2 * np.sqrt(float(d.accel) * float(d.decel))))  # IDM
    seconds = min(7.0 * max(1.0, v[0]), (float(road.length) - brake_gap) / v0, max(0.0, room - secure) / (v0 - v[2]))
    assert seconds < 4.5
    expected = dt * seconds / (7.0 * max(1.0, v[0])) / float(d.keep_right_time)
    assert float(new.vehicles.keep_right[0]) == pytest.approx(expected, rel=1e-4)


@pytest.fixture(scope="module")
def small_follow():
    """(sim, params, jitted step) of ``small`` with ``driver.no_pass_right=follow`` (the form before 2026-12-20), no
    arrivals."""
    from conftest import DEFAULT_CONFIG, SMALL_SLOTS

    from zmerge_jax.config import load_config
    from zmerge_jax.simulator import Simulator
    cfg = load_config(DEFAULT_CONFIG, [f"traffic.max_vehicles={SMALL_SLOTS}", "traffic.penetration_rate=0.0",
                                       "traffic.mainline_flow=0", "traffic.ramp_flow=0", "driver.no_pass_right=follow"])
    sim, params = Simulator.from_config(cfg)
    return sim, params, jax.jit(sim.step)


def test_no_overtaking_on_the_right_follow(small_follow):
    sim, params, step = small_follow
    state = sim.state_from_arrays(params, [60.0, 75.0], [30.0, 20.0], [1, 2])
    new, _ = step(KEY, state, params)
    allowed = params.replace(driver=params.driver.replace(overtake_right=jnp.float32(1.0)))
    free, _ = step(KEY, state, allowed)
    assert float(new.vehicles.v[0]) < 30.0 - 0.1      # brakes behind the slower left-lane car in the same step
    assert float(free.vehicles.v[0]) >= 30.0          # with overtake_right it keeps its speed (or speeds up)


def test_no_overtaking_on_the_right_lc2013_never_slows_below_the_left_leader(small, quiet_params):
    sim, _, step = small
    params = quiet_params
    assert sim.no_pass_right == "lc2013"  # the default (configs/default.yaml)
    # 30 m/s on lane 1, a 20 m/s car 55 m ahead on lane 2 (it speeds up to its desired speed): following it would
    # need more than decel, so the advice is v - decel dt (from the second step on: advice is for the next step);
    # the vehicle stays behind it on its lane, never slower than the leader was a step before.
    state = sim.state_from_arrays(params, [60.0, 120.0], [30.0, 20.0], [1, 2])
    d, dt = params.driver, float(params.sim.step_length)
    speeds, lead_speeds, gaps, lanes, impulse = [], [], [], [], []
    for i in range(40):
        state, _ = step(jax.random.PRNGKey(i), state, params)
        v = state.vehicles
        speeds.append(float(v.v[0]))
        lead_speeds.append(float(v.v[1]))
        gaps.append(float(v.x[1] - v.x[0]) - float(d.length))
        lanes.append(int(v.lane[0]))
        impulse.append(float(v.speed_gain_left[0]))
    assert speeds[1] == pytest.approx(speeds[0] - float(d.decel) * dt, abs=1e-4)   # brakes at decel, not harder
    assert all(a >= b - 1e-4 for a, b in zip(speeds[1:], lead_speeds[:-1]))         # never below the leader's speed
    assert min(gaps) > 0.0 and set(lanes) == {1}                                    # never passes it on the right
    assert max(impulse) > 0.0                                                       # the impulse to change left


def test_no_pass_right_advice_forms(small, quiet_params):
    from zmerge_jax.dynamics import idm, strategic
    from zmerge_jax.dynamics.lane_change import no_pass_right_advice
    from zmerge_jax.dynamics.neighbours import Neighbour
    sim, params = small[0], quiet_params
    d, dt = params.driver, float(params.sim.step_length)
    v0 = idm.desired_speed(d, params.road.speed_limit)

    def advice(v_ego, v_lead, gap, speed_gain_left=0.0, p=params):
        state = sim.state_from_arrays(p, [100.0, 100.0 + float(d.length) + gap], [v_ego, v_lead], [1, 2])
        veh = state.vehicles.replace(speed_gain_left=state.vehicles.speed_gain_left.at[0].set(speed_gain_left))
        n = sim.num_slots
        lead = Neighbour(slot=jnp.where(jnp.arange(n) == 0, 1, -1), exists=jnp.arange(n) == 0)
        out = no_pass_right_advice(p, veh, lead, jnp.arange(n) == 0, jnp.zeros((n,), bool), v0,
                                   idm.free_term(d, veh.v, v0))
        return [np.asarray(a)[0] for a in out]

    applies, adv, impulse, dv = advice(30.0, 20.0, 20.0)            # close: stay at the leader's speed at least
    assert applies and impulse and dv == pytest.approx(10.0) and adv == pytest.approx(30.0 - float(d.decel) * dt)
    _, adv, _, _ = advice(20.3, 20.0, 0.5)                          # alongside: no slower than the leader
    assert adv == pytest.approx(20.0)
    _, adv, _, _ = advice(20.3, 20.0, 0.5, speed_gain_left=1.0)     # wants left for speed: may brake below it
    assert adv == pytest.approx(max(20.3 - float(d.decel) * dt, 20.0 - strategic.HELP_OVERTAKE))
    assert adv < 20.0
    applies, adv, _, _ = advice(30.0, 20.0, 300.0)                  # far: the free following speed, no impulse
    assert applies and adv >= 30.0 - 1e-4
    assert not advice(20.0, 25.0, 20.0)[0]                          # slower than the leader: no advice
    assert not advice(15.0, 10.0, 20.0)[0]                          # congested (below 60 km/h)
    allowed = params.replace(driver=d.replace(overtake_right=jnp.float32(1.0)))
    assert not advice(30.0, 20.0, 20.0, p=allowed)[0]


def test_controlled_vehicles_follow_the_hook(small, quiet_params):
    sim, _, step = small
    n = sim.num_slots
    # An AV on lane 1 asked to go left beside a car (no safety check, laneChangeMode 0) and to hold 10 m/s.
    state = sim.state_from_arrays(quiet_params, [100.0, 100.0], [20.0, 20.0], [1, 2], is_av=[True, False])
    control = VehicleControl.none(n).replace(
        speed=jnp.full((n,), 10.0), speed_mask=jnp.arange(n) == 0,
        lane_change=jnp.ones((n,), jnp.int32), lane_change_mask=jnp.arange(n) == 0)
    new, events = step(KEY, state, quiet_params, control)
    assert float(events.lane_change[0]) == 1
    # The forced change overlaps the car beside it: both are removed as a collision.
    assert bool(events.collided[0]) and bool(events.collided[1])
    assert int(new.counters.av_collided) == 1 and int(new.counters.collided) == 2
    state = sim.state_from_arrays(quiet_params, [100.0], [20.0], [1], is_av=[True])
    new, _ = step(KEY, state, quiet_params, control)
    assert float(new.vehicles.v[0]) == 10.0 and int(new.vehicles.lane[0]) == 2


def test_advice_on_the_acceleration_lanes_candidates_equals_advice_on_every_slot(full):
    """The strategic advice computed on the acceleration lane's (and lane 1's merging-zone) candidates only
    (``Simulator.accel_slots``) gives every slot the same lane change, advice and blocking-follower request as
    the same model computed on all 128 slots, over 1,500 steps of a crowded merge (1.25x mainline, 2x ramp demand)."""
    import dataclasses

    from zmerge_jax.dynamics import strategic
    from zmerge_jax.dynamics.lane_change import lane_changes

    sim, params, _ = full
    assert 0 < sim.accel_slots == strategic.accel_lane_capacity(100.0, 5.0) < sim.num_slots
    params = params.replace(traffic=params.traffic.replace(mainline_flow=params.traffic.mainline_flow * 1.25,
                                                           ramp_flow=params.traffic.ramp_flow * 2.0))
    control = VehicleControl.none(sim.num_slots)
    everyone = dataclasses.replace(sim, accel_slots=0)
    too_few = 2  # fewer candidates than the lane holds: some advice is lost (the comparison can fail)

    def body(state, key):
        new, _ = sim.step(key, state, params)
        # lane_changes on each post-step state and its sorted keys (no overlaps: the invariants of the phase)
        veh, keys = new.vehicles, new.sorted_keys
        a = lane_changes(params, sim.layout, veh, keys, control, sim.driver_model, sim.accel_slots)
        b = lane_changes(params, everyone.layout, veh, keys, control, everyone.driver_model, everyone.accel_slots)
        c = lane_changes(params, sim.layout, veh, keys, control, sim.driver_model, too_few)
        on_lane = jnp.sum(veh.active & (veh.lane == 0) & (veh.x >= params.road.merge_start))
        lost = jnp.sum(jnp.isfinite(b.lc_advice) != jnp.isfinite(c.lc_advice))
        return new, (a.direction, b.direction, a.lc_advice, b.lc_advice, a.merge_blocked, b.merge_blocked, on_lane, lost)

    state = sim.reset(KEY, params)
    _, (da, db, aa, ab, ma, mb, on_lane, lost) = jax.jit(
        lambda s: jax.lax.scan(body, s, jax.random.split(KEY, 1500)))(state)
    assert int(on_lane.max()) >= 5  # the candidates were exercised on a crowded acceleration lane
    assert int(lost.sum()) > 0      # ... where two candidates are too few
    assert int(jnp.sum(jnp.isfinite(ab))) > 100  # advice was given
    np.testing.assert_array_equal(np.asarray(da), np.asarray(db))
    np.testing.assert_array_equal(np.asarray(ma), np.asarray(mb))
    np.testing.assert_array_equal(np.isfinite(np.asarray(aa)), np.isfinite(np.asarray(ab)))
    finite = np.isfinite(np.asarray(ab))
    np.testing.assert_array_equal(np.asarray(aa)[finite], np.asarray(ab)[finite])


def _advice_setup(small, quiet_params, x, v, lane):
    from zmerge_jax.dynamics import idm
    from zmerge_jax.dynamics.neighbours import lane_neighbours

    sim, _, _ = small
    d = quiet_params.driver
    state = sim.state_from_arrays(quiet_params, x, v, lane)
    v0 = idm.desired_speed(d, quiet_params.road.speed_limit)
    return sim, state.vehicles, lane_neighbours(sim.layout, state.sorted_keys, (1, -1)), v0, idm.free_term(d, state.vehicles.v, v0)


def test_a_merger_follows_the_queue_mate_that_has_just_got_in_ahead_of_it(small, quiet_params):
    # SUMO's lane changer decides from the most downstream vehicle on and moves each at once, so the merger behind a
    # queue-mate that changes left in this step plans against it in lane 1, not against the lane-1 leader beyond.
    from zmerge_jax.dynamics import strategic
    from zmerge_jax.dynamics.lane_change import gap_tests

    end = float(quiet_params.road.accel_lane_end)
    sim, veh, nbs, v0, free = _advice_setup(small, quiet_params, [end - 22.5, end - 30.0], [0.0, 0.2], [0, 0])
    own_lead = nbs[0]
    n = sim.num_slots
    slots = jnp.arange(n, dtype=jnp.int32)
    urgent = slots < 2
    remaining = jnp.full((n,), 10.0)
    left_space = quiet_params.road.accel_lane_end - veh.x
    lead_ok, _ = gap_tests(quiet_params, veh, own_lead, own_lead)
    args = (urgent, remaining, left_space, v0, free)
    every = (slots, jnp.ones((n,), bool))
    held = strategic.collect(n, strategic.behind_changed_leader(quiet_params, veh, *every, own_lead, lead_ok,
                                                                slots == 0, *args))
    assert float(held[1]) < 0.2 - 1e-3            # the merger slows behind the one now ahead of it in lane 1
    assert not bool(jnp.isfinite(held[0]))         # nothing for the one that changed
    none = strategic.collect(n, strategic.behind_changed_leader(quiet_params, veh, *every, own_lead, lead_ok,
                                                                jnp.zeros((n,), bool), *args))
    assert not bool(jnp.isfinite(none).any())      # no change ahead: no advice


def test_an_own_advice_below_vmin_does_not_hide_the_other(small, quiet_params):
    # A slow urgent merger blocked by both lane-1 neighbours and letting the follower pass has two advices of its own:
    # fall in behind the leader (0 here) and slow down to be passed (below vMin here). SUMO tests each against
    # [vMin, vMax] on its own; taking their minimum first dropped both and the merger crept on.
    from zmerge_jax.dynamics import strategic
    from zmerge_jax.dynamics.lane_change import gap_tests

    end = float(quiet_params.road.accel_lane_end)
    merger_x = end - 13.6
    x = [merger_x, merger_x + 6.0, merger_x - 7.2]      # merger on lane 0; lane-1 leader and follower overlapping it
    sim, veh, nbs, v0, free = _advice_setup(small, quiet_params, x, [0.16, 0.1, 0.0], [0, 1, 1])
    lead, foll = nbs[2], nbs[3]
    lead_ok, foll_ok = gap_tests(quiet_params, veh, lead, foll)
    assert not bool(lead_ok[0]) and not bool(foll_ok[0])
    n = sim.num_slots
    slots = jnp.arange(n, dtype=jnp.int32)
    advice = strategic.merge_advice(quiet_params, veh, slots, jnp.ones((n,), bool), slots == 0, jnp.full((n,), 1.7),
                                    quiet_params.road.accel_lane_end - veh.x, lead, foll, lead_ok, foll_ok, v0, free)
    own = strategic.collect(n, (advice.dest, advice.value))
    assert float(own[0]) == pytest.approx(0.0, abs=1e-6)


def test_patch_speed_slows_a_blocked_cooperative_change_by_half_the_step_braking(quiet_params):
    # LC2013 _patchSpeed with no usable advice: a cooperative change blocked by the target lane's leader takes
    # (vMin + vWanted) / 2; SUMO does so to 2 mm/s in the replayed traffic of docs/sim2sim.md 6.11
    from zmerge_jax.dynamics import strategic

    d, dt = quiet_params.driver, quiet_params.sim.step_length
    v, wanted = jnp.full((3,), 20.0), jnp.full((3,), 20.2)
    coop = jnp.array([True, False, True])
    advice = jnp.array([jnp.inf, jnp.inf, 20.0])          # the third has a usable advice: that one wins
    out = strategic.patch_speed(d, wanted, advice, v, coop, dt)
    assert float(out[0]) == pytest.approx((20.0 - float(d.decel) * dt + 20.2) / 2)
    assert float(out[1]) == pytest.approx(20.2)
    weight = float(jnp.clip(jnp.where(d.lc_cooperative_speed < 0, d.lc_cooperative, d.lc_cooperative_speed), 0, 1))
    assert float(out[2]) == pytest.approx(weight * 20.0 + (1 - weight) * 20.2)


@pytest.mark.parametrize("merger_x, follower_x, lane2_x, flagged, helps", [
    (207.0, 197.0, 199.0, True, False),    # before the merging point, lane 2 beside: blocked by its leader, flagged
    (207.0, 197.0, 400.0, False, True),    # lane 2 free: it changes instead
    (290.0, 280.0, 282.0, False, False),   # beside the acceleration lane: SUMO's strategic "stay" right comes first
])
def test_a_blocking_follower_whose_left_change_is_blocked_by_the_leader_is_flagged(small, quiet_params, merger_x,
                                                                                   follower_x, lane2_x, flagged,
                                                                                   helps):
    # An urgent merger asks its lane-1 follower to make room; that follower wants to move to lane 2 (cooperative)
    # and, with a lane-2 vehicle beside it, is blocked by that lane's leader: coop_blocked, where LC2013's
    # _patchSpeed takes (vMin + vWanted) / 2. With lane 2 free it changes instead. Beside the acceleration lane
    # SUMO's check of the right lane (a dead end) returns a strategic stay, and _patchSpeed's strategic branch
    # (vWanted) comes first, so no flag there (docs/sim2sim.md 6.12). Neither the merger (a strategic change)
    # nor the lane-2 vehicle is ever flagged.
    from zmerge_jax.dynamics.lane_change import lane_changes

    sim, _, _ = small
    state = sim.state_from_arrays(quiet_params, [merger_x, follower_x, lane2_x], [5.0, 10.0, 10.0], [0, 1, 2])
    veh = state.vehicles
    lc = lane_changes(quiet_params, sim.layout, veh, sort_keys(sim.layout, veh.active, veh.lane, veh.x),
                      VehicleControl.none(sim.num_slots), sim.driver_model, sim.accel_slots, sim.no_pass_right)
    assert bool(lc.coop_blocked[1]) == flagged
    assert int(lc.direction[1]) == (1 if helps else 0)
    assert not bool(lc.coop_blocked[0]) and not bool(lc.coop_blocked[2])
