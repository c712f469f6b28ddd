"""sumo_validate.replay against the real SUMO: a fast road replayed with its own arrivals (docs/sim2sim.md 6.11)."""
import jax
import numpy as np
import pytest

from zmerge_jax.calibration import simulate, stack
from zmerge_jax.rollout import Trajectory

from sumo_validate import replay

pytestmark = pytest.mark.xdist_group("sumo_replay")  # one worker records the road once (make test: -n 2)

STEPS = 500          # the recorded run (as test_merge_events, so the compiled simulate is shared)
AGREE_STEPS = 30     # 3 s after each arrival (1 s before the model kept a merger whose rear is still on the ramp
                     # the ramp follower's leader, as SUMO does; docs/sim2sim.md 6.12)


@pytest.fixture(scope="module")
def recorded(small):
    sim, params, _ = small
    params = params.replace(traffic=params.traffic.replace(ramp_flow=params.traffic.ramp_flow * 2))
    _, traj = jax.device_get(simulate(sim, stack([params]), jax.random.PRNGKey(3), 2, STEPS, record=True))
    return Trajectory(*(np.asarray(getattr(traj, f))[0, 0] for f in ("x", "v", "lane", "active")))


def test_a_fast_road_replayed_in_sumo_follows_it_vehicle_by_vehicle(recorded, default_cfg):
    steps = 200
    sumo, ids, late = replay.sumo_replay(default_cfg, recorded, steps)
    arrivals = replay.arrivals(recorded)
    assert len(ids) == sum(len(a) for t, a in arrivals.items() if t < steps) >= 10
    assert late == 0                       # SUMO placed every arrival in its step
    x, v, lane, active = (np.asarray(getattr(recorded, k)) for k in ("x", "v", "lane", "active"))
    compared = 0
    for j, vid in enumerate(ids):
        slot, t0 = (int(p) for p in vid[1:].split("_"))
        for t in range(t0, min(t0 + AGREE_STEPS, steps)):
            if not (active[t, slot] and sumo.active[t, j]):
                continue
            assert lane[t, slot] == sumo.lane[t, j], (vid, t)
            assert abs(x[t, slot] - sumo.x[t, j]) < 0.05, (vid, t, x[t, slot], sumo.x[t, j])
            assert abs(v[t, slot] - sumo.v[t, j]) < 0.05, (vid, t, v[t, slot], sumo.v[t, j])
            compared += 1
    assert compared > 200


def test_one_step_parity_from_sumo_states_is_close_off_the_merge(recorded, default_cfg, small, quiet_params):
    sim, _, _ = small
    result = replay.onestep(default_cfg, recorded, every=10, steps=200, sim=sim, params=quiet_params)
    assert result and sum(z["n"] for z in result.values()) > 100
    for name, z in result.items():
        assert len(z["largest"]) == min(z["differ"], 4)
        if not name.startswith("acceleration") and "merging" not in name:
            assert z["p50"] < 0.01, (name, z)     # away from the merge the fast step is SUMO's step
    text = replay.onestep_text(result)
    assert "next speed p50" in text


def test_the_rebuilt_lookahead_speed_is_sumos_on_the_ramp_and_the_acceleration_lane(recorded, default_cfg):
    # LC2013's myLookAheadSpeed, read from SUMO (getParameter, two decimals), against replay.lookahead_history's
    # rebuild from SUMO's speeds (strategic.update_lookahead, 0 on the single-lane ramp): equal wherever it decides
    # something, on lane 0 (docs/sim2sim.md 6.12; carried over from the insertion speed it was off by up to 20 m/s)
    seen = []

    def probe(ts, t, present, where):
        if t % 5 == 0:
            seen.extend((t, u, *where(u), float(ts.vehicle.getParameter(u, "laneChangeModel.lookAheadSpeed")))
                        for u in present if where(u)[0] == 0)

    steps = 300
    sumo, ids, _ = replay.sumo_replay(default_cfg, recorded, steps, probe)
    col = {u: j for j, u in enumerate(ids)}
    rebuilt = replay.lookahead_history(default_cfg, sumo)
    start = float(default_cfg.road.merge_start)
    on_accel = [abs(rebuilt[t, col[u]] - s) for t, u, _, x, s in seen if x >= start]
    on_ramp = [abs(rebuilt[t, col[u]] - s) for t, u, _, x, s in seen if x < start]
    assert len(on_accel) > 20 and len(on_ramp) > 20
    assert max(on_accel) < 0.006 and max(on_ramp) < 0.006


def test_the_fast_lane_changer_on_sumos_states_changes_where_sumo_does(recorded, default_cfg, small, quiet_params):
    # every step of the replay: the fast lane changer on SUMO's pre-change state, its sums carried along SUMO's
    # trajectory. With LC2013's anticipateFollowSpeed (the safe speed, or the follow speed one step on from
    # v + a (1 - dt) where a leader accelerates) it makes SUMO's changes and no other; with the IDM speed 1 s ahead
    # it changed left for speed upstream where SUMO saw no gain, and its sum was at the threshold where SUMO's was not
    # in 13 % of these lane-1 vehicle-steps (1.6 % now; docs/sim2sim.md 6.13)
    sim, _, _ = small
    result = replay.speed_gain_trace(default_cfg, recorded, 500, sim=sim, params=quiet_params)
    changes = result["changes"]
    mainline = [c for name, c in changes.items() if name.startswith("lane")]
    assert sum(c["sumo"] for c in mainline) >= 5
    for name, c in changes.items():
        if name.startswith("lane"):
            assert c["sumo"] == c["fast"] == c["both"], (name, c)
        else:  # the mergers' changes (one of 13 here is a step late in the fast model)
            assert c["both"] >= c["sumo"] - 1 and c["fast"] <= c["sumo"], (name, c)
    sums = result["sums"]
    n = sum(c["n"] for c in sums.values())
    assert n > 1000 and sum(c["sumo"] for c in sums.values()) > 50
    assert sum(c["agree"] for c in sums.values()) >= 0.97 * n, replay.speed_gain_text(result)
