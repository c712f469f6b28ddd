"""Jitted rollouts over many environments and steps: final state and per-step metrics.

``rollout`` runs E environments for T steps in one ``lax.scan`` and returns per-step metrics of
shape (E, T). ``ChunkedRollout`` runs the same in chunks of steps (one compiled chunk, reused), so a
command line can show progress and keep only env-summed series and one environment's trajectory.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from zmerge_jax import batching
from zmerge_jax.metrics import step_metrics
from zmerge_jax.simulator import Simulator
from zmerge_jax.types import SimParams, SimState


@struct.dataclass
class Trajectory:
    """One environment's vehicles per step, for space-time diagrams."""

    x: jax.Array       # (T, N) m
    v: jax.Array       # (T, N) m/s
    lane: jax.Array    # (T, N) int32
    active: jax.Array  # (T, N) bool


def scan_steps(sim: Simulator, params: SimParams, state: SimState, key: jax.Array, num_steps: int,
               record: bool = False, extra=None):
    """``num_steps`` steps of one environment; returns (final state, (metrics dict of (T,), Trajectory|None)).

    ``extra(params, new_state, events) -> dict``: more per-step figures, added to the metrics.
    """
    def body(s, k):
        new, events = sim.step(k, s, params)
        m = step_metrics(params, s, new, events, sim.num_lanes)
        if extra is not None:
            m.update(extra(params, new, events))
        traj = Trajectory(new.vehicles.x, new.vehicles.v, new.vehicles.lane, new.vehicles.active) if record else None
        return new, (m, traj)

    return jax.lax.scan(body, state, jax.random.split(key, num_steps))


def scan_steps_envs(sim: Simulator, params: SimParams, states: SimState, env_keys: jax.Array, num_steps: int,
                    record: bool = False, extra=None, params_batched: bool = False):
    """``scan_steps`` of a batch of environments (leading axis E on ``states``, ``env_keys`` and, if
    ``params_batched``, ``params``), stepped together by ``batching.step_sims``.

    The same results as ``jax.vmap`` of ``scan_steps`` (each environment draws from its own key the same
    way), with the outputs' leading axes (E, T). The metrics (and ``extra``, which must reduce over the
    slots) are evaluated on the slots each environment was stepped on (``batching.step_sims(reduce=...)``).
    """
    step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, num_steps))(env_keys), 0, 1)  # (T, E, 2)

    def per_env(p, s, new, events):
        m = step_metrics(p, s, new, events, sim.num_lanes)
        if extra is not None:
            m.update(extra(p, new, events))
        return m

    def body(s, k):
        new, events, m = batching.step_sims(sim, k, s, params, params_batched=params_batched, reduce=per_env)
        v = new.vehicles
        traj = Trajectory(v.x, v.v, v.lane, v.active) if record else None
        return new, (m, traj)

    final, out = jax.lax.scan(body, states, step_keys)
    return final, jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), out)


@partial(jax.jit, static_argnames=("sim", "num_envs", "num_steps", "params_batched"))
def rollout(sim: Simulator, key: jax.Array, params: SimParams, num_envs: int, num_steps: int,
            params_batched: bool = False):
    """E environments from an empty road for T steps. ``params_batched``: params leaves carry a leading E axis.

    Returns (final states with a leading E axis, metrics dict of (E, T) arrays). The same path as
    ``ChunkedRollout`` (``run_envs``: the environments sharded over the devices, in blocks of
    ``sim.block_envs``), in one chunk of ``num_steps`` and keeping every environment's metrics.
    """
    p_axis = 0 if params_batched else None
    key_reset, key_run = jax.random.split(key)
    states = jax.vmap(sim.reset, in_axes=(0, p_axis))(jax.random.split(key_reset, num_envs), params)
    final, metrics, _ = run_envs(sim, params, states, jax.random.split(key_run, num_envs), num_steps,
                                 per_env=True, params_batched=params_batched, sharding=env_sharding(num_envs))
    return final, metrics


def env_sharding(num_envs: int):
    """Sharding of a leading environment axis over all local devices, or None with one device.

    On CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` gives one device per core.
    """
    devices = jax.devices()
    if len(devices) < 2 or num_envs % len(devices):
        return None
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    return NamedSharding(Mesh(np.array(devices), ("env",)), PartitionSpec("env"))


