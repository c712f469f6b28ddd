"""MergeEnv on hand-built states: the action profiler, what each action does, per-agent done and slot reuse,
auto-reset, the method masks, and JAX-ness (trace once, vmap equals unbatched, long rollouts stay finite).

Road (configs/default.yaml): ramp (lane 0) from x = 100, merging point 200, dead end 300, exit 320;
lanes 1 (right) and 2 (left) are the mainline. Vehicle length 5 m, min_gap 2.5 m, dt 0.1 s, speed limit 32.
Every env here has 32 slots and 50-step episodes, so that JAX compiles little.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import DEFAULT_CONFIG
from zmerge_jax.actions import HybridAction, decode, profile
from zmerge_jax.agents.reference import keep_policy, random_policy
from zmerge_jax.config import load_config
from zmerge_jax.env import MergeEnv
from zmerge_jax.methods import ACCELERATE, GAP, KEEP, LEFT, RIGHT
from zmerge_jax.rollout import scan_env_steps
from zmerge_jax.v2x import OBS_DIM, RSU_SLICE, V2XChannel, rsu_numbers

N = 32
# one worker runs the module, so that each method's environment (the ``envs`` fixture) compiles once (make test: -n 2)
pytestmark = pytest.mark.xdist_group("env_bundles")
EPISODE = 50
KEY = jax.random.PRNGKey(0)
DT, V0 = 0.1, 32.0            # step length, desired speed (speed limit)
A, B, TAU, DELTA = 2.6, 4.5, 1.0, 4.0   # IDM


# --------------------------------------------------------------------------------------------------
# Fixtures and helpers: one compiled reset/step per method, built on demand and kept for the module.
# --------------------------------------------------------------------------------------------------
class Bundle:
    def __init__(self, method: str):
        cfg = load_config(DEFAULT_CONFIG, [f"traffic.max_vehicles={N}", f"env.episode_steps={EPISODE}",
                                           f"env.method={method}"])
        self.env, self.params = MergeEnv.from_config(cfg)
        self.quiet = self.params.replace(traffic=self.params.traffic.replace(
            mainline_flow=jnp.float32(0), ramp_flow=jnp.float32(0)))
        self.reset = jax.jit(self.env.reset)
        self.step = jax.jit(self.env.step)

    def build(self, x, v, lane, is_av, params=None, **kw):
        """EnvState with the given vehicles in slots 0..K-1 (agents from the method's mask)."""
        params = self.quiet if params is None else params
        sim_state = self.env.sim.state_from_arrays(params, x, v, lane, is_av=is_av, **kw)
        return self.env.state_from_sim(params, sim_state)[1]

    def run(self, state, action, params=None, key=1):
        params = self.quiet if params is None else params
        return self.step(jax.random.PRNGKey(key), state, action, params)


@pytest.fixture(scope="module")
def envs():
    cache = {}

    def get(method: str) -> Bundle:
        if method not in cache:
            cache[method] = Bundle(method)
        return cache[method]
    return get


@pytest.fixture(scope="module")
def zm(envs):
    return envs("zmerge")


def act(per_slot: dict | None = None, n: int = N) -> HybridAction:
    """Everyone keeps, except ``{slot: (kind, accel, gap)}`` (accel/gap optional)."""
    kind = np.full(n, KEEP, np.int32)
    accel = np.zeros(n, np.float32)
    gap = np.full(n, 5.0, np.float32)
    for slot, a in (per_slot or {}).items():
        kind[slot] = a[0]
        if len(a) > 1:
            accel[slot] = a[1]
        if len(a) > 2:
            gap[slot] = a[2]
    return HybridAction(jnp.asarray(kind), jnp.asarray(accel), jnp.asarray(gap))


def counts(info):
    return {k: int(v) for k, v in info["invalid_actions"].items()}


def no_invalid():
    return dict(not_allowed=0, no_lane=0, onto_accel_lane=0, occupied=0, unsafe=0)


def idm_free(v):
    """IDM next speed on a free road (SUMO freeSpeed: no leader, no minGap)."""
    return v + A * (1.0 - (v / V0) ** DELTA) * DT


def idm_follow(v, gap, v_lead, s0):
    """IDM next speed behind a leader at bumper gap ``gap`` (not floored: callers stay in range)."""
    s_star = s0 + max(0.0, v * TAU + v * (v - v_lead) / (2.0 * np.sqrt(A * B)))
    return v + A * (1.0 - (v / V0) ** DELTA - (s_star / gap) ** 2) * DT


# --------------------------------------------------------------------------------------------------
# 1. The profiler: invalid actions become KEEP and are counted by reason.
# --------------------------------------------------------------------------------------------------
PROFILER_CASES = {
    # name: (x, v, lane, is_av, action of slot 0, reason)
    "left_from_lane_2": ([150.0], [20.0], [2], [True], LEFT, "no_lane"),
    "left_from_ramp_before_mp": ([150.0], [20.0], [0], [True], LEFT, "no_lane"),
    "right_from_lane_0": ([250.0], [20.0], [0], [True], RIGHT, "no_lane"),
    "right_onto_accel_lane": ([250.0], [20.0], [1], [True], RIGHT, "onto_accel_lane"),
    # A lane-2 car overlapping the spot: ahead (its back at 147 < 150), behind (its front 147 > 145), level.
    "left_occupied_ahead": ([150.0, 152.0], [20.0, 20.0], [1, 2], [True, False], LEFT, "occupied"),
    "left_occupied_behind": ([150.0, 147.0], [20.0, 20.0], [1, 2], [True, False], LEFT, "occupied"),
    "left_occupied_level": ([150.0, 150.0], [20.0, 20.0], [1, 2], [True, False], LEFT, "occupied"),
    "right_occupied": ([150.0, 153.0], [20.0, 20.0], [2, 1], [True, False], RIGHT, "occupied"),
    "left_from_accel_lane_occupied": ([250.0, 251.0], [20.0, 20.0], [0, 1], [True, False], LEFT, "occupied"),
}


@pytest.mark.parametrize("case", list(PROFILER_CASES))
def test_profiler_replaces_invalid_action_by_keep(zm, case):
    x, v, lane, is_av, kind, reason = PROFILER_CASES[case]
    state = zm.build(x, v, lane, is_av)
    assert bool(state.agents[0])
    _, new, _, done, info = zm.run(state, act({0: (kind,)}))
    expected = no_invalid()
    expected[reason] = 1
    assert counts(info) == expected
    assert int(info["checked_kind"][0]) == KEEP
    assert int(info["events"].lane_change[0]) == 0
    assert int(new.sim.vehicles.lane[0]) == lane[0]            # kept its lane
    assert float(new.sim.vehicles.x[0]) == pytest.approx(x[0] + DT * float(new.sim.vehicles.v[0]), abs=1e-4)
    assert bool(new.sim.vehicles.active[0])
    assert not bool(done[0])
    # Non-agents read -1.
    assert (np.asarray(info["checked_kind"])[1:] == -1).all()


def test_profiler_counts_several_reasons_in_one_step_and_valid_left_is_carried_out(zm):
    # 0: left from lane 2; 1: left on the ramp at 150; 2: right from lane 0; 3: lane-1 right onto the
    # acceleration lane; 4: left into lane 2 where HV 6 overlaps; 5: valid left (lane 2 free around 60).
    x = [30.0, 150.0, 120.0, 250.0, 150.0, 60.0, 152.0]
    lane = [2, 0, 0, 1, 1, 1, 2]
    is_av = [True] * 6 + [False]
    state = zm.build(x, [20.0] * 7, lane, is_av)
    action = act({0: (LEFT,), 1: (LEFT,), 2: (RIGHT,), 3: (RIGHT,), 4: (LEFT,), 5: (LEFT,)})
    _, new, reward, done, info = zm.run(state, action)
    assert counts(info) == dict(not_allowed=0, no_lane=3, onto_accel_lane=1, occupied=1, unsafe=0)
    np.testing.assert_array_equal(np.asarray(info["checked_kind"])[:7], [KEEP] * 5 + [LEFT, -1])
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.lane)[:7], [2, 0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(np.asarray(info["events"].lane_change)[:7], [0, 0, 0, 0, 0, 1, 0])
    assert int(new.sim.vehicles.lane_changes[5]) == 1
    assert not bool(np.asarray(done).any())
    # The lane change term of the reward acts on the changer only.
    np.testing.assert_array_equal(np.asarray(info["reward_terms"]["lane_change"])[:7], [0, 0, 0, 0, 0, -1, 0])


def test_valid_left_beside_a_car_just_ahead_is_carried_out(zm):
    # The lane-2 car's back is at 150.5, just ahead of the AV front (150): not occupied, so the change
    # goes through without a safety check (laneChangeMode 0).
    state = zm.build([150.0, 155.5], [20.0, 20.0], [1, 2], [True, False])
    _, new, _, done, info = zm.run(state, act({0: (LEFT,)}))
    assert counts(info) == no_invalid()
    assert int(info["checked_kind"][0]) == LEFT
    assert int(new.sim.vehicles.lane[0]) == 2
    assert not bool(done[0])


def test_left_beside_a_touching_follower_is_valid_and_gets_the_lateral_penalty(zm):
    # The lane-2 car's front is exactly at the AV's back (145): touching, not overlapping, so the change is
    # valid; after it the follower gap is 0 m, floored at lateral_min 0.5: safety = -12 / 0.5 = -24.
    state = zm.build([150.0, 145.0], [20.0, 20.0], [1, 2], [True, False])
    _, new, reward, done, info = zm.run(state, act({0: (LEFT,)}))
    assert counts(info) == no_invalid()
    assert int(new.sim.vehicles.lane[0]) == 2 and not bool(done[0])
    assert float(info["reward_terms"]["safety"][0]) == pytest.approx(-24.0)
    assert float(info["reward_terms"]["lane_change"][0]) == -1.0
    assert np.isfinite(float(reward[0]))


def test_right_from_mainline_where_no_acceleration_lane_is_beside_is_no_lane(zm):
    """actions.py docstring: "no lane on that side at the vehicle's position (including the ramp before the
    merging point)" is no_lane; onto_accel_lane is "a mainline vehicle would move onto the acceleration lane"
    (lane 0 over [merge_start, accel_lane_end] = [200, 300], road.py). A lane-1 AV choosing right at
    x = 50 (no lane 0 at all), 150 and 199 (the ramp, not joined before the merging point) or 310 (past the
    dead end) has no lane on its right, so the reason should be no_lane. Only at 200 and 250 is it
    onto_accel_lane. In both cases the action becomes KEEP."""
    reasons = {}
    for x in (50.0, 150.0, 199.0, 200.0, 250.0, 310.0):
        _, new, _, _, info = zm.run(zm.build([x], [20.0], [1], [True]), act({0: (RIGHT,)}))
        assert int(info["checked_kind"][0]) == KEEP and int(new.sim.vehicles.lane[0]) == 1
        reasons[x] = [k for k, n in counts(info).items() if n == 1]
    assert reasons == {50.0: ["no_lane"], 150.0: ["no_lane"], 199.0: ["no_lane"], 200.0: ["onto_accel_lane"],
                       250.0: ["onto_accel_lane"], 310.0: ["no_lane"]}


def test_right_change_from_lane_2_to_lane_1_is_valid(zm):
    state = zm.build([150.0], [20.0], [2], [True])
    _, new, _, _, info = zm.run(state, act({0: (RIGHT,)}))
    assert counts(info) == no_invalid()
    assert int(new.sim.vehicles.lane[0]) == 1
    assert int(info["events"].lane_change[0]) == -1


def test_left_from_accel_lane_merges(zm):
    state = zm.build([250.0], [20.0], [0], [True])
    _, new, _, _, info = zm.run(state, act({0: (LEFT,)}))
    assert counts(info) == no_invalid()
    assert int(new.sim.vehicles.lane[0]) == 1
    assert bool(info["events"].merged[0])


def test_not_allowed_under_baseline1(envs):
    b1 = envs("baseline1")
    state = b1.build([50.0, 30.0], [20.0, 20.0], [1, 2], [True, True])   # lane-2 AV behind: no left leader
    _, new, _, _, info = b1.run(state, act({0: (ACCELERATE, 2.0), 1: (GAP, 0.0, 15.0)}))
    assert counts(info) == dict(not_allowed=2, no_lane=0, onto_accel_lane=0, occupied=0, unsafe=0)
    np.testing.assert_array_equal(np.asarray(info["checked_kind"])[:2], [KEEP, KEEP])
    # Both drive by IDM and keep the default minGap.
    np.testing.assert_allclose(np.asarray(new.sim.vehicles.v)[:2], [idm_free(20.0)] * 2, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.min_gap)[:2], [2.5, 2.5])
    # Left is allowed under baseline1 (lane 2 -> 3 is no_lane, not not_allowed).
    _, new, _, _, info = b1.run(state, act({0: (LEFT,), 1: (LEFT,)}))
    assert counts(info) == dict(not_allowed=0, no_lane=1, onto_accel_lane=0, occupied=0, unsafe=0)
    assert int(new.sim.vehicles.lane[0]) == 2


