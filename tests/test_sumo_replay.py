"""sumo_validate.replay against the real SUMO: a fast road replayed with its own arrivals (docs/sim2sim.md 6.11)."""
import jax
import numpy as np
import pytest

from zmerge_jax.calibration import simulate, stack
from zmerge_jax.rollout import Trajectory

from sumo_validate import replay

pytestmark = pytest.mark.xdist_group("sumo_replay")  # one worker records the road once (make test: -n 2)

STEPS = 500          # the recorded run (as test_merge_events, so the compiled simulate is shared)
AGREE_STEPS = 10     # 1 s after each arrival: later a ramp vehicle can part from SUMO's where a merger ahead of it
                     # changed lanes with its back still on the ramp (SUMO keeps it the ramp's leader; 6.11)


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