def per_device(fn, sharding, replicated: tuple[int, ...] = ()):
    """``fn`` run on each device's share of the environments (``jax.shard_map`` over ``sharding``'s mesh).

    Every argument and output of ``fn`` carries a leading environment axis, except the positional
    arguments numbered in ``replicated``, which every device gets whole. Each device then steps only its
    own environments with local gathers: under plain SPMD partitioning the flattened gathers of
    ``dynamics.gather`` (environment axis folded into the slot axis) made XLA move data between devices.
    ``fn`` must treat environments independently (it is the vmapped step). With ``sharding`` None, ``fn``.
    """
    if sharding is None:
        return fn

    def specs(*args):
        return tuple(jax.sharding.PartitionSpec() if i in replicated else sharding.spec for i in range(len(args)))

    def run(*args):
        # check_vma off: the step's loops start from constants (replicated) and carry per-device values
        return jax.shard_map(fn, mesh=sharding.mesh, in_specs=specs(*args), out_specs=sharding.spec,
                             check_vma=False)(*args)

    return run


def env_step_metrics(env, params: SimParams, state, reward, done, info) -> dict:
    """One environment step's scalars: the simulator's ``step_metrics`` plus the agents' reward sums (total and
    per term), agent-steps, dones and invalid-action counts."""
    m = step_metrics(params, state.sim, info["sim_state"], info["events"], env.sim.num_lanes)
    m.update(reward_sum=jnp.sum(reward), agent_steps=jnp.sum(info["agents"]),
             agent_dones=jnp.sum(done), invalid_actions=sum(info["invalid_actions"].values()),
             **{f"reward_{name}": jnp.sum(v) for name, v in info["reward_terms"].items()})
    return m


def env_step_reduce(env):
    """``env_step_metrics`` as ``batching.step_envs``'s ``reduce``: summed on the slots each environment was
    stepped on."""
    def reduce(p, s, out):
        _, _, reward, done, info = out
        return env_step_metrics(env, p, s, reward, done, info)
    return reduce


def env_scan_body(env, policy, params: SimParams, record=None):
    """The ``lax.scan`` body of one multi-agent environment driven by ``policy``: carry ``(obs, EnvState)``,
    one step key in, ``(env_step_metrics, record(state, action, info, next_state) or None)`` out."""
    def body(c, k):
        obs, state = c
        k_policy, k_step = jax.random.split(k)
        action = policy(k_policy, obs, state, params)
        obs2, state2, reward, done, info = env.step(k_step, state, action, params)
        m = env_step_metrics(env, params, state, reward, done, info)
        return (obs2, state2), (m, None if record is None else record(state, action, info, state2))
    return body


def _trajectory(state, action, info, next_state) -> Trajectory:
    v = next_state.sim.vehicles
    return Trajectory(v.x, v.v, v.lane, v.active)


def scan_env_steps(env, policy, params: SimParams, carry, key: jax.Array, num_steps: int, record: bool = False):
    """``num_steps`` steps of one multi-agent environment driven by ``policy``.

    ``carry`` is ``(obs, EnvState)``. Returns (carry, (metrics, Trajectory|None)); the metrics are the
    simulator's ``step_metrics`` plus the agents' reward sums, agent-steps and invalid-action counts.
    """
    body = env_scan_body(env, policy, params, _trajectory if record else None)
    return jax.lax.scan(body, carry, jax.random.split(key, num_steps))


def scan_env_steps_envs(env, policy, params: SimParams, carry, env_keys: jax.Array, num_steps: int,
                        record: bool = False):
    """``scan_env_steps`` of a batch of environments (leading axis E on ``carry`` and ``env_keys``), stepped
    together by ``batching.step_envs``: the same results as ``jax.vmap`` of ``scan_env_steps``, with the
    outputs' leading axes (E, T)."""
    step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, num_steps))(env_keys), 0, 1)  # (T, E, 2)
    reduce = env_step_reduce(env)

    def body(c, keys):
        obs, state = c
        k_policy, k_step = jnp.swapaxes(jax.vmap(jax.random.split)(keys), 0, 1)
        action = jax.vmap(policy, in_axes=(0, 0, 0, None))(k_policy, obs, state, params)
        obs2, state2, _, _, _, m = batching.step_envs(env, k_step, state, action, params, reduce=reduce)
        v = state2.sim.vehicles
        traj = Trajectory(v.x, v.v, v.lane, v.active) if record else None
        return (obs2, state2), (m, traj)

    final, out = jax.lax.scan(body, carry, step_keys)
    return final, jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), out)


def policy_rollout(env, policy, params: SimParams, num_envs: int, num_steps: int, key: jax.Array):
    """``policy`` on ``num_envs`` fresh roads for ``num_steps`` steps: ``env_step_metrics`` per step (T,),
    summed over the environments. The evaluation of learned and reference policies alike."""
    k_reset, k_run = jax.random.split(key)
    carry = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), params)
    run = jax.vmap(lambda c, k: scan_env_steps(env, policy, params, c, k, num_steps)[1][0])
    return {k: jnp.sum(v, axis=0) for k, v in run(carry, jax.random.split(k_run, num_envs)).items()}