def test_out_of_range_kind_is_refused(zm):
    """A kind outside 0..4 raises where it enters with concrete arrays; under jit it is refused as not_allowed
    (keep), never clipped to a neighbouring kind (-1 used to become LEFT)."""
    state = zm.build([250.0], [20.0], [0], [True])  # a ramp AV beside a free mainline: LEFT would merge
    for bad in (-1, 5, 7):
        with pytest.raises(ValueError, match=r"action.kind must be an integer in 0..4 .*got \[%d\] at flat index \[0\]"
                           % bad):
            zm.env.act(zm.quiet, state, act({0: (bad,)}))
    with pytest.raises(ValueError, match="0..4"):
        zm.env.act(zm.quiet, state, act()._replace(kind=jnp.full((N,), 2.5)))
    zm.env.act(zm.quiet, state, act({5: (-1,)}))  # a slot that is not an agent: ignored
    _, new, _, _, info = zm.run(state, act({0: (-1,)}))  # jitted step: refused, not clipped
    assert counts(info) == dict(no_invalid(), not_allowed=1)
    assert int(info["checked_kind"][0]) == KEEP and int(new.sim.vehicles.lane[0]) == 0


# --------------------------------------------------------------------------------------------------
# 2. Valid actions do what they say.
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("accel,expected", [(2.0, 20.2), (-4.5, 19.55), (10.0, 20.26), (-30.0, 19.55), (0.0, 20.0)])
def test_accelerate_sets_next_speed_exactly(zm, accel, expected):
    state = zm.build([50.0], [20.0], [1], [True])
    _, new, _, _, info = zm.run(state, act({0: (ACCELERATE, accel)}))
    assert int(info["checked_kind"][0]) == ACCELERATE
    veh = new.sim.vehicles
    # Exactly the float32 value of clip(v + a dt) (speedMode 32: applied as is).
    a = np.clip(np.float32(accel), np.float32(-4.5), np.float32(2.6))
    v_exp = np.float32(20.0) + a * np.float32(DT)
    assert float(veh.v[0]) == float(v_exp)
    assert float(veh.v[0]) == pytest.approx(expected, abs=1e-5)
    assert float(veh.x[0]) == pytest.approx(50.0 + float(v_exp) * DT, abs=1e-4)
    assert float(veh.accel[0]) == pytest.approx(float(a), abs=1e-3)


