"""Reference policies, the floor and the yardstick for learned ones.

Each is a pure function ``policy(key, obs, state, params) -> HybridAction`` over all slots (only the
agents' entries matter). ``rule`` reads the true state, like a hand-written controller would:
a ramp AV on the acceleration lane goes left when LC2013's gap test passes, otherwise every AV keeps
(follows by IDM).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from zmerge_jax.actions import HybridAction
from zmerge_jax.dynamics.lane_change import is_safe
from zmerge_jax.env import EnvState, MergeEnv
from zmerge_jax.methods import KEEP, LEFT, NUM_ACTIONS
from zmerge_jax.types import SimParams

Policy = Callable[[jax.Array, jax.Array, EnvState, SimParams], HybridAction]


def _keep_all(n, env: MergeEnv):
    lim = env.limits
    return HybridAction(kind=jnp.full((n,), KEEP, jnp.int32), accel=jnp.zeros((n,), jnp.float32),
                        gap=jnp.full((n,), lim.gap_min, jnp.float32))


def keep_policy(env: MergeEnv) -> Policy:
    def policy(key, obs, state, params):
        return _keep_all(obs.shape[0], env)
    return policy


def random_policy(env: MergeEnv) -> Policy:
    """Uniform over the method's allowed actions, uniform parameters."""
    def policy(key, obs, state, params):
        n = obs.shape[0]
        k_kind, k_acc, k_gap = jax.random.split(key, 3)
        logits = jnp.where(env.action_mask(state), 0.0, -jnp.inf)
        logits = jnp.where(state.agents[:, None], logits, jnp.where(jnp.arange(NUM_ACTIONS) == KEEP, 0.0, -jnp.inf))
        lim = env.limits
        return HybridAction(kind=jax.random.categorical(k_kind, logits).astype(jnp.int32),
                            accel=jax.random.uniform(k_acc, (n,), minval=lim.accel_min, maxval=lim.accel_max),
                            gap=jax.random.uniform(k_gap, (n,), minval=lim.gap_min, maxval=lim.gap_max))
    return policy


def rule_policy(env: MergeEnv) -> Policy:
    """Merge left when the gap is safe, otherwise follow."""
    def policy(key, obs, state, params):
        veh = state.sim.vehicles
        merging = veh.active & (veh.lane == 0) & (veh.x >= params.road.merge_start)
        _, _, lead, foll, _, _ = state.neighbours  # the observation's left leader and follower (v2x.NEIGHBOUR_ORDER)
        go = merging & is_safe(params, veh, lead, foll) & env.spec.action_mask[LEFT]
        action = _keep_all(veh.x.shape[0], env)
        return action._replace(kind=jnp.where(go, LEFT, KEEP).astype(jnp.int32))
    return policy


POLICIES = {"keep": keep_policy, "random": random_policy, "rule": rule_policy}