def run_envs(sim: Simulator, params: SimParams, states, env_keys: jax.Array, num_steps: int, env=None, policy=None,
             record_env0: bool = False, per_env: bool = False, params_batched: bool = False, sharding=None):
    """The one batched path of every rollout: E environments (leading axis E on ``states`` and ``env_keys``, and
    on ``params`` if ``params_batched``) advanced ``num_steps`` steps, the bare simulator (``env`` None: AVs
    drive as HVs) or the multi-agent environment under ``policy``.

    The batch is split over the devices of ``sharding`` (``per_device``) and, on each, run block by block of
    ``sim.block_envs`` environments (each block's whole run before the next: its state stays in the cache).
    Returns (final states, per-step metrics: (E, T) with ``per_env``, else (T,) summed over the
    environments, and the first environment's ``Trajectory`` with ``record_env0``, else None).
    """
    if env is not None and params_batched:
        raise ValueError("run_envs: batched params are for the bare simulator (env=None)")

    def block(p, states, env_keys):
        if env is None:
            final, (m, traj) = scan_steps_envs(sim, p, states, env_keys, num_steps, record=record_env0,
                                               params_batched=params_batched)
        else:
            final, (m, traj) = scan_env_steps_envs(env, policy, p, states, env_keys, num_steps, record=record_env0)
        if not per_env:
            m = {k: jnp.sum(v, axis=0) for k, v in m.items()}
        return final, m, jax.tree.map(lambda a: a[0], traj) if record_env0 else None

    def local(p, states, env_keys):
        """The environments given (all, or one device's share), block by block: final states, metrics (per
        environment, or summed and with a leading axis of 1) and the first one's trajectory (leading axis 1)."""
        n = env_keys.shape[0]
        blocks = n // sim.block_envs if sim.block_envs and n % sim.block_envs == 0 else 1
        if blocks == 1:
            final, m, traj0 = block(p, states, env_keys)
        else:
            def split(a):
                return a.reshape((blocks, n // blocks) + a.shape[1:])

            def merge(a):
                return a.reshape((n,) + a.shape[2:])
            if params_batched:
                final, m, traj0 = jax.lax.map(lambda b: block(*b), jax.tree.map(split, (p, states, env_keys)))
            else:
                final, m, traj0 = jax.lax.map(lambda b: block(p, *b), jax.tree.map(split, (states, env_keys)))
            final = jax.tree.map(merge, final)
            m = jax.tree.map(merge, m) if per_env else {k: jnp.sum(v, axis=0) for k, v in m.items()}
            traj0 = jax.tree.map(lambda a: a[0], traj0)
        return (final, m if per_env else {k: v[None] for k, v in m.items()},
                jax.tree.map(lambda a: a[None], traj0) if record_env0 else None)

    if params_batched:
        final, m, traj0 = per_device(local, sharding)(params, states, env_keys)
    else:  # params closed over: every device gets them whole
        final, m, traj0 = per_device(lambda s, k: local(params, s, k), sharding)(states, env_keys)
    if not per_env:  # one row per device: the environment sums add up
        m = {k: jnp.sum(v, axis=0) for k, v in m.items()}
    return final, m, jax.tree.map(lambda a: a[0], traj0)  # env 0 is the first device's first


class ChunkedRollout:
    """E environments advanced ``chunk_steps`` at a time by one compiled function (``run_envs``).

    Without ``env`` it runs the bare simulator (AVs drive as HVs); with ``env`` and ``policy`` the
    multi-agent environment. With several devices the environment batch is sharded over them.
    """

    def __init__(self, sim: Simulator, params: SimParams, num_envs: int, chunk_steps: int, record_env0: bool = False,
                 env=None, policy=None):
        self.sim, self.params, self.num_envs, self.chunk_steps = sim, params, num_envs, chunk_steps
        self.record_env0 = record_env0
        self.env, self.policy = env, policy
        self.sharding = env_sharding(num_envs)

        def chunk(states, env_keys):
            return run_envs(sim, params, states, env_keys, chunk_steps, env=env, policy=policy,
                            record_env0=record_env0, sharding=self.sharding)

        self._chunk = jax.jit(chunk)
        reset = sim.reset if env is None else env.reset
        self._reset = jax.jit(jax.vmap(reset, in_axes=(0, None)))

    def _env_keys(self, key):
        keys = jax.random.split(key, self.num_envs)
        return keys if self.sharding is None else jax.device_put(keys, self.sharding)

    def reset(self, key):
        states = self._reset(jax.random.split(key, self.num_envs), self.params)
        return states if self.sharding is None else jax.device_put(states, self.sharding)

    def run_chunk(self, states, key):
        """Advance ``chunk_steps``; returns (states, per-step metrics summed over envs, env 0's trajectory)."""
        return self._chunk(states, self._env_keys(key))
