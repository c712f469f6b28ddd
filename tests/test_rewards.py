"""Reward terms on hand-built inputs, each expected value worked out by hand in plain floats.

Default parameters (``Config()``): speed limit 32 m/s, speed_min 0, TTC* 1.2 s, lateral threshold
12 m (floor 0.5 m), comfort threshold 2.6 m/s^2, acceleration lane 200..300 m.
"""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zmerge_jax.config import Config, replace
from zmerge_jax.rewards import TERMS, RewardInputs, compute_reward, reward_terms, squashed_total
from zmerge_jax.types import make_params

N = 4
V_MAX = 32.0


@pytest.fixture(scope="module")
def params():
    sim_params = make_params(Config())
    return sim_params.reward, sim_params.road


def make_inputs(n=N, **fields):
    """Neutral inputs (every term 0): mainline at the limit, no queue, leader far ahead at equal speed."""
    base = dict(
        v=np.full(n, V_MAX), accel=np.zeros(n), x=np.full(n, 100.0), lane=np.ones(n, np.int32),
        collided=np.zeros(n, bool), changed_lane=np.zeros(n, bool), leader_gap=np.full(n, 50.0),
        leader_speed=np.full(n, V_MAX), has_leader=np.ones(n, bool), lateral_gap=np.full(n, np.inf),
        mean_speed=V_MAX, queue_premerge=0.0, queue_accel=0.0)
    for name, value in fields.items():
        if np.ndim(base[name]) == 0:
            base[name] = value
        else:  # a list sets the first slots, the rest stay neutral
            arr = base[name].copy()
            arr[: len(value)] = value
            base[name] = arr
    dtypes = dict(lane=jnp.int32, collided=bool, changed_lane=bool, has_leader=bool)
    return RewardInputs(**{k: jnp.asarray(v, dtypes.get(k, jnp.float32)) for k, v in base.items()})


def terms_of(params, **fields):
    p, road = params
    return {k: np.asarray(v) for k, v in reward_terms(p, road, make_inputs(**fields)).items()}


def test_neutral_inputs_give_zero_terms(params):
    terms = terms_of(params)
    assert tuple(terms) == TERMS
    for k in TERMS:
        assert terms[k].shape == (N,) and terms[k].dtype == np.float32
        np.testing.assert_array_equal(terms[k], 0.0, err_msg=k)


def test_collision_penalty_is_subtracted_unsquashed_in_the_collision_step_only(params):
    """reward.collision_penalty: -penalty on top of the squashed sum where the vehicle collided, nothing elsewhere
    (also not on a lane change or a short TTC); 0 (the default) is the paper's reward."""
    p, road = params
    inp = make_inputs(collided=[True, False, False], v=[32.0, 20.0, 32.0], leader_speed=[32.0, 10.0, 32.0],
                      leader_gap=[50.0, 5.0, 50.0], changed_lane=[False, False, True], lateral_gap=[np.inf, np.inf, 1.0])
    base, terms = compute_reward(p, road, inp)
    np.testing.assert_allclose(base, squashed_total(p, terms))  # default 0: the paper's reward
    penalised, terms2 = compute_reward(p.replace(collision_penalty=jnp.float32(30.0)), road, inp)
    np.testing.assert_allclose(np.asarray(penalised) - np.asarray(base), [-30.0, 0.0, 0.0, 0.0], atol=1e-5)
    for k in TERMS:  # the raw terms do not change
        np.testing.assert_array_equal(np.asarray(terms2[k]), np.asarray(terms[k]))


# ------------------------------------------------------------------------------------------ safety
def test_collision_is_minus_one_regardless_of_ttc(params):
    # slot 0: collided with a leader far away; slot 1: collided with TTC 0.5 s; slot 2: collided after
    # a lane change into a 1 m gap.
    safety = terms_of(params, collided=[True, True, True], v=[32.0, 20.0, 32.0],
                      leader_speed=[32.0, 10.0, 32.0], leader_gap=[50.0, 5.0, 50.0],
                      changed_lane=[False, False, True], lateral_gap=[np.inf, np.inf, 1.0])["safety"]
    np.testing.assert_allclose(safety, [-1.0, -1.0, -1.0, 0.0])


