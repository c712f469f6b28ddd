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
from zmerge_jax.dynamics.gather import materialize
from zmerge_jax.dynamics.lane_change import is_safe
from zmerge_jax.env import EnvState, MergeEnv
from zmerge_jax.methods import KEEP, LEFT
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
    """Uniform over the method's allowed actions (KEEP for non-agents), uniform parameters.

    One draw of three uniforms per slot (kind, accel, gap): the kind is the allowed action at
    ``floor(u * number allowed)``, the parameters are ``min + u (max - min)``.
    """
    allowed = tuple(sorted(env.spec.actions))  # static: the method's discrete actions

    def policy(key, obs, state, params):
        n = obs.shape[0]
        lim = env.limits
        u_kind, u_acc, u_gap = materialize(jax.random.uniform(key, (3, n)))  # drawn once, read by many kernels
        pick = jnp.minimum((u_kind * len(allowed)).astype(jnp.int32), len(allowed) - 1)
        kind = jnp.full((n,), allowed[0], jnp.int32)
        for i, k in enumerate(allowed[1:], start=1):
            kind = jnp.where(pick == i, k, kind)
        return HybridAction(kind=jnp.where(state.agents, kind, KEEP).astype(jnp.int32),
                            accel=lim.accel_min + u_acc * (lim.accel_max - lim.accel_min),
                            gap=lim.gap_min + u_gap * (lim.gap_max - lim.gap_min))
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
