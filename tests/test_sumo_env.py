"""The SUMO twin against real SUMO: observations from snapshots, AV actions carried out, event accounting.

Road (configs/default.yaml): ramp edge x 100-200, merge edge 200-300 (lane merge_0 = zmerge lane 0, the
acceleration lane), main 0-200 and out 300-320 (SUMO lane i = zmerge lane i + 1). dt 0.1 s, IDM defaults.
Scripted vehicles are added with ``libsumo.vehicle.add`` on a road without flows.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG  # noqa: E402
from tests.sumo_reference import next_speed  # noqa: E402
from zmerge_jax.actions import HybridAction  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.env import MergeEnv  # noqa: E402
from zmerge_jax.methods import ACCELERATE, GAP, KEEP, LEFT  # noqa: E402
from sumo_validate.env import SumoMergeEnv  # noqa: E402
from sumo_validate.settings import SumoSettings  # noqa: E402

DT = 0.1
KEY = jax.random.PRNGKey(0)


@pytest.fixture(scope="module")
def settings(tmp_path_factory):
    return SumoSettings(cache_dir=str(tmp_path_factory.mktemp("sumo_cache")))


@pytest.fixture(scope="module")
def quiet_twin(settings):
    """A 32-slot twin on a road without flows, for scripted vehicles."""
    cfg = load_config(DEFAULT_CONFIG, ["traffic.max_vehicles=32", "traffic.mainline_flow=0", "traffic.ramp_flow=0"])
    twin = SumoMergeEnv(cfg, settings, duration=30.0)
    yield twin
    twin.close()


def actions(twin, kinds: dict, accel: dict | None = None, gap: dict | None = None) -> HybridAction:
    """Keep for every slot except the SUMO ids in ``kinds`` (with their accel/gap parameters)."""
    n = twin.num_slots
    kind, acc, gp = np.full(n, KEEP, np.int32), np.zeros(n, np.float32), np.full(n, 5.0, np.float32)
    slot = {vid: i for i, vid in enumerate(twin.vehicle_ids) if vid is not None}
    for vid, k in kinds.items():
        kind[slot[vid]] = k
    for vid, a in (accel or {}).items():
        acc[slot[vid]] = a
    for vid, g in (gap or {}).items():
        gp[slot[vid]] = g
    return HybridAction(jnp.asarray(kind), jnp.asarray(acc), jnp.asarray(gp))


def add(twin, vid, edge, lane, pos, speed, vtype="av"):
    route = "r_ramp" if edge == "ramp" else ("r_main" if edge == "main" else None)
    if route is None:  # a route that starts on the merge edge
        route = f"r_{edge}_{vid}"
        twin.libsumo.route.add(route, ["merge", "out"])
    twin.libsumo.vehicle.add(vid, route, typeID=vtype, departLane=str(lane), departPos=str(pos), departSpeed=str(speed))


def slot_of(twin, vid):
    return twin.vehicle_ids.index(vid)


def test_observation_from_a_sumo_snapshot_equals_the_jax_function(settings):
    """Read SUMO independently (lane ids, positions, speeds, SUMO's own acceleration and route) and build the
    observation with zmerge_jax's functions; the twin's observation of every vehicle must be the same."""
    cfg = load_config(DEFAULT_CONFIG, ["traffic.max_vehicles=64"])
    with SumoMergeEnv(cfg, settings, duration=20.0) as twin:
        obs, state = twin.reset(seed=3)
        keep = actions(twin, {})
        for _ in range(150):
            obs, state, *_ = twin.step(KEY, keep)
        ts = twin.libsumo
        ids = list(ts.vehicle.getIDList())
        assert len(ids) >= 10
        lanes = [twin.scenario.lane_map[ts.vehicle.getLaneID(v)] for v in ids]
        x = [off + ts.vehicle.getLanePosition(v) for v, (_, off) in zip(ids, lanes)]
        sim = twin.sim
        ref_state = sim.state_from_arrays(
            twin.params, x, [ts.vehicle.getSpeed(v) for v in ids], [lane for lane, _ in lanes],
            is_av=[ts.vehicle.getTypeID(v) == "av" for v in ids],
            from_ramp=[ts.vehicle.getRouteID(v) == "r_ramp" for v in ids],
            min_gap=[ts.vehicle.getMinGap(v) for v in ids], accel=[ts.vehicle.getAcceleration(v) for v in ids])
        env, _ = MergeEnv.from_config(cfg)
        ref_obs, ref_env_state = env.state_from_sim(twin.params, ref_state)
        slots = [slot_of(twin, v) for v in ids]
        np.testing.assert_allclose(np.asarray(obs)[slots], np.asarray(ref_obs)[: len(ids)], atol=2e-5)
        np.testing.assert_array_equal(np.asarray(state.agents)[slots], np.asarray(ref_env_state.agents)[: len(ids)])
        assert np.asarray(state.agents).sum() > 0
        assert (np.abs(np.asarray(ref_obs)[: len(ids), 9]) > 0).any()  # SUMO's acceleration is in the observation


def test_av_actions_are_carried_out_in_sumo_as_decoded(quiet_twin):
    twin = quiet_twin
    twin.reset(seed=1)
    add(twin, "merger", "merge", 0, 20.0, 15.0)          # zmerge lane 0, x = 220
    add(twin, "braker", "main", 0, 100.0, 20.0)          # zmerge lane 1, x = 100
    add(twin, "leader", "main", 1, 130.0, 20.0, "hv")    # zmerge lane 2, x = 130
    add(twin, "gapper", "main", 1, 100.0, 20.0)          # 25 m behind the leader
    _, state, *_ = twin.step(KEY, actions(twin, {}))     # insertion step: nobody moves (SUMO)
    veh = state.sim.vehicles
    assert float(veh.x[slot_of(twin, "merger")]) == pytest.approx(220.0)
    assert float(veh.x[slot_of(twin, "braker")]) == pytest.approx(100.0)
    assert int(veh.lane[slot_of(twin, "gapper")]) == 2 and bool(state.agents[slot_of(twin, "gapper")])

    act = actions(twin, {"merger": LEFT, "braker": ACCELERATE, "gapper": GAP}, accel={"braker": -3.0},
                  gap={"gapper": 15.0})
    _, state, _, _, info = twin.step(KEY, act)
    ts, veh = twin.libsumo, state.sim.vehicles
    assert np.asarray(info["checked_kind"])[slot_of(twin, "merger")] == LEFT  # the profiler let it through
    assert ts.vehicle.getLaneID("merger") == "merge_1" and int(veh.lane[slot_of(twin, "merger")]) == 1
    # accelerate(a): v + a dt applied exactly (speedMode 32), Euler position update
    assert ts.vehicle.getSpeed("braker") == pytest.approx(20.0 - 3.0 * DT, abs=1e-5)  # float32 decoding
    assert float(veh.x[slot_of(twin, "braker")]) == pytest.approx(100.0 + (20.0 - 0.3) * DT, abs=1e-4)
    # gap(g): SUMO's IDM now uses s0 = 15 m: 25 m gap, both at 20 m/s
    assert ts.vehicle.getMinGap("gapper") == pytest.approx(15.0)
    assert float(veh.min_gap[slot_of(twin, "gapper")]) == pytest.approx(15.0)
    expected = next_speed(20.0, 32.0, leader=(130.0 - 5.0 - 100.0, 20.0), s0=15.0)
    assert expected < 20.0 - 1.0 * DT  # brakes clearly (with s0 = 2.5 it would not)
    assert ts.vehicle.getSpeed("gapper") == pytest.approx(expected, abs=1e-6)
    c = twin.counters
    assert c["ramp_merged"] == 1 and c["ramp_success"] == 1 and c["lane_changes"] == 1


def test_an_agent_kind_outside_0_to_4_is_refused_before_sumo_steps(quiet_twin):
    """The twin counts such kinds in its compiled profiling call; ``check_kinds`` then names them, SUMO untouched.
    A non-agent's kind is not looked at."""
    twin = quiet_twin
    twin.reset(seed=1)
    add(twin, "agent", "main", 1, 100.0, 20.0)
    add(twin, "human", "main", 0, 100.0, 20.0, "hv")
    _, state, *_ = twin.step(KEY, actions(twin, {}))
    assert bool(state.agents[slot_of(twin, "agent")]) and not bool(state.agents[slot_of(twin, "human")])
    twin.step(KEY, actions(twin, {"human": 9}))  # not an agent: passes
    time_before = twin.libsumo.simulation.getTime()
    for bad in (5, -1):
        with pytest.raises(ValueError, match="action.kind must be an integer in 0..4"):
            twin.step(KEY, actions(twin, {"agent": bad}))
    assert twin.libsumo.simulation.getTime() == time_before


def test_collision_and_ramp_accounting_on_a_scripted_scenario(quiet_twin):
    twin = quiet_twin
    twin.reset(seed=1)
    add(twin, "lead", "main", 0, 100.0, 10.0)
    add(twin, "rear", "main", 0, 10.0, 20.0)
    add(twin, "stopper", "merge", 0, 80.0, 0.8)   # brakes to a stop on the acceleration lane, merges later
    add(twin, "quick", "merge", 0, 10.0, 15.0)    # merges at once
    twin.step(KEY, actions(twin, {}))
    collision_step, steps = None, 0
    while collision_step is None and steps < 80:
        kinds = {"lead": ACCELERATE, "rear": ACCELERATE}
        accel = {"lead": -4.5, "rear": 2.6, "stopper": -4.5}
        if steps == 0:
            kinds["quick"] = LEFT
        if steps < 3:
            kinds["stopper"] = ACCELERATE
        elif steps == 6:
            kinds["stopper"] = LEFT
        slots = {v: slot_of(twin, v) for v in ("lead", "rear")}
        _, state, reward, done, info = twin.step(KEY, actions(twin, kinds, accel))
        steps += 1
        if np.asarray(info["events"].collided).any():
            collision_step = steps
            collided = np.asarray(info["events"].collided)
            assert collided[[slots["lead"], slots["rear"]]].all() and collided.sum() == 2
            safety = np.asarray(info["reward_terms"]["safety"])
            assert (safety[[slots["lead"], slots["rear"]]] == -1.0).all()
            assert np.asarray(done)[[slots["lead"], slots["rear"]]].all()
    assert collision_step is not None, "the scripted rear-end collision did not happen"
    ts = twin.libsumo
    assert "lead" not in ts.vehicle.getIDList() and "rear" not in ts.vehicle.getIDList()  # removed (collision.action)
    assert ts.vehicle.getLaneID("stopper") == "merge_1" and ts.vehicle.getLaneID("quick") == "merge_1"
    c = twin.counters
    assert (c["collided"], c["av_collided"], c["exited"]) == (2, 2, 0)
    assert (c["ramp_merged"], c["ramp_success"], c["ramp_failed"]) == (2, 1, 1)  # "stopper" stopped first
    assert bool(state.sim.vehicles.stopped[slot_of(twin, "stopper")])
