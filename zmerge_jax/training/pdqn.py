"""Double P-DQN: acting, the Double target, both losses and one gradient step (pure functions).

- Act: x = mu(s); k = argmax over the allowed k of Q(s, x)_k. Exploration: with probability epsilon a
  uniform allowed k and uniform x in [-1, 1]^P, otherwise x plus Gaussian noise (``param_noise``), clipped.
  "Allowed": the method's actions and, with ``agent.mask_infeasible``, only those the profiler would carry out
  (read from the same observation: ``actions.feasible_kinds``), in acting and in the target alike.
- Target (the paper's Double PDQN): k* = argmax_k Q_online(s', mu_online(s'))_k over the allowed k;
  y = r + gamma (1 - terminal) Q_target(s', mu_target(s'))_{k*}.
- Q loss: Huber(Q_online(s, x)_k - y), mean over the batch.
- Actor loss: -mean over the batch of the sum over the allowed k of Q(s, mu(s))_k with the Q-network held
  fixed (P-DQN, Xiong et al. 2018: the sum gives every parameter a gradient from every state).
- Adam with global-norm clipping for both nets; hard target updates every ``target_update`` gradient steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax
from flax import struct

from zmerge_jax.config import Config
from zmerge_jax.networks import NUM_PARAMS, ParamActor, QNetwork
from zmerge_jax.actions import ObsGeometry
from zmerge_jax.policy import NEG_INF, allowed_kinds, feasibility, greedy, init_networks, networks
from zmerge_jax.training.buffer import Transition


@struct.dataclass
class Learner:
    actor: dict
    q: dict
    actor_target: dict
    q_target: dict
    opt_actor: optax.OptState
    opt_q: optax.OptState
    updates: jax.Array  # () int32 gradient steps taken


@dataclass(frozen=True)
class PDQN:
    """The networks, optimisers and hyperparameters of one run (static, hashable)."""

    actor_net: ParamActor
    q_net: QNetwork
    action_mask: tuple  # (5,) bools of the method
    obs_dim: int
    gamma: float
    huber_delta: float
    target_update: int
    lr_actor: float
    lr_q: float
    grad_clip: float
    geo: ObsGeometry | None = None  # agent.mask_infeasible: the profiler's refusals masked (policy.allowed_kinds)

    @classmethod
    def from_config(cls, cfg: Config, obs_dim: int) -> "PDQN":
        t = cfg.train
        actor_net, q_net, mask = networks(cfg)
        return cls(actor_net=actor_net, q_net=q_net, action_mask=mask, obs_dim=obs_dim,
                   gamma=t.gamma, huber_delta=t.huber_delta, target_update=t.target_update, lr_actor=t.lr_actor,
                   lr_q=t.lr_q, grad_clip=t.grad_clip, geo=feasibility(cfg))

    # -- optimisers ---------------------------------------------------------------------------------
    def _opt(self, lr):
        return optax.chain(optax.clip_by_global_norm(self.grad_clip), optax.adam(lr))

    @property
    def opt_actor(self):
        return self._opt(self.lr_actor)

    @property
    def opt_q(self):
        return self._opt(self.lr_q)

    def init(self, key) -> Learner:
        actor, q = init_networks(self.actor_net, self.q_net, self.obs_dim, key)
        return Learner(actor=actor, q=q, actor_target=actor, q_target=q, opt_actor=self.opt_actor.init(actor),
                       opt_q=self.opt_q.init(q), updates=jnp.zeros((), jnp.int32))

    @property
    def mask(self):
        return jnp.array(self.action_mask)

    # -- acting -------------------------------------------------------------------------------------
    def greedy(self, actor, q, obs):
        """(kind, x, masked Q-values) of the greedy policy for a batch of observations (..., D)."""
        return greedy(self.actor_net, self.q_net, self.action_mask, actor, q, obs, self.geo)

    def explore(self, key, actor, q, obs, epsilon, param_noise):
        """Epsilon-greedy over k with uniform parameters; Gaussian noise on the parameters otherwise."""
        kind, x, _ = self.greedy(actor, q, obs)
        k_eps, k_kind, k_x, k_noise = jax.random.split(key, 4)
        shape = kind.shape
        rand = jax.random.uniform(k_eps, shape) < epsilon
        allowed = allowed_kinds(self.action_mask, obs, self.geo)  # (5,), or (..., 5) per row with the mask
        rand_kind = jax.random.categorical(k_kind, jnp.where(allowed, 0.0, NEG_INF), shape=shape)
        rand_x = jax.random.uniform(k_x, shape + (NUM_PARAMS,), minval=-1.0, maxval=1.0)
        noisy_x = jnp.clip(x + param_noise * jax.random.normal(k_noise, x.shape), -1.0, 1.0)
        return (jnp.where(rand, rand_kind, kind).astype(jnp.int32),
                jnp.where(rand[..., None], rand_x, noisy_x))

    # -- learning -----------------------------------------------------------------------------------
    def target(self, learner: Learner, batch: Transition):
        """The Double P-DQN target y (no gradient)."""
        k_star, _, _ = self.greedy(learner.actor, learner.q, batch.next_obs)
        x_t = self.actor_net.apply(learner.actor_target, batch.next_obs)
        q_t = self.q_net.apply(learner.q_target, batch.next_obs, x_t)
        q_next = jnp.take_along_axis(q_t, k_star[:, None], axis=-1)[:, 0]
        y = batch.reward + self.gamma * (1.0 - batch.terminal.astype(jnp.float32)) * q_next
        return jax.lax.stop_gradient(y)

    def q_loss(self, q_params, batch: Transition, y):
        q = self.q_net.apply(q_params, batch.obs, batch.x)
        q_taken = jnp.take_along_axis(q, batch.kind[:, None], axis=-1)[:, 0]
        loss = jnp.mean(optax.huber_loss(q_taken, y, delta=self.huber_delta))
        return loss, q_taken

    def actor_loss(self, actor_params, q_params, obs):
        x = self.actor_net.apply(actor_params, obs)
        q = self.q_net.apply(jax.lax.stop_gradient(q_params), obs, x)
        return -jnp.mean(jnp.sum(jnp.where(self.mask, q, 0.0), axis=-1))

    def update(self, learner: Learner, batch: Transition):
        """One gradient step of both nets (the Q-network first) and the hard target update."""
        y = self.target(learner, batch)
        (q_loss, q_taken), q_grads = jax.value_and_grad(self.q_loss, has_aux=True)(learner.q, batch, y)
        q_upd, opt_q = self.opt_q.update(q_grads, learner.opt_q, learner.q)
        q = optax.apply_updates(learner.q, q_upd)
        a_loss, a_grads = jax.value_and_grad(self.actor_loss)(learner.actor, q, batch.obs)
        a_upd, opt_actor = self.opt_actor.update(a_grads, learner.opt_actor, learner.actor)
        actor = optax.apply_updates(learner.actor, a_upd)
        updates = learner.updates + 1
        sync = (updates % self.target_update) == 0
        pick = lambda new, old: jax.tree.map(lambda n, o: jnp.where(sync, n, o), new, old)  # noqa: E731
        learner = Learner(actor=actor, q=q, actor_target=pick(actor, learner.actor_target),
                          q_target=pick(q, learner.q_target), opt_actor=opt_actor, opt_q=opt_q, updates=updates)
        info = dict(q_loss=q_loss, actor_loss=a_loss, q_mean=jnp.mean(q_taken), target_mean=jnp.mean(y),
                    q_grad_norm=optax.tree.norm(q_grads), actor_grad_norm=optax.tree.norm(a_grads))
        return learner, info
