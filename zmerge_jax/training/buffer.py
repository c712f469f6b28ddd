"""The shared replay buffer: one ring of transitions for all agents of all environments, fixed shapes.

Only rows marked valid are stored (the active AV slots of a step): ``add`` packs them into consecutive
ring positions with one cumulative sum and drops the rest, so the buffer never holds padding. A
transition belongs to one vehicle: ``vehicle_id`` is the agent's vehicle at t and ``next_vehicle_id`` the
vehicle in that slot after the step (equal unless the transition is terminal, when the slot is freed).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    obs: jax.Array              # (..., D)
    kind: jax.Array             # (...,) int32 discrete action
    x: jax.Array                # (..., P) normalised parameters
    reward: jax.Array           # (...,)
    next_obs: jax.Array         # (..., D)
    terminal: jax.Array         # (...,) bool: the vehicle's episode ended (exit, collision, left the region)
    vehicle_id: jax.Array       # (...,) int32
    next_vehicle_id: jax.Array  # (...,) int32


@struct.dataclass
class ReplayBuffer:
    data: Transition  # leaves with a leading capacity axis
    ptr: jax.Array    # () int32, next write position
    size: jax.Array   # () int32, filled positions

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def buffer_init(capacity: int, obs_dim: int, num_params: int) -> ReplayBuffer:
    z = lambda *s, dt=jnp.float32: jnp.zeros((capacity, *s), dt)  # noqa: E731
    data = Transition(obs=z(obs_dim), kind=z(dt=jnp.int32), x=z(num_params), reward=z(), next_obs=z(obs_dim),
                      terminal=z(dt=bool), vehicle_id=z(dt=jnp.int32), next_vehicle_id=z(dt=jnp.int32))
    return ReplayBuffer(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def buffer_add(buf: ReplayBuffer, rows: Transition, valid: jax.Array) -> ReplayBuffer:
    """Append the ``valid`` rows of ``rows`` (leading axis M <= capacity) in order, overwriting the oldest."""
    cap = buf.capacity
    if valid.shape[0] > cap:
        raise ValueError(f"cannot add {valid.shape[0]} rows at once to a buffer of capacity {cap}")
    offset = jnp.cumsum(valid.astype(jnp.int32)) - 1
    pos = jnp.where(valid, (buf.ptr + offset) % cap, cap)  # cap is out of range: dropped
    data = jax.tree.map(lambda d, r: d.at[pos].set(r, mode="drop"), buf.data, rows)
    n = jnp.sum(valid.astype(jnp.int32))
    return ReplayBuffer(data=data, ptr=(buf.ptr + n) % cap, size=jnp.minimum(buf.size + n, cap))


def buffer_sample(buf: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """``batch_size`` transitions drawn uniformly with replacement from the filled part."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda d: d[idx], buf.data)