def test_ttc_threshold(params):
    # gap 10 m, 20 vs 12 m/s: TTC = 10 / 8 = 1.25 s > 1.2 s -> 0; gap 9 m: TTC = 1.125 s -> -exp(-1.125);
    # gap 9.5 m: TTC = 1.1875 s -> -exp(-1.1875); gap 0 to a closing leader: TTC 0 -> -1.
    safety = terms_of(params, v=[20.0, 20.0, 20.0, 20.0], leader_speed=[12.0, 12.0, 12.0, 12.0],
                      leader_gap=[10.0, 9.0, 9.5, 0.0])["safety"]
    assert safety[0] == 0.0
    assert safety[1] == pytest.approx(-math.exp(-1.125), rel=1e-6)
    assert safety[2] == pytest.approx(-math.exp(-9.5 / 8.0), rel=1e-6)
    assert safety[3] == pytest.approx(-1.0)


def test_no_leader_or_slower_follower_is_safe(params):
    # no leader (gap filled with junk / inf), follower slower than leader, equal speeds (no 0/0).
    safety = terms_of(params, has_leader=[False, False, True, True], leader_gap=[1.0, np.inf, 1.0, 1.0],
                      v=[20.0, 20.0, 10.0, 15.0], leader_speed=[0.0, 0.0, 12.0, 15.0])["safety"]
    np.testing.assert_array_equal(safety, 0.0)


def test_lateral_gap_after_lane_change(params):
    # 6 m -> -12/6 = -2; 12 m exactly -> -1; 12.5 m -> 0; 0.2 m -> floored at 0.5 m -> -24.
    safety = terms_of(params, changed_lane=[True, True, True, True],
                      lateral_gap=[6.0, 12.0, 12.5, 0.2])["safety"]
    np.testing.assert_allclose(safety, [-2.0, -1.0, 0.0, -24.0], rtol=1e-6)


def test_no_lateral_penalty_without_lane_change(params):
    safety = terms_of(params, changed_lane=[False, False], lateral_gap=[np.inf, np.inf])["safety"]
    np.testing.assert_array_equal(safety, 0.0)


def test_ttc_takes_priority_over_lateral_gap(params):
    # TTC 1.125 s and a 6 m lateral gap: the TTC branch wins (-exp(-1.125), not -2).
    safety = terms_of(params, v=[20.0], leader_speed=[12.0], leader_gap=[9.0], changed_lane=[True],
                      lateral_gap=[6.0])["safety"]
    assert safety[0] == pytest.approx(-math.exp(-1.125), rel=1e-6)


# ----------------------------------------------------------------------------------------- comfort
def test_comfort(params):
    # |a| = 3.9 -> -(3.9 - 2.6)/3.9 = -1/3 (both signs); |a| = 2 -> 0; a = 0 -> 0 (no 0/0).
    comfort = terms_of(params, accel=[3.9, -3.9, 2.0, 0.0])["comfort"]
    np.testing.assert_allclose(comfort, [-(1.3 / 3.9), -(1.3 / 3.9), 0.0, 0.0], rtol=1e-6, atol=1e-7)
    assert np.all(np.isfinite(comfort))


