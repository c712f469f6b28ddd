"""Which vehicles a vehicle's car following looks at: SUMO's planMove across edge boundaries (docs/model.md step 1),
and LC2013's look-ahead speed on the single-lane ramp. Measured against SUMO in docs/sim2sim.md 6.12."""
import jax.numpy as jnp
import pytest

from zmerge_jax.dynamics import idm, strategic
from zmerge_jax.dynamics.lane_change import lane_changes
from zmerge_jax.dynamics.neighbours import sort_keys
from zmerge_jax.types import VehicleControl


def next_speeds(sim, params, x, v, lane, from_ramp=None):
    state = sim.state_from_arrays(params, x, v, lane, from_ramp=from_ramp)
    v_next, _, _ = sim.plan_speeds(params, state.vehicles, state.sorted_keys, VehicleControl.none(sim.num_slots))
    return [float(a) for a in v_next[:len(x)]]


def follow(params, v, gap, v_leader):
    d = params.driver
    v0 = idm.desired_speed(d, params.road.speed_limit)
    return float(idm.finalize_speed(d, v, idm.follow_speed(d, v, gap, v_leader, True, v0, d.min_gap,
                                                          params.sim.step_length), v0, params.sim.step_length))


def test_a_vehicle_follows_the_last_vehicle_on_the_next_edge_too(small, quiet_params):
    # ego on the mainline edge at 120 m, its leader at 165 m a little faster, a queue standing on the merge edge at 215 m:
    # SUMO's IDM brakes for the standing one already (its follow speed is the lower), as it does 120 to 180 m before
    # the merging point in replayed traffic; the fast model used to see the leader only
    sim, _, _ = small
    p, d = quiet_params, quiet_params.driver
    with_queue = next_speeds(sim, p, [120.0, 165.0, 215.0], [20.0, 22.0, 0.0], [1, 1, 1])
    alone = next_speeds(sim, p, [120.0, 165.0], [20.0, 22.0], [1, 1])
    to_queue = follow(p, 20.0, 215.0 - float(d.length) - 120.0, 0.0)
    assert to_queue < alone[0] - 0.1
    assert with_queue[0] == pytest.approx(to_queue, abs=1e-4)


def test_only_the_next_edge_counts(small, quiet_params):
    # the same standing vehicle two edges ahead (on the exit edge past the acceleration lane's end) is not looked at
    sim, _, _ = small
    p = quiet_params
    end = float(p.road.accel_lane_end)
    far = next_speeds(sim, p, [100.0, 250.0, end + 5.0], [20.0, 20.0, 0.0], [1, 1, 1])
    near = next_speeds(sim, p, [100.0, 250.0], [20.0, 20.0], [1, 1])
    assert far[0] == pytest.approx(near[0], abs=1e-6)


@pytest.mark.parametrize("merger_x, followed", [(202.0, True), (206.0, False)])
def test_a_ramp_vehicle_follows_a_merger_whose_rear_is_still_on_the_ramp(small, quiet_params, merger_x, followed):
    # a merger that changed into lane 1 with its rear before the merging point stays on the ramp lane in SUMO
    # (the new lane has no predecessor on the ramp, enterLaneAtLaneChange keeps the old further lane) and the ramp
    # vehicle behind it keeps following it; once its rear has passed, it does not
    sim, _, _ = small
    p, d = quiet_params, quiet_params.driver
    ramp_x = float(p.road.merge_start) - 15.0
    out = next_speeds(sim, p, [ramp_x, merger_x], [15.0, 5.0], [0, 1], from_ramp=[True, True])
    behind = follow(p, 15.0, merger_x - float(d.length) - ramp_x, 5.0)
    if followed:
        assert out[0] == pytest.approx(behind, abs=1e-4)
    else:
        assert out[0] > behind + 0.1


def test_the_lookahead_speed_starts_where_the_acceleration_lane_begins(small, quiet_params):
    # on the single-lane ramp SUMO runs no lane changer and resets LC2013 each step, so the look-ahead speed is 0
    # there and jumps to the speed on the acceleration lane, not carried over from the insertion speed
    assert float(strategic.update_lookahead(jnp.asarray(25.0), jnp.asarray(10.0), 0.1, True)) == 0.0
    assert float(strategic.update_lookahead(jnp.asarray(0.0), jnp.asarray(10.0), 0.1, False)) == 10.0
    sim, _, _ = small
    p = quiet_params
    start = float(p.road.merge_start)
    # (a lane-1 vehicle alongside keeps the second from changing, which would reset it)
    state = sim.state_from_arrays(p, [start - 20.0, start + 1.0, start + 2.0], [25.0, 12.0, 12.0], [0, 0, 1])
    veh = state.vehicles.replace(lookahead_speed=state.vehicles.lookahead_speed.at[:2].set(30.0))
    lc = lane_changes(p, sim.layout, veh, sort_keys(sim.layout, veh.active, veh.lane, veh.x),
                      VehicleControl.none(sim.num_slots), sim.driver_model, sim.accel_slots, sim.no_pass_right)
    assert float(lc.lookahead_speed[0]) == 0.0
    assert int(lc.direction[1]) == 0
    assert float(lc.lookahead_speed[1]) == pytest.approx(0.99 * 30.0 + 0.01 * 12.0, rel=1e-5)