def test_accelerate_is_clipped_to_the_speed_limit_and_zero(zm):
    state = zm.build([50.0, 150.0], [31.9, 0.2], [1, 2], [True, True])
    _, new, _, _, _ = zm.run(state, act({0: (ACCELERATE, 2.6), 1: (ACCELERATE, -4.5)}))
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.v)[:2], [32.0, 0.0])


def test_jerk_limit_caps_the_rise_and_eases_into_the_speed_limit(zm):
    # agent.jerk_limit J: accelerate(a) <= min(max(a_prev, 0) + J dt, sqrt(2 J (limit - v))); braking passes.
    # Slots: 0 from rest asks +2.6; 1 already at +1.0 asks +2.6; 2 just below the limit; 3 coming out of braking;
    # 4 brakes hard from +2.0 (never limited).
    j = 2.0
    state = zm.build([20.0, 60.0, 100.0, 140.0, 180.0], [20.0, 20.0, 31.9, 20.0, 20.0], [1, 2, 1, 2, 1], [True] * 5,
                     accel=[0.0, 1.0, 2.0, -3.0, 2.0])
    veh = state.sim.vehicles
    action = act({0: (ACCELERATE, 2.6), 1: (ACCELERATE, 2.6), 2: (ACCELERATE, 2.6), 3: (ACCELERATE, 2.6),
                  4: (ACCELERATE, -4.5)})
    kind = jnp.where(state.agents, action.kind, -1)
    expected_a = [j * DT, 1.0 + j * DT, np.sqrt(2 * j * 0.1), j * DT, -4.5]
    for limits, a_exp in ((zm.env.limits._replace(jerk_limit=j), expected_a), (zm.env.limits, [2.6] * 4 + [-4.5])):
        control, _ = decode(zm.quiet, veh, kind, action, state.agents, zm.env.spec, limits)
        v_exp = np.minimum(np.asarray(veh.v)[:5] + np.float32(a_exp) * DT, V0)
        np.testing.assert_allclose(np.asarray(control.speed)[:5], v_exp, atol=1e-5)
    assert zm.env.limits.jerk_limit == 0.0  # off by default


