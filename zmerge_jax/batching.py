"""The batching layer: a batch of roads stepped together, on compacted slot views where they have room.

``Simulator`` and ``MergeEnv`` are plain per-road functional environments (gymnax style: ``reset`` and
``step`` of one road, vmappable). This module is the one place that steps a *batch* of them: ``step_sims``
(the simulator alone) and ``step_envs`` (the multi-agent environment) give the same results as ``jax.vmap``
of their ``step``, computed on the first slots of each road (``compaction``: tiers of view sizes chosen per
step, a fallback on all slots) when the batch is large enough for that to pay. Its settings are the static
fields ``view_slots``, ``small_view_slots``, ``view_min_envs`` and ``large_share`` of ``Simulator``
(``sim.*`` in the configuration); ``view_slots=0`` steps every slot, as ``vmap`` does.

Users: ``rollout.scan_steps_envs``, ``rollout.scan_env_steps_envs`` (``rollout()``, ``ChunkedRollout``) and the
trainer's environment step.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from zmerge_jax import compaction
from zmerge_jax.actions import HybridAction
from zmerge_jax.env import EnvState, MergeEnv, road_sums
from zmerge_jax.simulator import Simulator
from zmerge_jax.types import SimParams, SimState, VehicleControl
from zmerge_jax.v2x import OBS_DIM


def view_tiers(sim: Simulator) -> tuple[int, ...]:
    """The view sizes that a batch step tries, smallest first (empty: views off)."""
    if not 0 < sim.view_slots < sim.num_slots:
        return ()
    return tuple(k for k in (sim.small_view_slots, sim.view_slots) if k)


def tiers_for(sim: Simulator, num_envs: int) -> tuple[int, ...]:
    """The view sizes tried on a batch of ``num_envs`` roads (none below ``view_min_envs``: the views would
    compile the step again for little gain)."""
    return view_tiers(sim) if num_envs >= sim.view_min_envs else ()


def view_of(sim: Simulator, view_slots: int) -> Simulator:
    """The simulator of a compacted view of ``view_slots`` slots, with ``sim``'s key layout."""
    return Simulator(num_slots=view_slots, num_lanes=sim.num_lanes, key_slots=sim.key_slots or sim.num_slots,
                     driver_model=sim.driver_model, depart_speed=sim.depart_speed,
                     accel_slots=sim.accel_slots, cap_av_accel=sim.cap_av_accel, no_pass_right=sim.no_pass_right)


def step_sims(sim: Simulator, keys: jax.Array, states: SimState, params: SimParams,
              control: VehicleControl | None = None, params_batched: bool = False, reduce=None):
    """``sim.step`` of a batch of roads (every leaf with a leading axis E; ``params`` too if ``params_batched``):
    the same results as ``jax.vmap(sim.step)``, on compacted slot views where the roads have room (with
    ``view_slots`` set and E >= ``view_min_envs``).

    ``reduce(params, state, new_state, events)``, if given, maps one road's step to values without a slot axis
    (sums over slots, e.g. ``metrics.step_metrics``), evaluated on the slots it was stepped on and returned as
    a third output."""
    def full_one(p, k, s, c):
        new, events = sim.step(k, s, p, c)
        return (new, events) if reduce is None else (new, events, reduce(p, s, new, events))

    def unview_one(p, args, out):
        s = args[1]
        return (compaction.state_unview(compaction.empty_after_step(s.vehicles), out[0]),
                compaction.events_unview(out[1], sim.num_slots), *out[2:])

    def tier(k_slots):
        view = view_of(sim, k_slots)

        def view_one(p, k, s, c):
            s_view = compaction.state_view(s, k_slots)
            new, events = view.step(k, s_view, p, compaction.view(c, k_slots))
            return (new, events) if reduce is None else (new, events, reduce(p, s_view, new, events))
        return k_slots, view_one, unview_one

    tiers = [tier(k) for k in tiers_for(sim, states.step.shape[0])]
    return compaction.step_batch(full_one, tiers, sim.num_lanes, sim.large_share, states.vehicles.active, params,
                                 params_batched, keys, states, control)


def step_envs(env: MergeEnv, keys: jax.Array, states: EnvState, actions: HybridAction, params: SimParams,
              params_batched: bool = False, reduce=None):
    """``env.step`` of a batch of environments (leading axis E on every leaf; on ``params`` too if
    ``params_batched``): the same results as ``jax.vmap(env.step)``, on compacted slot views where the
    environments have room (as ``step_sims``). A lossy V2X channel draws its losses per slot, so with
    ``v2x.packet_loss`` > 0 every environment steps all slots.

    ``reduce(params, state, (obs, next_state, reward, done, info))``, if given, maps one environment's
    step to per-environment values without a slot axis (sums over slots, e.g. ``rollout.env_step_metrics``);
    it is evaluated on the slots each environment was stepped on, and its values are returned as a
    sixth output. Outputs that only ``reduce`` reads are then never assembled on all slots.
    """
    sim = env.sim

    def full_one(p, k, s, a):
        out = env.step(k, s, a, p)
        return out if reduce is None else (out, reduce(p, s, out))

    def unview_one(p, args, out):
        s = args[1]
        return _step_unview(env, p, s, out) if reduce is None else (_step_unview(env, p, s, out[0]), out[1])

    def tier(k_slots):
        view_env = dataclasses.replace(env, sim=view_of(sim, k_slots))

        def view_one(p, k, s, a):
            s_view = _state_view(s, k_slots)
            out = view_env.step(k, s_view, compaction.view(a, k_slots), p)
            return out if reduce is None else (out, reduce(p, s_view, out))
        return k_slots, view_one, unview_one

    tiers = [] if env.lossy_v2x else [tier(k) for k in tiers_for(sim, keys.shape[0])]
    out = compaction.step_batch(full_one, tiers, sim.num_lanes, sim.large_share, states.sim.vehicles.active,
                                params, params_batched, keys, states, actions)
    return out if reduce is None else (*out[0], out[1])


