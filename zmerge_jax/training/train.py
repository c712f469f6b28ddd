"""The training loop, jitted end to end: E environments vmapped, chunks of ``lax.scan`` steps.

    trainer = Trainer(cfg)
    state = trainer.init(key)
    state, per_step = trainer.run_chunk(state)      # cfg.train.chunk_steps steps, one compiled function
    series = trainer.evaluate(state.learner, key)   # the greedy policy on evaluation roads

    train = make_train(cfg); state, per_step = train(key)   # the whole run as one pure function

One step: the agents' observations are packed (all active AV slots of all environments, in order, into
``capacity`` rows: the networks run on agents only, not on the empty or human-driven slots), the
exploring policy acts, every environment steps, the agents' transitions go to the shared buffer and
``updates_per_step`` gradient steps follow once the buffer holds ``learning_starts`` transitions.
Agents beyond ``capacity`` in one step (counted in ``agents_dropped``) keep (IDM) and store nothing.
The environment batch is sharded over the available devices (``rollout.env_sharding``) and every device
steps its own environments (``rollout.per_device``, a ``shard_map``); the packing of agents, the acting
networks, the learner and the buffer are global (replicated), as with one device.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import struct

from zmerge_jax import batching
from zmerge_jax.config import Config
from zmerge_jax.env import EnvState, MergeEnv
from zmerge_jax.rollout import env_sharding, env_step_reduce, per_device, policy_rollout
from zmerge_jax.training.buffer import ReplayBuffer, Transition, buffer_add, buffer_init, buffer_sample
from zmerge_jax.networks import NUM_PARAMS
from zmerge_jax.policy import act_packed, greedy_policy
from zmerge_jax.training.pdqn import PDQN, Learner
from zmerge_jax.types import SimParams
from zmerge_jax.v2x import OBS_DIM

UPDATE_KEYS = ("q_loss", "actor_loss", "q_mean", "target_mean", "q_grad_norm", "actor_grad_norm")


@struct.dataclass
class TrainState:
    learner: Learner
    buffer: ReplayBuffer
    env_state: EnvState  # leaves with a leading E axis
    obs: jax.Array       # (E, N, D)
    key: jax.Array
    step: jax.Array      # () int32 vectorised environment steps taken
    env_params: SimParams | None = None  # per-environment parameters (leading E axis) under domain randomisation
    batches: Transition | None = None    # ``train.update_before_add``: the next step's batches (U, B, ...)


def epsilon_at(cfg: Config, step):
    t = cfg.train
    return jnp.maximum(t.epsilon_end, t.epsilon_start * jnp.power(jnp.float32(t.epsilon_decay), step))


def with_penetration_rate(params: SimParams, rate: float) -> SimParams:
    return params.replace(traffic=params.traffic.replace(penetration_rate=jnp.float32(rate)))


def randomize_params(cfg: Config, base: SimParams, key) -> SimParams:
    """One environment's parameters drawn around ``base`` (``cfg.randomize``)."""
    r = cfg.randomize
    k_driver, k_flow = jax.random.split(key)
    u = jax.random.uniform(k_driver, (len(r.driver_params),), minval=1.0 - r.driver_spread, maxval=1.0 + r.driver_spread)
    driver = base.driver.replace(**{name: getattr(base.driver, name) * u[i] for i, name in enumerate(r.driver_params)})
    f = jax.random.uniform(k_flow, (2,), minval=1.0 - r.demand_spread, maxval=1.0 + r.demand_spread)
    traffic = base.traffic.replace(mainline_flow=base.traffic.mainline_flow * f[0], ramp_flow=base.traffic.ramp_flow * f[1])
    if r.penetration_rates:
        lo, hi = r.penetration_rates
        traffic = traffic.replace(penetration_rate=jax.random.uniform(jax.random.fold_in(k_flow, 1), (), minval=lo, maxval=hi))
    return base.replace(driver=driver, traffic=traffic)