def test_jerk_limit_is_read_from_the_config():
    cfg = load_config(DEFAULT_CONFIG, [f"traffic.max_vehicles={N}", "agent.jerk_limit=1.5"])
    assert MergeEnv.from_config(cfg)[0].limits.jerk_limit == 1.5
    with pytest.raises(Exception, match="jerk_limit"):
        load_config(DEFAULT_CONFIG, ["agent.jerk_limit=-1"])


def test_accelerate_overrides_idm_behind_a_slow_leader(zm):
    # IDM would brake hard 10 m behind a standing car; the agent's speed is applied anyway.
    state = zm.build([100.0, 115.0], [20.0, 0.0], [1, 1], [True, False])
    _, new, _, _, _ = zm.run(state, act({0: (ACCELERATE, 1.0)}))
    assert float(new.sim.vehicles.v[0]) == pytest.approx(20.1, abs=1e-5)


def test_gap_sets_min_gap_and_it_stays(zm):
    state = zm.build([50.0, 150.0, 250.0], [20.0] * 3, [1, 1, 2], [True, True, False])
    _, s1, _, _, info = zm.run(state, act({0: (GAP, 0.0, 15.0), 1: (GAP, 0.0, 40.0)}))
    np.testing.assert_array_equal(np.asarray(info["checked_kind"])[:3], [GAP, GAP, -1])
    np.testing.assert_array_equal(np.asarray(s1.sim.vehicles.min_gap)[:3], [15.0, 20.0, 2.5])
    s = s1
    for k in range(3):
        _, s, _, _, _ = zm.run(s, act(), key=10 + k)
    np.testing.assert_array_equal(np.asarray(s.sim.vehicles.min_gap)[:3], [15.0, 20.0, 2.5])
    # Below the range clips to gap_min.
    _, s, _, _, _ = zm.run(s, act({0: (GAP, 0.0, 1.0)}))
    assert float(s.sim.vehicles.min_gap[0]) == 5.0


def test_gap_drives_idm_with_the_new_min_gap_in_the_same_step(zm):
    # Leader 25 m ahead (bumper gap 20 m), both at 20 m/s: IDM with s0 = 15 brakes harder than with 2.5.
    state = zm.build([100.0, 125.0], [20.0, 20.0], [1, 1], [True, False])
    _, s_gap, _, _, _ = zm.run(state, act({0: (GAP, 0.0, 15.0)}))
    _, s_keep, _, _, _ = zm.run(state, act())
    assert float(s_gap.sim.vehicles.v[0]) == pytest.approx(idm_follow(20.0, 20.0, 20.0, 15.0), abs=1e-4)
    assert float(s_keep.sim.vehicles.v[0]) == pytest.approx(idm_follow(20.0, 20.0, 20.0, 2.5), abs=1e-4)
    assert float(s_gap.sim.vehicles.v[0]) < float(s_keep.sim.vehicles.v[0]) < 20.0


def test_keep_drives_a_free_av_like_idm(zm):
    state = zm.build([50.0], [20.0], [1], [True])
    _, new, _, _, info = zm.run(state, act())
    assert int(info["checked_kind"][0]) == KEEP
    v = float(new.sim.vehicles.v[0])
    assert v > 20.0
    assert v == pytest.approx(idm_free(20.0), abs=1e-5)   # 20.2203


def test_zmerge_keep_makes_no_lane_change_of_its_own(zm):
    # A ramp AV on the acceleration lane with a free lane 1: the HV model would merge, the agent keeps.
    state = zm.build([250.0, 230.0], [20.0, 20.0], [0, 0], [True, False])
    _, new, _, _, _ = zm.run(state, act())
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.lane)[:2], [0, 1])


