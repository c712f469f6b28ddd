"""The optional safety shield (agent.shield): lane changes and accelerations collision-free under emergency braking."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import DEFAULT_CONFIG
from tests.test_env import EPISODE, N, act, counts
from zmerge_jax.config import load_config
from zmerge_jax.env import MergeEnv
from zmerge_jax.methods import ACCELERATE, KEEP, LEFT

B_E, DT = 9.0, 0.1  # driver.emergency_decel, sim.step_length (configs/default.yaml)


class Shielded:
    def __init__(self, shield: bool):
        cfg = load_config(DEFAULT_CONFIG, [f"traffic.max_vehicles={N}", f"env.episode_steps={EPISODE}",
                                           f"agent.shield={str(shield).lower()}"])
        self.env, params = MergeEnv.from_config(cfg)
        self.params = params.replace(traffic=params.traffic.replace(mainline_flow=jnp.float32(0), ramp_flow=jnp.float32(0)))
        self.step = jax.jit(self.env.step)

    def run(self, x, v, lane, is_av, action):
        sim_state = self.env.sim.state_from_arrays(self.params, x, v, lane, is_av=is_av)
        state = self.env.state_from_sim(self.params, sim_state)[1]
        return self.step(jax.random.PRNGKey(0), state, action, self.params)


@pytest.fixture(scope="module")
def shielded():
    return Shielded(True), Shielded(False)


def test_cut_in_before_a_fast_follower_is_unsafe_only_with_the_shield(shielded):
    on, off = shielded
    # AV front at 150 (back 145) at 20 m/s; lane-2 HV front at 140 at 30 m/s: gap 5 m, while braking at 9 m/s^2
    # the follower needs 30 * 0.1 + (30^2 - 20^2) / 18 = 30.8 m.
    case = ([150.0, 140.0], [20.0, 30.0], [1, 2], [True, False], act({0: (LEFT,)}))
    _, new, _, _, info = on.run(*case)
    assert counts(info)["unsafe"] == 1 and int(info["checked_kind"][0]) == KEEP and int(new.sim.vehicles.lane[0]) == 1
    _, new, _, _, info = off.run(*case)
    assert counts(info)["unsafe"] == 0 and int(new.sim.vehicles.lane[0]) == 2


def test_tight_merge_that_emergency_braking_makes_safe_goes_through(shielded):
    on, _ = shielded
    # Follower at the same speed 15 m behind the AV's back: it needs only 20 * 0.1 = 2 m; the leader 8 m ahead of
    # the AV front at 20 m/s needs 2 m too.
    _, new, _, _, info = on.run([150.0, 130.0, 163.0], [20.0, 20.0, 20.0], [1, 2, 2], [True, False, False],
                                act({0: (LEFT,)}))
    assert counts(info)["unsafe"] == 0 and int(new.sim.vehicles.lane[0]) == 2


def test_accelerate_is_capped_at_the_emergency_safe_speed(shielded):
    on, off = shielded
    # A standing car 5 m ahead (bumper gap): accelerate(+2.6) would reach 20.26 m/s.
    case = ([150.0, 160.0], [20.0, 0.0], [1, 1], [True, False], act({0: (ACCELERATE, 2.6)}))
    v_safe = -B_E * DT + np.sqrt((B_E * DT) ** 2 + 2 * B_E * 5.0)
    _, new, _, _, _ = on.run(*case)
    assert float(new.sim.vehicles.v[0]) == pytest.approx(v_safe, abs=1e-4)
    _, new, _, _, _ = off.run(*case)
    assert float(new.sim.vehicles.v[0]) == pytest.approx(20.26, abs=1e-4)
    # Far from any leader the shield leaves accelerate alone.
    _, new, _, _, _ = on.run([150.0], [20.0], [1], [True], act({0: (ACCELERATE, 2.0)}))
    assert float(new.sim.vehicles.v[0]) == pytest.approx(20.2, abs=1e-4)


def test_accelerate_on_the_acceleration_lane_stops_before_the_dead_end(shielded):
    on, _ = shielded
    # 10 m before the dead end at 300.
    _, new, _, _, _ = on.run([290.0], [20.0], [0], [True], act({0: (ACCELERATE, 2.6)}))
    assert float(new.sim.vehicles.v[0]) == pytest.approx(-B_E * DT + np.sqrt((B_E * DT) ** 2 + 2 * B_E * 10.0), abs=1e-4)