def after_sim_step_on_view(env: MergeEnv, view_slots: int, key_channel: jax.Array, params: SimParams,
                           state: EnvState, new_sim: SimState, events):
    """``env.after_sim_step`` computed on the first ``view_slots`` slots, with its outputs on all slots: the same
    results as on all slots when every vehicle of ``state`` and of ``new_sim`` is in those slots and the V2X
    channel is lossless (``env.lossy_v2x`` False). Past the view: what ``after_sim_step`` gives slots that are
    empty before and after the step (no observation, reward or neighbours; the channel's delivery), and
    ``new_sim``'s own slots (the SUMO twin, which builds its snapshot itself). The road's float sums
    (``env.road_sums``) are taken over all slots: over the view they round differently."""
    if env.lossy_v2x:
        raise ValueError("a lossy V2X channel draws its losses per slot: step it on all slots")
    n = env.sim.num_slots
    view_env = dataclasses.replace(env, sim=view_of(env.sim, view_slots))
    obs, part, reward, done, terms = view_env.after_sim_step(
        key_channel, params, _state_view(state, view_slots), compaction.state_view(new_sim, view_slots),
        compaction.view(events, view_slots), road=road_sums(params, new_sim.vehicles, env.sim.num_lanes))
    _, fresh = env.reset(None, params)
    ch = part.channel
    received = _received_on_all_slots(ch, state.channel.received)
    put = compaction.put_back
    next_state = put(fresh.replace(sim=new_sim, channel=ch.replace(received=received)), part.replace(sim=new_sim))
    zeros = jnp.zeros((n,), reward.dtype)
    return (put(jnp.zeros((n, OBS_DIM), jnp.float32), obs), next_state, put(zeros, reward),
            put(jnp.zeros((n,), bool), done), {k: put(jnp.zeros((n,), v.dtype), v) for k, v in terms.items()})


def _received_on_all_slots(channel_after, received_before):
    """The channel's ``received`` on all slots after a step computed on a view: the step's delivery (the newest
    history entry, where fresh) reaches the slots past the view too (a lossless channel, as on views)."""
    return jnp.where(channel_after.fresh[-1], channel_after.history[-1][None, :], received_before)


def _state_view(state: EnvState, k: int) -> EnvState:
    """``state`` on its first ``k`` slots (``compaction``): every vehicle and neighbour is there."""
    return state.replace(sim=compaction.state_view(state.sim, k),
                         channel=state.channel.replace(received=state.channel.received[:k]),
                         agents=state.agents[:k], neighbours=compaction.view(state.neighbours, k))


def _step_unview(env: MergeEnv, params: SimParams, before: EnvState, out):
    """The outputs of ``env.step`` on all slots from those on a view: past the view, what ``step`` leaves in
    slots that are empty before and after it (or, after an auto-reset, the fresh episode's)."""
    obs, state, reward, done, info = out
    n = env.sim.num_slots
    _, fresh = env.reset(None, params)
    stepped = compaction.empty_after_step(before.sim.vehicles)
    ch = state.channel
    received = _received_on_all_slots(ch, before.channel.received)
    truncated = info["truncated"]

    def pick(after_reset, after_step):
        return jax.tree.map(lambda r, s: jax.lax.select(truncated, r, s), after_reset, after_step)

    put = compaction.put_back
    new_state = put(fresh.replace(channel=fresh.channel.replace(received=pick(fresh.channel.received, received))),
                    state.replace(sim=compaction.state_unview(pick(fresh.sim.vehicles, stepped), state.sim)))
    zeros_obs = jnp.zeros((n, OBS_DIM), jnp.float32)
    base_info = dict(final_obs=zeros_obs, truncated=truncated, invalid_actions=info["invalid_actions"],
                     reward_terms={k: jnp.zeros((n,), v.dtype) for k, v in info["reward_terms"].items()},
                     checked_kind=jnp.full((n,), -1, jnp.int32), agents=jnp.zeros((n,), bool),
                     vehicle_id=before.sim.vehicles.vehicle_id)
    info_out = put(base_info, {k: info[k] for k in base_info})
    info_out.update(events=compaction.events_unview(info["events"], n),
                    sim_state=compaction.state_unview(stepped, info["sim_state"]))
    return (put(zeros_obs, obs), new_state, put(jnp.zeros((n,), reward.dtype), reward),
            put(jnp.zeros((n,), bool), done), info_out)