# --------------------------------------------------------------------------------------------------
# 3. Per-agent done and slot reuse.
# --------------------------------------------------------------------------------------------------
def test_exit_gives_done_and_frees_the_slot(zm):
    state = zm.build([318.0, 100.0], [30.0, 30.0], [1, 1], [True, True])
    _, new, reward, done, info = zm.run(state, act())
    np.testing.assert_array_equal(np.asarray(done)[:2], [True, False])
    assert bool(info["events"].exited[0]) and not bool(info["events"].collided[0])
    assert np.isfinite(np.asarray(reward)).all() and float(reward[0]) != 0.0
    assert float(info["reward_terms"]["safety"][0]) == 0.0
    assert not bool(new.sim.vehicles.active[0]) and not bool(new.agents[0])
    assert bool(new.agents[1])
    assert int(new.sim.counters.exited) == 1
    # Afterwards the slot is no agent: no reward, no done.
    _, new2, reward2, done2, info2 = zm.run(new, act(), key=2)
    assert not bool(info2["agents"][0]) and not bool(done2[0]) and float(reward2[0]) == 0.0


def test_rear_end_collision_gives_done_and_safety_minus_one(zm):
    # Rear AV at 30 m/s 2 m behind a standing AV: even braking at emergency decel it overlaps.
    state = zm.build([100.0, 107.0, 250.0], [30.0, 0.0, 20.0], [1, 1, 2], [True, True, True])
    _, new, reward, done, info = zm.run(state, act())
    np.testing.assert_array_equal(np.asarray(done)[:3], [True, True, False])
    np.testing.assert_array_equal(np.asarray(info["events"].collided)[:3], [True, True, False])
    np.testing.assert_array_equal(np.asarray(info["reward_terms"]["safety"])[:3], [-1.0, -1.0, 0.0])
    assert np.isfinite(np.asarray(reward)).all()
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.active)[:3], [False, False, True])
    np.testing.assert_array_equal(np.asarray(new.agents)[:3], [False, False, True])
    assert int(new.sim.counters.collided) == 2 and int(new.sim.counters.av_collided) == 2
    # reward.collision_penalty is charged to both colliders in this step, unsquashed, and to no one else.
    priced = zm.quiet.replace(reward=zm.quiet.reward.replace(collision_penalty=jnp.float32(30.0)))
    _, _, reward_priced, _, _ = zm.run(state, act(), params=priced)
    np.testing.assert_allclose((np.asarray(reward_priced) - np.asarray(reward))[:3], [-30.0, -30.0, 0.0], atol=1e-5)


def test_unsafe_agent_lane_change_collides_after_movement(zm):
    # The lane-2 car stands with its back 0.2 m ahead of the AV: not occupied at decision time, so the left
    # change is valid; it runs after movement without safety checks and the two overlap (laneChangeMode 0).
    state = zm.build([150.0, 155.2], [20.0, 0.0], [1, 2], [True, False])
    _, new, reward, done, info = zm.run(state, act({0: (LEFT,)}))
    assert counts(info) == no_invalid()
    assert int(info["checked_kind"][0]) == LEFT
    np.testing.assert_array_equal(np.asarray(info["events"].collided)[:2], [True, True])
    assert bool(done[0]) and not bool(done[1])                # the HV is no agent
    assert float(info["reward_terms"]["safety"][0]) == -1.0
    assert np.isfinite(np.asarray(reward)).all()
    assert not bool(new.sim.vehicles.active[:2].any())


def test_two_avs_changing_into_one_spot_collide(zm):
    # Both see an empty lane 1 at x = 250 (valid), both change after movement without checks: they overlap.
    state = zm.build([250.0, 250.0], [20.0, 20.0], [0, 2], [True, True])
    _, new, reward, done, info = zm.run(state, act({0: (LEFT,), 1: (RIGHT,)}))
    assert counts(info) == no_invalid()
    np.testing.assert_array_equal(np.asarray(info["checked_kind"])[:2], [LEFT, RIGHT])
    np.testing.assert_array_equal(np.asarray(info["events"].lane_change)[:2], [1, -1])
    np.testing.assert_array_equal(np.asarray(done)[:2], [True, True])
    np.testing.assert_array_equal(np.asarray(info["reward_terms"]["safety"])[:2], [-1.0, -1.0])
    np.testing.assert_array_equal(np.asarray(info["reward_terms"]["lane_change"])[:2], [-1.0, -1.0])
    assert np.isfinite(np.asarray(reward)).all()
    assert not bool(new.sim.vehicles.active[:2].any()) and not bool(new.agents.any())


def test_accelerating_past_the_dead_end_is_a_collision(zm):
    state = zm.build([299.0], [30.0], [0], [True])
    _, new, _, done, info = zm.run(state, act({0: (ACCELERATE, 0.0)}))
    assert float(info["sim_state"].vehicles.x[0]) == pytest.approx(302.0)
    assert bool(done[0]) and bool(info["events"].collided[0]) and not bool(info["events"].exited[0])
    assert float(info["reward_terms"]["safety"][0]) == -1.0
    assert not bool(new.sim.vehicles.active[0])


