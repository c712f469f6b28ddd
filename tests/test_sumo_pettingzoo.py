"""The PettingZoo ParallelEnv face of the SUMO twin: PettingZoo's own API test, and the twin's numbers."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG, ROOT  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from sumo_validate.pettingzoo_env import parallel_env  # noqa: E402
from sumo_validate.settings import SumoSettings  # noqa: E402


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    pytest.importorskip("pettingzoo", reason="needs the pettingzoo extra: pip install -e '.[pettingzoo]'")
    cfg = load_config(DEFAULT_CONFIG, ["traffic.max_vehicles=64"])
    e = parallel_env(cfg, SumoSettings(cache_dir=str(tmp_path_factory.mktemp("sumo_cache"))), duration=8.0)
    yield e
    e.close()


def test_pettingzoo_parallel_api(env):
    from pettingzoo.test import parallel_api_test
    parallel_api_test(env, num_cycles=60)


def test_agents_observations_and_rewards_are_the_twins(env):
    """Agents, observations and rewards against SUMO's own getters: the ego speed and lane of each observation,
    and the efficiency term (-|mean v - v_M| / v_M - |v - v_M| / v_M) recomputed from every vehicle's speed; the
    reward is the paper's sum of w_k tanh(r_k) of the raw terms the face reports."""
    env.reset(seed=2)
    cfg, traci = env.twin.cfg, env.twin.libsumo
    v_max, lanes = cfg.road.speed_limit, cfg.road.num_lanes
    weights = {k: getattr(cfg.reward, f"w_{k}") for k in ("efficiency", "safety", "comfort", "queue", "deadlock",
                                                          "lane_change")}
    steps, checked = env.twin.num_steps, 0
    assert steps == 80  # 8 s of 0.1 s steps
    for t in range(steps):
        before = list(env.agents)
        observations, rewards, terminations, truncations, infos = env.step(
            {a: (4, np.zeros(2, np.float32)) for a in env.agents})  # keep
        twin = env.twin
        slots = np.flatnonzero(np.asarray(twin.state.agents))
        assert set(rewards) == set(terminations) == set(truncations) == set(infos)
        on_road = set(traci.vehicle.getIDList())
        mean_v = np.mean([traci.vehicle.getSpeed(v) for v in on_road]) if on_road else 0.0
        for a in before:
            if a not in on_road:
                continue
            v = traci.vehicle.getSpeed(a)
            expected = -abs(mean_v - v_max) / v_max - abs(v - v_max) / v_max
            assert infos[a]["efficiency"] == pytest.approx(expected, abs=1e-4)
            assert infos[a]["lane_change"] == 0.0  # keep: an agent makes no lane change
            assert rewards[a] == pytest.approx(sum(w * np.tanh(infos[a][k]) for k, w in weights.items()), abs=1e-5)
            checked += 1
        if t < steps - 1:
            assert sorted(env.agents) == sorted(twin.vehicle_ids[i] for i in slots)
            for a in env.agents:
                assert observations[a].dtype == np.float32 and observations[a].shape == (42,)
                assert observations[a][8] * v_max == pytest.approx(traci.vehicle.getSpeed(a), abs=1e-4)
                lane = twin.scenario.lane_map[traci.vehicle.getLaneID(a)][0]
                assert observations[a][10] * (lanes - 1) == pytest.approx(lane, abs=1e-6)
    assert env.agents == [] and any(truncations.values())
    assert all(truncations[a] for a in truncations if not terminations[a])
    assert len(env.possible_agents) > 5 and checked > 100


def test_an_out_of_range_action_kind_is_refused(env):
    env.reset(seed=3)
    for _ in range(40):
        if env.agents:
            break
        env.step({})
    agent = env.agents[0]
    with pytest.raises(ValueError, match=f"the action kind of agent '{agent}' must be an integer in 0..4"):
        env.step({agent: (-1, np.zeros(2, np.float32))})
    with pytest.raises(ValueError, match="0..4"):
        env.step({agent: (5, np.zeros(2, np.float32))})


def test_missing_pettingzoo_names_the_extra():
    code = ("import sys; sys.modules['pettingzoo'] = None\n"
            "from zmerge_jax.config import load_config\n"
            "from sumo_validate.pettingzoo_env import parallel_env\n"
            "parallel_env(load_config('configs/default.yaml'))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "pip install -e '.[pettingzoo]'" in done.stderr
