"""LC2013 facts the fast model relies on, pinned against the real SUMO (libsumo) on the twin's network.

Each builds a state by hand on the merge edge, steps SUMO once and compares the next speed with SUMO's own
follow speed and with the fast model's step from the same state (docs/sim2sim.md 6.12)."""
import jax
import pytest

from zmerge_jax.types import VehicleControl

from sumo_validate.network import HV_TYPE, MERGE, build_scenario
from sumo_validate.replay import advised, quiet
from sumo_validate.settings import SumoSettings, import_sumo

pytestmark = pytest.mark.xdist_group("sumo_lc2013")


def sumo_after_one_step(cfg, vehicles):
    """vehicles: (id, zmerge lane, x, v) on the merge edge; returns ({id: (x, v)} after the first step that moved
    them (and ran a lane-change phase with them), {id: v} one step later, and SUMO's follow speed for "a" behind
    "m", POSITION_EPS closer, in the first of the two)."""
    ts, _ = import_sumo()
    scenario = build_scenario(quiet(cfg), SumoSettings(), duration=10.0)
    x0 = float(cfg.road.merge_start)
    ts.start(scenario.sumo_args(seed=0))
    try:
        ts.route.add("r_merge_only", [MERGE, "out"])
        for vid, lane, x, v in vehicles:
            ts.vehicle.add(vid, "r_merge_only", typeID=HV_TYPE, departLane=str(lane), departPos=f"{x - x0:.3f}",
                           departSpeed=f"{v:.3f}")
        ts.simulationStep()   # insertion comes after the lane-change phase: the first phase that sees them is the next
        ts.simulationStep()
        first = {vid: (x0 + ts.vehicle.getLanePosition(vid), ts.vehicle.getSpeed(vid)) for vid, *_ in vehicles}
        gap = first["m"][0] - float(cfg.driver.length) - first["a"][0] - float(cfg.driver.min_gap)
        follow = ts.vehicle.getFollowSpeed("a", first["a"][1], gap - 0.1, first["m"][1], float(cfg.driver.decel), "m")
        ts.simulationStep()
        after = {vid: ts.vehicle.getSpeed(vid) for vid, *_ in vehicles}
    finally:
        ts.close()
    return first, after, follow


@pytest.mark.parametrize("v_merger, v_lane1, follows", [(5.84, 2.35, True), (9.0, 4.8, False)])
def test_slow_down_for_blocked_threshold_is_decel_in_metres_per_second(default_cfg, small, quiet_params, v_merger,
                                                                       v_lane1, follows):
    # a merger 60 m before the dead end, urgent and blocked by the lane-1 vehicle just behind it, fast enough that
    # its request to that vehicle (let it cut in) asks for no braking; a lane-2 vehicle alongside keeps the lane-1
    # one from moving over. Below decel's number in m/s (4.5) the lane-1 vehicle takes the follow speed behind the
    # merger (POSITION_EPS closer) in SUMO 1.28 (at 2.35 m/s, where ACCEL2SPEED(decel) = 0.45 m/s would not let it),
    # above it it does not; the fast model agrees with both
    end = float(default_cfg.road.accel_lane_end)
    x_m = end - 60.0
    x_a = x_m - float(default_cfg.driver.length) - float(default_cfg.driver.min_gap) - 0.3
    vehicles = [("m", 0, x_m, v_merger), ("a", 1, x_a, v_lane1), ("b", 2, x_a, v_lane1)]
    first, after, follow = sumo_after_one_step(default_cfg, vehicles)
    if follows:
        assert first["a"][1] < float(default_cfg.driver.decel)
        assert after["a"] == pytest.approx(follow, abs=1e-3)
        assert after["a"] < first["a"][1]
    else:
        assert first["a"][1] > float(default_cfg.driver.decel)
        assert after["a"] > follow + 0.05

    sim, _, step = small
    order = ["m", "a", "b"]
    state = sim.state_from_arrays(quiet_params, [first[u][0] for u in order], [first[u][1] for u in order],
                                  [0, 1, 2], from_ramp=[True, False, False])
    # the advice SUMO gave in the insertion step's lane-change phase, computed on the same state, then one step
    control = VehicleControl.none(sim.num_slots)
    state, _ = step(jax.random.PRNGKey(0), advised(sim, quiet_params, state, control), quiet_params, control)
    assert float(state.vehicles.v[1]) == pytest.approx(after["a"], abs=0.01)