def test_freed_slot_is_not_reused_in_the_same_step_and_gets_a_new_id_later(zm):
    # ~28 arrivals per lane and step: every lane inserts whenever its entry is clear.
    heavy = zm.quiet.replace(traffic=zm.quiet.traffic.replace(mainline_flow=jnp.float32(1e6),
                                                              ramp_flow=jnp.float32(1e6)))
    state = zm.build([318.0], [30.0], [1], [True], params=heavy)
    old_id = int(state.sim.vehicles.vehicle_id[0])
    _, state, _, done, info = zm.run(state, act(), params=heavy)
    ev = info["events"]
    assert bool(done[0]) and bool(ev.exited[0])
    assert not bool(ev.inserted[0])                           # freed this step, not reused
    np.testing.assert_array_equal(np.asarray(ev.inserted)[:5], [False, True, True, True, False])
    assert not bool((np.asarray(done) & np.asarray(ev.inserted)).any())
    assert not bool(state.sim.vehicles.active[0])
    reused_at = None
    for k in range(10):
        _, state, _, done, info = zm.run(state, act(), params=heavy, key=100 + k)
        assert not bool((np.asarray(done) & np.asarray(info["events"].inserted)).any())
        if bool(info["events"].inserted[0]):
            reused_at = k
            break
    assert reused_at is not None, "slot 0 was never reused under heavy arrivals"
    new_id = int(state.sim.vehicles.vehicle_id[0])
    assert new_id != old_id
    assert int(info["vehicle_id"][0]) == old_id               # ids in info are those before the step
    _, state, _, _, info = zm.run(state, act(), params=heavy, key=200)
    assert int(info["vehicle_id"][0]) == new_id
    ids = np.asarray(state.sim.vehicles.vehicle_id)[np.asarray(state.sim.vehicles.active)]
    assert len(set(ids.tolist())) == len(ids)


# --------------------------------------------------------------------------------------------------
# 4. Auto-reset after env.episode_steps.
# --------------------------------------------------------------------------------------------------
def test_auto_reset_after_episode_steps(zm):
    env = zm.env
    heavy = zm.params.replace(traffic=zm.params.traffic.replace(
        mainline_flow=jnp.float32(1e5), ramp_flow=jnp.float32(1e5), penetration_rate=jnp.float32(1.0)))
    policy = keep_policy(env)
    obs, state = zm.reset(KEY, heavy)
    keys = jax.random.split(jax.random.PRNGKey(7), EPISODE)
    for t in range(1, EPISODE):
        obs, state, _, _, info = zm.step(keys[t - 1], state, policy(None, obs, state, heavy), heavy)
        assert not bool(info["truncated"])
        assert int(state.episode_step) == t
        np.testing.assert_array_equal(np.asarray(info["final_obs"]), np.asarray(obs))
    assert int(state.sim.vehicles.active.sum()) > 10 and bool(state.agents.any())
    pre = state
    action = policy(None, obs, pre, heavy)
    obs, state, reward, done, info = zm.step(keys[-1], pre, action, heavy)
    assert bool(info["truncated"])
    # The returned state is a fresh episode: empty road, step 0.
    assert int(state.episode_step) == 0 and int(state.sim.step) == 0
    assert not bool(state.sim.vehicles.active.any()) and not bool(state.agents.any())
    assert int(state.sim.counters.inserted) == 0 and int(state.sim.backlog.sum()) == 0
    np.testing.assert_array_equal(np.asarray(obs), 0.0)
    # info["final_obs"] is the observation of the pre-reset state.
    final_obs = np.asarray(info["final_obs"])
    sim_after = info["sim_state"]
    live_avs = np.asarray(sim_after.vehicles.active & sim_after.vehicles.is_av)
    assert live_avs.sum() > 0
    assert (np.abs(final_obs[live_avs]).sum(axis=1) > 0).all()
    np.testing.assert_array_equal(final_obs[~np.asarray(sim_after.vehicles.active)], 0.0)
    # Same as the step would give without truncation (episode counter rewound, same key) ...
    obs_nt, state_nt, reward_nt, done_nt, info_nt = zm.step(keys[-1], pre.replace(episode_step=jnp.int32(0)),
                                                             action, heavy)
    assert not bool(info_nt["truncated"]) and int(state_nt.episode_step) == 1
    np.testing.assert_array_equal(final_obs, np.asarray(obs_nt))
    np.testing.assert_array_equal(np.asarray(reward), np.asarray(reward_nt))
    np.testing.assert_array_equal(np.asarray(done), np.asarray(done_nt))
    chex.assert_trees_all_equal(info["sim_state"], state_nt.sim)
    # ... and the observation of the simulator state after the step (no loss, no latency: every AV holds
    # the current RSU broadcast).
    channel = V2XChannel.init(rsu_numbers(heavy, sim_after.vehicles, env.sim.num_lanes), N, 0)
    np.testing.assert_allclose(final_obs, np.asarray(env.observe(heavy, sim_after, channel)), atol=1e-6)
    # The new episode runs on.
    obs, state, _, _, info = zm.step(jax.random.PRNGKey(99), state, policy(None, obs, state, heavy), heavy)
    assert not bool(info["truncated"]) and int(state.episode_step) == 1


# --------------------------------------------------------------------------------------------------
# 5. Methods as masks.
# --------------------------------------------------------------------------------------------------
def test_action_masks(envs, zm):
    state = zm.build([50.0, 150.0], [20.0, 20.0], [1, 1], [True, False])
    mask = np.asarray(zm.env.action_mask(state))
    assert mask.shape == (N, 5)
    np.testing.assert_array_equal(mask[0], [True] * 5)
    assert not mask[1:].any()
    b1 = envs("baseline1")
    mask = np.asarray(b1.env.action_mask(b1.build([50.0], [20.0], [1], [True])))
    np.testing.assert_array_equal(mask[0], [True, True, False, False, True])   # left, right, keep
    assert not mask[1:].any()


