"""The P-DQN networks (flax): the parameter actor mu(s) and the Q-network Q(s, x).

Continuous parameters live in normalised units in [-1, 1] inside the learner; ``to_physical`` maps them to
the hybrid action's ranges (``agent.accel_min..accel_max``, ``agent.gap_min..gap_max``). The parameter
vector is ``x = (x_accelerate, x_gap)``: the only two discrete actions that carry a parameter.

- ``ParamActor``: MLP(obs) -> tanh -> (2,).
- ``QNetwork``: MLP(obs ++ x) -> (5,) Q-values (the P-DQN of Xiong et al.), or, with ``multi_pass``, the
  MP-DQN of Bester et al.: one pass per discrete action k with every parameter but x_k zeroed, Q_k read
  from pass k, so that a parameter only influences the Q-value of its own action (no cross-talk).
"""
from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import flax.linen as nn

from zmerge_jax.actions import AgentLimits, HybridAction
from zmerge_jax.methods import ACCELERATE, GAP, NUM_ACTIONS

NUM_PARAMS = 2
PARAM_OF_ACTION = jnp.array([-1, -1, 0, 1, -1])  # index into x per discrete action (-1: no parameter)
assert PARAM_OF_ACTION[ACCELERATE] == 0 and PARAM_OF_ACTION[GAP] == 1


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


class ParamActor(nn.Module):
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs):
        return jnp.tanh(MLP(self.hidden, NUM_PARAMS)(obs))


class QNetwork(nn.Module):
    hidden: Sequence[int]
    multi_pass: bool = False

    @nn.compact
    def __call__(self, obs, x):
        mlp = MLP(self.hidden, NUM_ACTIONS)
        if not self.multi_pass:
            return mlp(jnp.concatenate([obs, x], axis=-1))
        # (..., K, P): pass k keeps only the parameter of action k.
        own = (PARAM_OF_ACTION[:, None] == jnp.arange(NUM_PARAMS)[None, :]).astype(x.dtype)
        xs = x[..., None, :] * own
        obs_k = jnp.broadcast_to(obs[..., None, :], obs.shape[:-1] + (NUM_ACTIONS, obs.shape[-1]))
        q_all = mlp(jnp.concatenate([obs_k, xs], axis=-1))  # (..., K, K)
        return jnp.diagonal(q_all, axis1=-2, axis2=-1)


def to_physical(x, limits: AgentLimits):
    """Normalised (..., 2) parameters in [-1, 1] -> (accel m/s^2, gap m)."""
    u = (jnp.clip(x, -1.0, 1.0) + 1.0) * 0.5
    accel = limits.accel_min + u[..., 0] * (limits.accel_max - limits.accel_min)
    gap = limits.gap_min + u[..., 1] * (limits.gap_max - limits.gap_min)
    return accel, gap


def make_action(kind, x, limits: AgentLimits) -> HybridAction:
    accel, gap = to_physical(x, limits)
    return HybridAction(kind=kind.astype(jnp.int32), accel=accel, gap=gap)
