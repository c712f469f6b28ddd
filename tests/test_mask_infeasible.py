"""``agent.mask_infeasible``: the lane changes the action profiler would refuse, read from the observation
(``actions.feasible_kinds``), are never chosen greedily or exploring, the Double target's argmax skips them, the
mask agrees with the profiler on real roads, and it is a pure function (vmap equals unbatched, traced once)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import DEFAULT_CONFIG
from zmerge_jax.actions import HybridAction, ObsGeometry, feasible_kinds
from zmerge_jax.agents.reference import POLICIES
from zmerge_jax.config import load_config
from zmerge_jax.env import MergeEnv
from zmerge_jax.methods import KEEP, LEFT, NUM_ACTIONS, RIGHT
from zmerge_jax.training.buffer import Transition
from zmerge_jax.training.pdqn import PDQN
from zmerge_jax.v2x import OBS_DIM

ROAD = ["traffic.max_vehicles=48", "traffic.penetration_rate=0.6", "traffic.mainline_flow=2400"]


@functools.lru_cache(maxsize=2)
def road_samples(shield: bool, steps=300, sample_every=5):
    """(obs rows, profiler's verdict on left and on right) of every agent in every ``sample_every``-th step of one
    road driven by the random policy (development seed 7)."""
    cfg = load_config(DEFAULT_CONFIG, ROAD + [f"agent.shield={str(shield).lower()}"])
    env, params = MergeEnv.from_config(cfg)
    policy = POLICIES["random"](env)
    n = env.num_agents

    def verdict(state, kind):
        action = HybridAction(jnp.full((n,), kind, jnp.int32), jnp.zeros(n), jnp.full((n,), cfg.agent.gap_min))
        return env.act(params, state, action)[2] == kind

    def body(c, k):
        obs, state = c
        k1, k2 = jax.random.split(k)
        out = (obs, state.agents, verdict(state, LEFT), verdict(state, RIGHT))
        obs, state, *_ = env.step(k2, state, policy(k1, obs, state, params), params)
        return (obs, state), out

    run = jax.jit(lambda k: jax.lax.scan(body, env.reset(k, params), jax.random.split(k, steps))[1])
    obs, agents, left, right = (np.asarray(a)[::sample_every] for a in run(jax.random.PRNGKey(7)))
    return ObsGeometry.from_config(cfg), obs[agents], left[agents], right[agents]


@pytest.mark.parametrize("shield", [False, True])
def test_the_mask_is_the_profilers_verdict_on_a_real_road(shield):
    geo, obs, left, right = road_samples(shield)
    feasible = np.asarray(feasible_kinds(jnp.asarray(obs), geo))
    assert len(obs) > 200 and 0 < left.sum() < len(obs) and 0 < right.sum() < len(obs)  # both verdicts occur
    np.testing.assert_array_equal(feasible[:, LEFT], left)
    np.testing.assert_array_equal(feasible[:, RIGHT], right)
    assert feasible[:, [2, 3, 4]].all()


def agent_and_obs(mask: bool, n=2000, seed=0):
    cfg = load_config(None, ["agent.hidden=[8, 8]", f"agent.mask_infeasible={str(mask).lower()}", "agent.shield=true"])
    agent = PDQN.from_config(cfg, OBS_DIM)
    lrn = agent.init(jax.random.PRNGKey(seed))
    lrn = lrn.replace(actor_target=agent.init(jax.random.PRNGKey(seed + 1)).actor,
                      q_target=agent.init(jax.random.PRNGKey(seed + 1)).q)
    _, obs, _, _ = road_samples(True)
    return agent, lrn, jnp.asarray(np.resize(obs, (n, OBS_DIM)))


def test_masked_actions_are_never_chosen_greedy_or_exploring():
    agent, lrn, obs = agent_and_obs(True)
    feasible = np.asarray(feasible_kinds(obs, agent.geo))
    assert (~feasible).any()
    rows = np.arange(len(obs))
    for seed in range(4):  # networks of several seeds, each with its own preferences
        lrn = agent.init(jax.random.PRNGKey(seed))
        kind, _, qv = agent.greedy(lrn.actor, lrn.q, obs)
        assert feasible[rows, np.asarray(kind)].all()
        assert (np.asarray(qv)[~feasible] < -1e8).all()
        for eps in (0.0, 1.0):
            kind_e, _ = agent.explore(jax.random.PRNGKey(seed), lrn.actor, lrn.q, obs, eps, 0.1)
            assert feasible[rows, np.asarray(kind_e)].all()
    chosen = {int(k) for k in np.asarray(agent.explore(jax.random.PRNGKey(9), lrn.actor, lrn.q, obs, 1.0, 0.1)[0])}
    assert chosen == set(range(NUM_ACTIONS))  # every kind is still explored where it can be carried out
    # without the flag the same networks do choose refused lane changes (the test above can fail)
    plain, lrn0, _ = agent_and_obs(False)
    kind0 = np.asarray(plain.explore(jax.random.PRNGKey(0), lrn0.actor, lrn0.q, obs, 1.0, 0.1)[0])
    assert not feasible[rows, kind0].all()


def test_the_double_targets_argmax_uses_the_mask():
    agent, lrn, obs = agent_and_obs(True, n=64)
    n = obs.shape[0]
    rng = np.random.default_rng(1)
    batch = Transition(obs=obs, kind=jnp.full((n,), KEEP, jnp.int32), x=jnp.zeros((n, 2)),
                       reward=jnp.asarray(rng.normal(size=n), jnp.float32), next_obs=obs[::-1],
                       terminal=jnp.zeros(n, bool), vehicle_id=jnp.arange(n), next_vehicle_id=jnp.arange(n))
    y = np.asarray(agent.target(lrn, batch))
    # by hand: k* over the method's and the profiler's allowed kinds of s' with the online nets, valued by the target
    nxt = batch.next_obs
    q_on = np.asarray(agent.q_net.apply(lrn.q, nxt, agent.actor_net.apply(lrn.actor, nxt)))
    allowed = np.asarray(feasible_kinds(nxt, agent.geo)) & np.asarray(agent.mask)
    k_star = np.argmax(np.where(allowed, q_on, -np.inf), axis=-1)
    q_t = np.asarray(agent.q_net.apply(lrn.q_target, nxt, agent.actor_net.apply(lrn.actor_target, nxt)))
    want = np.asarray(batch.reward) + agent.gamma * q_t[np.arange(n), k_star]
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-5)
    k_plain = np.argmax(q_on, axis=-1)
    assert (k_plain != k_star).any(), "no row where the mask changes the argmax: the comparison would not show it"


def test_feasible_kinds_vmap_equals_unbatched_and_traces_once():
    geo, obs, _, _ = road_samples(False)
    obs = jnp.asarray(obs[:50])
    batched = np.asarray(feasible_kinds(obs, geo))
    one_by_one = np.stack([np.asarray(feasible_kinds(o, geo)) for o in obs])
    np.testing.assert_array_equal(batched, one_by_one)
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda o: feasible_kinds(o, geo))(obs)), batched)
    traces = []

    @jax.jit
    def f(o):
        traces.append(1)
        return feasible_kinds(o, geo)
    f(obs)
    f(obs[::-1] * 0.5)
    assert len(traces) == 1