def test_baseline2_lane_changes_by_hv_model_only(envs):
    b2 = envs("baseline2")
    # 0: ramp AV on the acceleration lane (free lane 1): the HV model merges it whatever it chooses.
    # 1: lane-1 AV asking left: not allowed. 2: AV choosing gap (allowed).
    state = b2.build([250.0, 50.0, 150.0], [20.0] * 3, [0, 1, 2], [True] * 3)
    np.testing.assert_array_equal(np.asarray(b2.env.action_mask(state))[0], [False, False, False, True, True])
    action = act({0: (KEEP,), 1: (LEFT,), 2: (GAP, 0.0, 12.0)})
    _, new, _, _, info = b2.run(state, action)
    assert counts(info) == dict(not_allowed=1, no_lane=0, onto_accel_lane=0, occupied=0, unsafe=0)
    np.testing.assert_array_equal(np.asarray(info["checked_kind"])[:3], [KEEP, KEEP, GAP])
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.lane)[:3], [1, 1, 2])
    assert bool(info["events"].merged[0])
    assert float(new.sim.vehicles.min_gap[2]) == 12.0
    # The decoded control leaves lane changes to the HV model.
    env = b2.env
    kind, _ = profile(b2.quiet, env.sim.layout, state.sim.vehicles, state.sim.sorted_keys, action, state.agents,
                      env.spec)
    control, _ = decode(b2.quiet, state.sim.vehicles, kind, action, state.agents, env.spec, env.limits)
    assert not bool(np.asarray(control.lane_change_mask).any())
    assert not bool(np.asarray(control.speed_mask).any())
    # An agent's right request is not allowed either; the HV model keeps it where it is.
    _, new, _, _, info = b2.run(state, act({2: (RIGHT,)}))
    assert counts(info)["not_allowed"] == 1 and int(new.sim.vehicles.lane[2]) == 2


def test_baseline3_agents_only_in_merging_zone_without_rsu(envs, zm):
    b3 = envs("baseline3")
    x = [150.0, 199.9, 200.0, 250.0, 300.0, 300.1, 260.0]
    lane = [1, 1, 2, 0, 2, 1, 1]
    is_av = [True] * 6 + [False]
    state = b3.build(x, [20.0] * 7, lane, is_av)
    np.testing.assert_array_equal(np.asarray(state.agents)[:7], [False, False, True, True, True, False, False])
    np.testing.assert_array_equal(np.asarray(b3.env.action_mask(state))[3], [True, True, False, True, True])
    # 0 (no agent) asks left: ignored, drives as an HV; 3 (agent on the acceleration lane) merges by action.
    obs, new, reward, done, info = b3.run(state, act({0: (LEFT,), 3: (LEFT,), 2: (ACCELERATE, 2.0)}))
    assert counts(info) == dict(not_allowed=1, no_lane=0, onto_accel_lane=0, occupied=0, unsafe=0)
    np.testing.assert_array_equal(np.asarray(info["checked_kind"])[:4], [-1, -1, KEEP, LEFT])
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.lane)[[0, 3]], [1, 1])
    np.testing.assert_array_equal(np.asarray(reward)[[0, 1, 5, 6]], 0.0)
    # RSU numbers (entries 0-7) are hidden from everyone; the rest of the observation is there.
    obs = np.asarray(obs)
    np.testing.assert_array_equal(obs[:, RSU_SLICE], 0.0)
    active = np.asarray(new.sim.vehicles.active)
    assert (np.abs(obs[active, 8:]).sum(axis=1) > 0).all()
    # The same state under zmerge shows them (an empty merging zone reads speed 1).
    # (AV 2's accelerate was not allowed under baseline3: it kept, so it keeps here too.)
    obs_z, _, _, _, _ = zm.run(zm.build(x, [20.0] * 7, lane, is_av), act({3: (LEFT,)}))
    obs_z = np.asarray(obs_z)
    assert (np.abs(obs_z[active][:, RSU_SLICE]).sum(axis=1) > 0).all()
    np.testing.assert_allclose(obs[:, 8:], obs_z[:, 8:], atol=1e-6)


def test_hv_method_has_no_agents(envs):
    hv = envs("hv")
    state = hv.build([250.0, 50.0, 318.0], [20.0, 20.0, 30.0], [0, 1, 1], [True, True, True])
    assert not bool(state.agents.any())
    assert not bool(np.asarray(hv.env.action_mask(state)).any())
    obs, new, reward, done, info = hv.run(state, act({0: (LEFT,), 1: (ACCELERATE, 2.6), 2: (GAP, 0, 20.0)}))
    assert counts(info) == no_invalid()
    np.testing.assert_array_equal(np.asarray(info["checked_kind"]), -1)
    np.testing.assert_array_equal(np.asarray(reward), 0.0)
    assert not bool(np.asarray(done).any())                   # AV 2 exits, but it is no agent
    assert bool(info["events"].exited[2])
    assert int(new.sim.vehicles.lane[0]) == 1                 # merged by the HV model
    # IDM (AV 2, 263 m ahead, takes off 2e-5 m/s from the free-road speed).
    assert float(new.sim.vehicles.v[1]) == pytest.approx(idm_free(20.0), abs=1e-4)
    np.testing.assert_array_equal(np.asarray(new.sim.vehicles.min_gap)[:3], 2.5)
    for k in ("safety", "efficiency", "lane_change"):
        np.testing.assert_array_equal(np.asarray(info["reward_terms"][k]), 0.0)
    assert np.asarray(obs).shape == (N, OBS_DIM)