def test_comfort_jerk_term_is_off_by_default_and_prices_the_jerk_above_its_threshold():
    """reward.comfort_jerk 2 m/s^3, dt 0.1 s: a step from 0.0 to 2.0 m/s^2 is a jerk of 20 -> -(20 - 2)/20 =
    -0.9 (both signs), 0.1 m/s^2 per step (1 m/s^3) is free; added to the |a| part; off (0) nothing changes."""
    base = make_inputs(accel=[2.0, -2.0, 0.1, 3.9])
    with_prev = base._replace(prev_accel=jnp.asarray([0.0, 0.0, 0.0, 3.9], jnp.float32), step_length=0.1)
    for cfg, expected in ((Config(), [0.0, 0.0, 0.0, -(1.3 / 3.9)]),
                          (replace(Config(), reward=dict(comfort_jerk=2.0)), [-0.9, -0.9, 0.0, -(1.3 / 3.9)])):
        p = make_params(cfg)
        comfort = np.asarray(reward_terms(p.reward, p.road, with_prev)["comfort"])
        np.testing.assert_allclose(comfort, expected, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(np.asarray(reward_terms(p.reward, p.road, base)["comfort"]),
                                   [0.0, 0.0, 0.0, -(1.3 / 3.9)], rtol=1e-6)  # no prev_accel: no jerk term


# ------------------------------------------------------------------------------------------- queue
def test_queue(params):
    assert np.all(terms_of(params)["queue"] == 0.0)  # exactly 0, not log10(0)
    queue = terms_of(params, queue_premerge=3.0, queue_accel=6.0)["queue"]
    np.testing.assert_allclose(queue, np.full(N, -1.0), rtol=1e-6)  # -log10(1 + 9), same for all


# ---------------------------------------------------------------------------------------- deadlock
def test_deadlock(params):
    # L = 100 m. Dead end x = 300 -> -exp(0) = -1; merging point x = 200 -> -exp(-100^2 / 1000) = -exp(-10);
    # x = 250 -> -exp(-50^2 / 1000) = -exp(-2.5); a mainline vehicle at x = 300 -> 0.
    deadlock = terms_of(params, x=[300.0, 200.0, 250.0, 300.0], lane=[0, 0, 0, 1])["deadlock"]
    np.testing.assert_allclose(deadlock, [-1.0, -math.exp(-10.0), -math.exp(-2.5), 0.0], rtol=1e-5)


def test_deadlock_only_on_the_acceleration_lane(params):
    # lane 0 upstream of the merging point is the on-ramp: no penalty; past the dead end: none either.
    deadlock = terms_of(params, x=[150.0, 199.0, 301.0], lane=[0, 0, 0])["deadlock"]
    np.testing.assert_array_equal(deadlock, 0.0)


# ------------------------------------------------------------------------------------- lane change
def test_lane_change(params):
    lane_change = terms_of(params, changed_lane=[True, False, True])["lane_change"]
    np.testing.assert_array_equal(lane_change, [-1.0, 0.0, -1.0, 0.0])


# -------------------------------------------------------------------------------------- efficiency
def test_efficiency(params):
    # v = limit and mean = limit -> 0; v = 0 -> e_l = -32/32 = -1; v = 16 -> -0.5; v = 40 -> -8/32.
    eff = terms_of(params, v=[32.0, 0.0, 16.0, 40.0])["efficiency"]
    np.testing.assert_allclose(eff, [0.0, -1.0, -0.5, -0.25], atol=1e-7)
    # a segment mean of 24 m/s adds e_g = -8/32 = -0.25 to every agent.
    eff = terms_of(params, v=[32.0, 0.0], mean_speed=24.0)["efficiency"]
    np.testing.assert_allclose(eff, [-0.25, -1.25, -0.25, -0.25], atol=1e-7)


# ----------------------------------------------------------------------------------- squashed total
def test_squashed_weighted_sum(params):
    p, road = params
    # slot 0: every term active; slot 1: neutral.
    inp = make_inputs(v=[16.0], mean_speed=24.0, accel=[3.9], queue_premerge=3.0, queue_accel=6.0,
                      x=[300.0], lane=[0], leader_speed=[8.0], leader_gap=[9.0], changed_lane=[True],
                      lateral_gap=[6.0])
    raw = dict(efficiency=-0.25 - 0.5, safety=-math.exp(-1.125), comfort=-(1.3 / 3.9), queue=-1.0,
               deadlock=-1.0, lane_change=-1.0)
    weights = dict(efficiency=1.0, safety=1.0, comfort=0.2, queue=0.5, deadlock=0.5, lane_change=0.1)
    expected_0 = sum(weights[k] * math.tanh(raw[k]) for k in TERMS)
    expected_1 = weights["efficiency"] * math.tanh(-0.25) + weights["queue"] * math.tanh(-1.0)  # segment terms

    total, terms = compute_reward(p, road, inp)
    for k in TERMS:
        assert float(terms[k][0]) == pytest.approx(raw[k], rel=1e-5), k
    assert total.shape == (N,)
    assert float(total[0]) == pytest.approx(expected_0, rel=1e-5)
    assert float(total[1]) == pytest.approx(expected_1, rel=1e-5)
    np.testing.assert_allclose(squashed_total(p, terms), total)

    # other weights: only safety (x2) and lane change (x3) count.
    zero = jnp.float32(0.0)
    p2 = p.replace(w_efficiency=zero, w_safety=jnp.float32(2.0), w_comfort=zero, w_queue=zero,
                   w_deadlock=zero, w_lane_change=jnp.float32(3.0))
    total2, _ = compute_reward(p2, road, inp)
    assert float(total2[0]) == pytest.approx(2.0 * math.tanh(raw["safety"]) + 3.0 * math.tanh(-1.0), rel=1e-5)
    assert float(total2[1]) == 0.0


# --------------------------------------------------------------------------------------- JAX-ness
def edge_inputs():
    """Every guarded corner at once: a = 0, v == leader speed, inf lateral gap, no leader with inf gap,
    gap <= 0, lateral gap 0, a collision, a vehicle at the dead end."""
    return make_inputs(
        n=6, accel=[0.0, 3.0, -9.0, 0.0, 0.0, 0.0], v=[0.0, 20.0, 20.0, 30.0, 32.0, 0.0],
        leader_speed=[0.0, 20.0, 0.0, 10.0, 32.0, 0.0], leader_gap=[0.0, 1.0, -2.0, np.inf, 0.0, 0.0],
        has_leader=[True, True, True, False, True, False], lateral_gap=[np.inf, 0.0, 3.0, np.inf, np.inf, np.inf],
        changed_lane=[False, True, True, False, False, False], collided=[False, False, False, False, True, False],
        x=[300.0, 200.0, 250.0, 100.0, 100.0, 150.0], lane=[0, 0, 0, 1, 1, 0], mean_speed=0.0)


def test_values_and_gradients_are_finite(params):
    p, road = params
    inp = edge_inputs()
    total, terms = compute_reward(p, road, inp)
    chex.assert_tree_all_finite((total, terms))

    float_fields = ("v", "accel", "x", "leader_gap", "leader_speed", "lateral_gap", "mean_speed")

    def total_of(floats):
        return jnp.sum(compute_reward(p, road, inp._replace(**floats))[0])

    grads = jax.grad(total_of)({k: getattr(inp, k) for k in float_fields})
    chex.assert_tree_all_finite(grads)
    grads_p = jax.grad(lambda p_: jnp.sum(compute_reward(p_, road, inp)[0]))(p)
    chex.assert_tree_all_finite(grads_p)


def test_jit_traces_once(params):
    p, road = params
    chex.clear_trace_counter()
    jitted = jax.jit(chex.assert_max_traces(compute_reward, n=1))
    total_a, _ = jitted(p, road, make_inputs(v=[10.0, 20.0], accel=[3.9, 0.0]))
    total_b, terms_b = jitted(p.replace(ttc_threshold=jnp.float32(2.0)), road,
                              make_inputs(collided=[True], queue_premerge=2.0, lane=[0], x=[290.0]))
    ref_b, _ = compute_reward(p.replace(ttc_threshold=jnp.float32(2.0)), road,
                              make_inputs(collided=[True], queue_premerge=2.0, lane=[0], x=[290.0]))
    np.testing.assert_allclose(total_b, ref_b, rtol=1e-6)
    assert float(terms_b["safety"][0]) == -1.0
    chex.assert_tree_all_finite((total_a, total_b))


def test_vmap_equals_per_example_calls(params):
    p, road = params
    examples = [
        make_inputs(v=[20.0, 0.0], leader_speed=[12.0], leader_gap=[9.0], mean_speed=20.0),
        make_inputs(accel=[3.9, -5.0], changed_lane=[True], lateral_gap=[6.0], queue_accel=4.0),
        make_inputs(x=[300.0, 250.0], lane=[0, 0], collided=[False, True], queue_premerge=1.0),
    ]
    thresholds = [1.2, 1.5, 1.0]
    batched_inp = jax.tree.map(lambda *xs: jnp.stack(xs), *examples)
    batched_p = jax.tree.map(lambda *xs: jnp.stack(xs),
                             *[p.replace(ttc_threshold=jnp.float32(t)) for t in thresholds])

    total_b, terms_b = jax.jit(jax.vmap(compute_reward, in_axes=(0, None, 0)))(batched_p, road, batched_inp)
    assert total_b.shape == (len(examples), N)
    for i, (inp, t) in enumerate(zip(examples, thresholds)):
        total_i, terms_i = compute_reward(p.replace(ttc_threshold=jnp.float32(t)), road, inp)
        np.testing.assert_allclose(total_b[i], total_i, rtol=1e-6, atol=1e-7)
        for k in TERMS:
            np.testing.assert_allclose(terms_b[k][i], terms_i[k], rtol=1e-6, atol=1e-7, err_msg=k)
