"""The multi-agent environment (MA-POMDP of the paper): functional API in the style of gymnax/JaxMARL.

    env = MergeEnv.from_config(cfg)
    obs, state = env.reset(key, params)
    obs, state, reward, done, info = env.step(key, state, action, params)

Agents are the vehicle slots: ``state.agents`` (N,) marks the active AVs the method controls (for
baseline-3 only those in the merging zone). ``obs`` is (N, 42) (``v2x.observe``), ``action`` a
``HybridAction`` of (N,) arrays, ``reward`` (N,) (zero for non-agents), ``done`` (N,) True for an agent
whose vehicle exited or collided in this step (or, for baseline-3, left the merging zone): its slot is free afterwards and is never reused in the
same step, so a reused slot never links two vehicles (``info["vehicle_id"]`` also tells them apart).
After ``env.episode_steps`` steps the episode is truncated: ``info["truncated"]`` is True, the returned
``obs``/``state`` are those of a fresh episode and ``info["final_obs"]`` keeps the last observation of
the old one for bootstrapping. Everything jits and vmaps over environments and over ``params``.
A batch of environments on compacted slot views: ``zmerge_jax.batching.step_envs`` (same results as vmap).
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from zmerge_jax.actions import AgentLimits, HybridAction, check_kinds, decode, profile
from zmerge_jax.config import Config
from zmerge_jax.methods import MethodSpec, method_spec
from zmerge_jax.metrics import queue_lengths
from zmerge_jax.rewards import RewardInputs, compute_reward
from zmerge_jax.simulator import Simulator
from zmerge_jax.types import SimParams, SimState, VehicleState, make_params
from zmerge_jax.dynamics.gather import take
from zmerge_jax.dynamics.neighbours import Neighbour
from zmerge_jax.v2x import OBS_DIM, V2XChannel, neighbour_slots, observe, rsu_numbers


@struct.dataclass
class EnvState:
    sim: SimState
    channel: V2XChannel
    agents: jax.Array        # (N,) bool, slots the method controls in the current observation
    episode_step: jax.Array  # () int32
    neighbours: tuple        # 6 x Neighbour of (N,): the observation's V2V neighbours (v2x.NEIGHBOUR_ORDER)


@dataclass(frozen=True)
class MergeEnv:
    sim: Simulator
    spec: MethodSpec
    limits: AgentLimits
    episode_steps: int
    rsu_period_steps: int
    latency_steps: int
    lossy_v2x: bool = True  # static: draw packet losses (False when the configured loss is 0)
    jerk_reward: bool = False  # static: reward.comfort_jerk > 0 compiles the comfort term's jerk part in

    @classmethod
    def from_config(cls, cfg: Config) -> tuple["MergeEnv", SimParams]:
        sim, params = Simulator.from_config(cfg)
        a = cfg.agent
        env = cls(sim=sim, spec=method_spec(cfg.env.method),
                  limits=AgentLimits(a.accel_min, a.accel_max, a.gap_min, a.gap_max, a.shield, a.jerk_limit),
                  episode_steps=cfg.env.episode_steps, rsu_period_steps=cfg.v2x.rsu_period_steps,
                  latency_steps=cfg.v2x.latency_steps, lossy_v2x=cfg.v2x.packet_loss > 0,
                  jerk_reward=cfg.reward.comfort_jerk > 0)
        return env, make_params(cfg)

    @property
    def num_agents(self) -> int:
        return self.sim.num_slots

    def agent_mask(self, params: SimParams, veh: VehicleState):
        """(N,) active AVs that the method controls here."""
        road = params.road
        in_region = ~jnp.bool_(self.spec.merging_zone_only) | (
            (veh.x >= road.merge_start) & (veh.x <= road.accel_lane_end))
        return veh.active & veh.is_av & jnp.bool_(self.spec.has_agents) & in_region

    def action_mask(self, state: EnvState):
        """(N, 5) bool: the discrete actions each agent may choose (method mask; False for non-agents)."""
        return state.agents[:, None] & self.spec.action_mask[None, :]

    def observe(self, params: SimParams, sim_state: SimState, channel: V2XChannel, neighbours=None):
        return observe(params, self.sim.layout, sim_state.vehicles, sim_state.sorted_keys, channel.received,
                       self.spec.rsu_visible, neighbours)

    # ----------------------------------------------------------------------------------------------
    def reset(self, key: jax.Array, params: SimParams):
        """An empty road. Built without sorts or searches (it is evaluated in every step for the auto-reset)."""
        sim_state = self.sim.reset(key, params)
        rsu = rsu_numbers(params, sim_state.vehicles, self.sim.num_lanes)
        channel = V2XChannel.init(rsu, self.sim.num_slots, self.latency_steps)
        none = Neighbour(jnp.full((self.sim.num_slots,), -1, jnp.int32), jnp.zeros((self.sim.num_slots,), bool))
        state = EnvState(sim=sim_state, channel=channel, agents=jnp.zeros((self.sim.num_slots,), bool),
                         episode_step=jnp.zeros((), jnp.int32), neighbours=(none,) * 6)
        return jnp.zeros((self.sim.num_slots, OBS_DIM), jnp.float32), state

    def state_from_sim(self, params: SimParams, sim_state: SimState, channel: V2XChannel | None = None,
                       episode_step=0):
        """(obs, EnvState) around a given simulator state (hand-built scenarios, SUMO snapshots).

        Without ``channel`` every vehicle has just received the RSU numbers of ``sim_state``.
        """
        veh = sim_state.vehicles
        if channel is None:
            channel = V2XChannel.init(rsu_numbers(params, veh, self.sim.num_lanes), self.sim.num_slots,
                                      self.latency_steps)
        neighbours = neighbour_slots(self.sim.layout, veh, sim_state.sorted_keys)
        state = EnvState(sim=sim_state, channel=channel, agents=self.agent_mask(params, veh),
                         episode_step=jnp.asarray(episode_step, jnp.int32), neighbours=neighbours)
        return self.observe(params, sim_state, channel, neighbours), state

    def act(self, params: SimParams, state: EnvState, action: HybridAction):
        """Profile and decode ``action`` on ``state``: (VehicleControl, new min_gap (N,), checked kind, invalid counts).

        The first half of ``step``; the SUMO twin calls it too and applies the control with libsumo. An agent's
        kind outside 0..4 raises ``ValueError`` when the arrays are concrete (``actions.check_kinds``).
        """
        check_kinds(action.kind, state.agents)
        veh = state.sim.vehicles
        kind, invalid = profile(params, self.sim.layout, veh, state.sim.sorted_keys, action, state.agents, self.spec,
                                state.neighbours, self.limits.shield)
        control, min_gap = decode(params, veh, kind, action, state.agents, self.spec, self.limits,
                                  state.neighbours[0])
        return control, min_gap, kind, invalid

    def after_sim_step(self, key_channel: jax.Array, params: SimParams, state: EnvState, new_sim: SimState, events,
                       road=None):
        """Rewards, dones and the next observation once the simulator has moved from ``state.sim`` to ``new_sim``.

        The second half of ``step`` (before truncation); the SUMO twin calls it on its SUMO snapshots, whose
        slots must be those of ``state`` for the vehicles present in both. Returns
        ``(obs, next_state, reward, done, reward_terms)``. ``road``: ``road_sums`` of ``new_sim``'s vehicles
        when the caller has them (computed on all slots where this runs on a view, ``batching``: a float sum
        over fewer slots may round differently).
        """
        agents = state.agents
        neighbours = neighbour_slots(self.sim.layout, new_sim.vehicles, new_sim.sorted_keys)
        reward, terms = self._reward(params, new_sim, events, neighbours[0], neighbours[1],
                                     None if road is None else road[1],
                                     prev_accel=state.sim.vehicles.accel if self.jerk_reward else None)
        reward = jnp.where(agents, reward, 0.0)
        terms = {k: jnp.where(agents, v, 0.0) for k, v in terms.items()}
        # An agent's episode ends when its vehicle exits or collides, or (baseline-3) leaves the zone where it acts.
        left_region = agents & new_sim.vehicles.active & ~self.agent_mask(params, new_sim.vehicles)
        done = agents & (events.exited | events.collided | left_region)

        new_veh = new_sim.vehicles
        rsu = rsu_numbers(params, new_veh, self.sim.num_lanes) if road is None else road[0]
        channel = state.channel.update(key_channel, params, rsu, new_sim.step, self.rsu_period_steps,
                                       events.inserted, self.lossy_v2x)
        obs = self.observe(params, new_sim, channel, neighbours)
        next_state = EnvState(sim=new_sim, channel=channel, agents=self.agent_mask(params, new_veh),
                              episode_step=state.episode_step + 1, neighbours=neighbours)
        return obs, next_state, reward, done, terms

    def step(self, key: jax.Array, state: EnvState, action: HybridAction, params: SimParams):
        key_sim, key_channel, key_reset = jax.random.split(key, 3)
        sim_state, agents = state.sim, state.agents
        veh = sim_state.vehicles

        control, min_gap, kind, invalid = self.act(params, state, action)
        sim_state = sim_state.replace(vehicles=veh.replace(min_gap=min_gap))
        new_sim, events = self.sim.step(key_sim, sim_state, params, control)
        obs, next_state, reward, done, terms = self.after_sim_step(key_channel, params, state, new_sim, events)

        truncated = next_state.episode_step >= self.episode_steps
        obs_reset, state_reset = self.reset(key_reset, params)
        next_state = jax.tree.map(lambda r, s: jax.lax.select(truncated, r, s), state_reset, next_state)
        obs_out = jax.lax.select(truncated, obs_reset, obs)
        info = dict(
            final_obs=obs, truncated=truncated, reward_terms=terms, invalid_actions=invalid,
            checked_kind=jnp.where(agents, kind, -1), agents=agents, vehicle_id=veh.vehicle_id, events=events,
            sim_state=new_sim,  # the simulator right after the step, before any auto-reset
        )
        return obs_out, next_state, reward, done, info

    def _reward(self, params: SimParams, sim_state: SimState, events, lead, foll, mean_speed=None, prev_accel=None):
        """Rewards on the state after the step; ``lead``/``foll`` are its own-lane neighbours, ``mean_speed`` the
        road's (``road_mean_speed``, computed here if None), ``prev_accel`` the slots' acceleration of the step
        before (the jerk of ``reward.comfort_jerk``; an agent's slot holds its own vehicle in both states)."""
        veh = sim_state.vehicles
        d = params.driver
        li, fi = jnp.maximum(lead.slot, 0), jnp.maximum(foll.slot, 0)
        leader_gap = take(veh.x, li) - d.length - veh.x
        follower_gap = veh.x - d.length - take(veh.x, fi)
        changed = events.lane_change != 0
        lateral = jnp.minimum(jnp.where(lead.exists, leader_gap, jnp.inf), jnp.where(foll.exists, follower_gap, jnp.inf))
        if mean_speed is None:
            mean_speed = road_mean_speed(params, veh)
        q_acc, q_pre, _ = queue_lengths(params, veh, self.sim.num_lanes)
        inputs = RewardInputs(
            v=veh.v, accel=veh.accel, x=veh.x, lane=veh.lane, collided=events.collided, changed_lane=changed,
            leader_gap=leader_gap, leader_speed=take(veh.v, li), has_leader=lead.exists,
            lateral_gap=jnp.where(changed, lateral, jnp.inf), mean_speed=mean_speed,
            queue_premerge=q_pre.astype(jnp.float32), queue_accel=q_acc.astype(jnp.float32),
            prev_accel=prev_accel, step_length=params.sim.step_length)
        return compute_reward(params.reward, params.road, inputs)


def road_mean_speed(params: SimParams, veh: VehicleState):
    """() mean speed of the vehicles on the road (the speed limit on an empty road)."""
    n_active = jnp.sum(veh.active)
    return jnp.where(n_active > 0, jnp.sum(jnp.where(veh.active, veh.v, 0.0)) / jnp.maximum(n_active, 1),
                     params.road.speed_limit)


def road_sums(params: SimParams, veh: VehicleState, num_lanes: int):
    """The float sums over the road that ``after_sim_step`` uses: ``(RSU numbers (8,), road_mean_speed)``."""
    return rsu_numbers(params, veh, num_lanes), road_mean_speed(params, veh)