# --------------------------------------------------------------------------------------------------
# 6. JAX: trace once, vmap equals unbatched, long rollouts stay finite.
# --------------------------------------------------------------------------------------------------
def test_step_traces_once(zm):
    env, params = zm.env, zm.params
    step = jax.jit(chex.assert_max_traces(env.step, n=1))
    policy = random_policy(env)
    obs, state = zm.reset(KEY, params)
    key = jax.random.PRNGKey(3)
    for _ in range(5):
        key, k_pol, k_step = jax.random.split(key, 3)
        obs, state, reward, done, info = step(k_step, state, policy(k_pol, obs, state, params), params)
    other = params.replace(traffic=params.traffic.replace(penetration_rate=jnp.float32(0.9)))
    step(key, state, policy(key, obs, state, other), other)    # new values, same shapes: no retrace
    hand = zm.build([250.0, 50.0], [20.0, 20.0], [0, 1], [True, True])
    step(key, hand, act(), zm.quiet)                           # a hand-built state: no retrace either
    chex.assert_tree_all_finite((obs, reward))


def _episode(env, num_steps):
    policy = random_policy(env)

    def run(key, params):
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset, params)

        def body(carry, k):
            obs, state = carry
            k_pol, k_step = jax.random.split(k)
            obs, state, reward, done, info = env.step(k_step, state, policy(k_pol, obs, state, params), params)
            return (obs, state), (obs, reward, done, info["truncated"])

        return jax.lax.scan(body, (obs, state), jax.random.split(k_run, num_steps))
    return run


VMAP_STEPS = 120


def test_vmap_over_keys_and_params_equals_unbatched(zm):
    env, params = zm.env, zm.params
    run = _episode(env, VMAP_STEPS)
    single = jax.jit(run)
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    # Over environments (keys), shared params.
    _, (obs_b, rew_b, done_b, trunc_b) = jax.jit(jax.vmap(run, in_axes=(0, None)))(keys, params)
    # Over params: a batched penetration rate.
    prs = jnp.array([0.0, 0.5, 1.0], jnp.float32)
    stacked = jax.tree.map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), params)
    stacked = stacked.replace(traffic=stacked.traffic.replace(penetration_rate=prs))
    _, (obs_p, rew_p, done_p, _) = jax.jit(jax.vmap(run))(keys, stacked)
    assert obs_b.shape == (3, VMAP_STEPS, N, OBS_DIM)
    np.testing.assert_array_equal(np.asarray(trunc_b).sum(axis=1), VMAP_STEPS // EPISODE)
    for e in range(3):
        _, (obs_e, rew_e, done_e, _) = single(keys[e], params)
        chex.assert_trees_all_close((obs_b[e], rew_b[e], done_b[e]), (obs_e, rew_e, done_e), atol=1e-5)
        p_e = jax.tree.map(lambda a: a[e], stacked)
        _, (obs_e, rew_e, done_e, _) = single(keys[e], p_e)
        chex.assert_trees_all_close((obs_p[e], rew_p[e], done_p[e]), (obs_e, rew_e, done_e), atol=1e-5)
    # The batched penetration rate matters: no agents at PR 0, agents' rewards at PR 1.
    assert float(np.abs(np.asarray(rew_p[0])).sum()) == 0.0
    assert float(np.abs(np.asarray(rew_p[2])).sum()) > 0.0


def test_random_rollout_300_steps_stays_finite(zm):
    env, params = zm.env, zm.params
    obs, state = zm.reset(KEY, params)
    run = jax.jit(lambda carry, key: scan_env_steps(env, random_policy(env), params, carry, key, 300))
    (obs, state), (metrics, _) = run((obs, state), jax.random.PRNGKey(5))
    chex.assert_tree_all_finite((obs, metrics))
    assert int(metrics["agent_steps"].sum()) > 0
    assert int(metrics["invalid_actions"].sum()) > 0              # random actions hit the profiler
    # Per-step obs and reward of a 300-step random rollout under jit.
    _, (obs_t, rew_t, done_t, trunc_t) = jax.jit(_episode(env, 300))(jax.random.PRNGKey(6), params)
    chex.assert_tree_all_finite((obs_t, rew_t))
    assert int(np.asarray(trunc_t).sum()) == 300 // EPISODE
    assert float(np.abs(np.asarray(rew_t)).sum()) > 0.0


@pytest.mark.parametrize("method", ["baseline1", "zmerge"])
def test_random_policy_is_uniform_over_allowed_actions(envs, method):
    b = envs(method)
    slots = 20_000
    agents = jnp.arange(slots) % 4 != 0                  # every 4th slot is no agent: it keeps
    state = type("S", (), {"agents": agents})()
    a = random_policy(b.env)(jax.random.PRNGKey(7), jnp.zeros((slots, OBS_DIM)), state, b.params)
    kind, accel, gap = (np.asarray(t) for t in a)
    agents = np.asarray(agents)
    np.testing.assert_array_equal(kind[~agents], KEEP)
    allowed = sorted(b.env.spec.actions)
    counts = np.array([np.sum(kind[agents] == k) for k in allowed])
    assert counts.sum() == agents.sum()                  # only allowed kinds
    np.testing.assert_allclose(counts / agents.sum(), 1.0 / len(allowed), atol=0.015)
    lim = b.env.limits
    assert lim.accel_min <= accel.min() and accel.max() <= lim.accel_max and np.std(accel) > 1.5
    assert lim.gap_min <= gap.min() and gap.max() <= lim.gap_max