class Trainer:
    """Everything static about one training run; the methods are pure and jit-compiled once.

    ``Trainer.for_config(cfg)`` returns one shared instance per configuration up to ``train.total_steps``
    (which no compiled function depends on), so a resumed or extended run reuses the compiled code.
    """

    @classmethod
    def for_config(cls, cfg: Config) -> "Trainer":
        from zmerge_jax.config import replace
        return _cached_trainer(replace(cfg, train=dict(total_steps=1)))

    def __init__(self, cfg: Config):
        self.cfg = cfg
        t = cfg.train
        self.env, self.params = MergeEnv.from_config(cfg)
        self.eval_params = with_penetration_rate(self.params, t.eval_penetration_rate)
        self.agent = PDQN.from_config(cfg, OBS_DIM)
        self.num_envs, self.num_slots = t.num_envs, self.env.num_agents
        self.capacity = min(self.num_envs * self.num_slots, math.ceil(t.max_agent_share * self.num_envs * self.num_slots))
        self.sharding = env_sharding(self.num_envs)
        self.init = jax.jit(self._init)
        self.run_chunk = jax.jit(self._run_chunk)  # no donation: Ctrl-C can still save the last state
        self.evaluate = jax.jit(self._evaluate)
        self._reference_fns = {}

    # ----------------------------------------------------------------------------------------------
    def _shard(self, tree):
        if self.sharding is None:
            return tree
        return jax.tree.map(lambda a: jax.lax.with_sharding_constraint(a, self.sharding), tree)

    def _reset_envs(self, key, num_envs: int, params: SimParams):
        return jax.vmap(self.env.reset, in_axes=(0, None))(jax.random.split(key, num_envs), params)

    def _draw_params(self, key):
        """(E,)-batched parameters under domain randomisation, else None (the nominal ``self.params``)."""
        if not self.cfg.randomize.enabled:
            return None
        keys = jax.random.split(key, self.num_envs)
        return self._shard(jax.vmap(lambda k: randomize_params(self.cfg, self.params, k))(keys))

    def _init(self, key) -> TrainState:
        k_learner, k_env, k_run = jax.random.split(key, 3)
        k_params = jax.random.fold_in(k_env, 1)  # (a derived key: the streams without randomisation stay as they were)
        obs, env_state = self._shard(self._reset_envs(k_env, self.num_envs, self.params))
        buffer = buffer_init(self.cfg.train.buffer_size, OBS_DIM, NUM_PARAMS)
        batches = self._draw(buffer, jax.random.fold_in(k_run, 1)) if self.cfg.train.update_before_add else None
        return TrainState(learner=self.agent.init(k_learner), buffer=buffer, env_state=env_state, obs=obs,
                          key=k_run, step=jnp.zeros((), jnp.int32), env_params=self._draw_params(k_params),
                          batches=batches)

    def _env_step(self, key, env_state, obs, agent_fn, capacity, params, params_batched=False):
        """One step of all environments with ``agent_fn`` acting for the packed agents."""
        action, packed = act_packed(agent_fn, obs, env_state.agents, capacity, self.env.limits)
        keys = jax.random.split(key, obs.shape[0])

        def step_envs(keys, env_state, action, params):
            """Every environment's step and metrics (per device's share of them, under sharding)."""
            return batching.step_envs(self.env, keys, env_state, action, params, params_batched=params_batched,
                                      reduce=env_step_reduce(self.env))

        obs2, env_state2, reward, done, info, metrics = per_device(
            step_envs, self.sharding, replicated=() if params_batched else (3,))(keys, env_state, action, params)
        metrics = {k: jnp.sum(v) for k, v in metrics.items()}
        metrics["agents_dropped"] = jnp.sum(env_state.agents) - jnp.sum(packed[1])
        return obs2, env_state2, reward, done, info, packed, metrics

    def _draw(self, buffer: ReplayBuffer, key):
        """The batches of one step's gradient steps (leading axis ``updates_per_step``), one key each."""
        t = self.cfg.train
        return jax.vmap(lambda k: buffer_sample(buffer, k, t.batch_size))(jax.random.split(key, t.updates_per_step))

    def _updates(self, learner: Learner, buffer: ReplayBuffer, key, batches=None):
        """``updates_per_step`` gradient steps once ``buffer`` holds ``learning_starts`` transitions, on batches
        drawn from it with ``key`` (in the scan), or on ``batches`` drawn earlier (``train.update_before_add``)."""
        t = self.cfg.train

        def one(lrn, k):
            return self.agent.update(lrn, buffer_sample(buffer, k, t.batch_size))

        def run(args):
            lrn, xs = args
            lrn, info = jax.lax.scan(one if batches is None else self.agent.update, lrn, xs)
            return lrn, {name: jnp.mean(v) for name, v in info.items()}

        def skip(args):
            return args[0], {name: jnp.zeros((), jnp.float32) for name in UPDATE_KEYS}

        if t.updates_per_step == 0:
            return skip((learner, key)) + (jnp.bool_(False),)
        ready = buffer.size >= t.learning_starts
        xs = jax.random.split(key, t.updates_per_step) if batches is None else batches
        learner, info = jax.lax.cond(ready, run, skip, (learner, xs))
        return learner, info, ready

    def train_step(self, ts: TrainState, _=None):
        """One vectorised environment step, its transitions stored, then the gradient steps; with
        ``train.update_before_add`` those learn from batches drawn at the end of the last step (from the buffer
        before this step's transitions), so they do not wait for this step's environments."""
        t = self.cfg.train
        key, k_act, k_env, k_upd = jax.random.split(ts.key, 4)
        k_params = jax.random.fold_in(k_env, 1)
        eps = epsilon_at(self.cfg, ts.step)
        lrn = ts.learner

        def explore(obs_rows):
            return self.agent.explore(k_act, lrn.actor, lrn.q, obs_rows, eps, t.param_noise)

        randomized = ts.env_params is not None
        obs2, env_state2, reward, done, info, packed, metrics = self._env_step(
            k_env, ts.env_state, ts.obs, explore, self.capacity, ts.env_params if randomized else self.params,
            params_batched=randomized)
        rows, valid, obs_rows, kind_rows, x_rows = packed
        flat = lambda a: a.reshape((-1,) + a.shape[2:])[rows]  # noqa: E731  (E, N, ...) -> packed rows
        next_obs = jnp.where(info["truncated"][:, None, None], info["final_obs"], obs2)
        transitions = Transition(obs=obs_rows, kind=kind_rows, x=x_rows, reward=flat(reward), next_obs=flat(next_obs),
                                 terminal=flat(done), vehicle_id=flat(info["vehicle_id"]),
                                 next_vehicle_id=flat(info["sim_state"].vehicles.vehicle_id))
        batches = ts.batches
        if t.update_before_add:  # on the batches drawn at the end of the last step: XLA may run them beside the envs
            learner, upd, ready = self._updates(lrn, ts.buffer, k_upd, ts.batches)
            buffer = buffer_add(ts.buffer, transitions, valid)
            batches = self._draw(buffer, k_upd)  # the next step's, read after the write (no copy of the buffer)
        else:
            buffer = buffer_add(ts.buffer, transitions, valid)
            learner, upd, ready = self._updates(lrn, buffer, k_upd)
        metrics.update(upd, epsilon=eps, buffer_size=buffer.size, learning=ready,
                       transitions=jnp.sum(valid))
        env_params = ts.env_params
        if randomized:  # a new draw for every environment that starts a new episode
            fresh = self._draw_params(k_params)
            env_params = jax.tree.map(lambda n, o: jnp.where(
                info["truncated"].reshape(info["truncated"].shape + (1,) * (n.ndim - 1)), n, o), fresh, env_params)
        ts = TrainState(learner=learner, buffer=buffer, env_state=self._shard(env_state2), obs=self._shard(obs2),
                        key=key, step=ts.step + 1, env_params=env_params, batches=batches)
        return ts, metrics

    def _run_chunk(self, ts: TrainState):
        """``train.chunk_steps`` steps; returns (state, per-step metrics of shape (chunk_steps,))."""
        return jax.lax.scan(self.train_step, ts, None, length=self.cfg.train.chunk_steps)

    # ----------------------------------------------------------------------------------------------
    def policy(self, learner: Learner):
        """The greedy policy of ``learner`` as a ``Policy`` of one environment (``agents.reference``), acting for
        every agent (no packing limit: an evaluation never falls back to keep)."""
        a = self.agent
        return greedy_policy(a.actor_net, a.q_net, a.action_mask, learner.actor, learner.q, self.env.limits,
                             self.num_slots, a.geo)

    def evaluate_reference(self, name: str, key):
        """Per-step metrics of the reference policy ``name`` (``agents.reference.POLICIES``) on the evaluation roads."""
        if name not in self._reference_fns:
            from zmerge_jax.agents.reference import POLICIES
            t, policy = self.cfg.train, POLICIES[name](self.env)
            self._reference_fns[name] = jax.jit(
                lambda k: policy_rollout(self.env, policy, self.eval_params, t.eval_envs, t.eval_steps, k))
        return self._reference_fns[name](key)

    def _evaluate(self, learner: Learner, key):
        """The greedy policy on ``eval_envs`` fresh roads at the evaluation penetration rate for ``eval_steps``
        steps: per-step metrics (T,) summed over the environments (``rollout.policy_rollout``)."""
        t = self.cfg.train
        return policy_rollout(self.env, self.policy(learner), self.eval_params, t.eval_envs, t.eval_steps, key)


@functools.lru_cache(maxsize=8)
def _cached_trainer(cfg: Config) -> Trainer:
    return Trainer(cfg)


def make_train(cfg: Config):
    """``train(key) -> (TrainState, per-step metrics)``: the whole run of ``train.total_steps`` steps as one
    pure, jittable function (no evaluation, logs or checkpoints: ``zmerge_jax.training.loop`` adds those)."""
    trainer = Trainer(cfg)

    def train(key):
        ts = trainer._init(key)
        return jax.lax.scan(trainer.train_step, ts, None, length=cfg.train.total_steps)

    return train
