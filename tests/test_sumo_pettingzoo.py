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
    env.reset(seed=2)
    total_reward, steps = 0.0, env.twin.num_steps
    assert steps == 80  # 8 s of 0.1 s steps
    for t in range(steps):
        observations, rewards, terminations, truncations, infos = env.step(
            {a: (4, np.zeros(2, np.float32)) for a in env.agents})  # keep
        twin = env.twin
        slots = np.flatnonzero(np.asarray(twin.state.agents))
        assert set(rewards) == set(terminations) == set(truncations) == set(infos)
        total_reward += sum(rewards.values())
        if t < steps - 1:
            assert sorted(env.agents) == sorted(twin.vehicle_ids[i] for i in slots)
            obs = np.asarray(twin.env.observe(twin.params, twin.state.sim, twin.state.channel))
            for a in env.agents:
                assert observations[a].dtype == np.float32
                np.testing.assert_allclose(observations[a], obs[twin.vehicle_ids.index(a)], atol=1e-6)
    assert env.agents == [] and any(truncations.values())
    assert all(truncations[a] for a in truncations if not terminations[a])
    assert len(env.possible_agents) > 5 and total_reward < 0.0  # the paper's reward terms are penalties


def test_missing_pettingzoo_names_the_extra():
    code = ("import sys; sys.modules['pettingzoo'] = None\n"
            "from zmerge_jax.config import load_config\n"
            "from sumo_validate.pettingzoo_env import parallel_env\n"
            "parallel_env(load_config('configs/default.yaml'))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "pip install -e '.[pettingzoo]'" in done.stderr
