"""A PettingZoo ``ParallelEnv`` face of the SUMO twin, so that other RL libraries can use the scenario.

    from sumo_validate.pettingzoo_env import parallel_env
    env = parallel_env(cfg, duration=60.0)
    observations, infos = env.reset(seed=1)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
    env.close()

Agents are the SUMO ids of the AVs that the configured method controls; they come and go with traffic
(``possible_agents`` lists the ones seen so far). An observation is the 42-number ``float32`` vector of
``zmerge_jax.v2x``; an action is ``(kind, [accel m/s^2, gap m])`` with kind in 0..4 (left, right,
accelerate, gap, keep); an agent without an action keeps. ``terminations`` is True when the vehicle exited,
collided or (baseline-3) left the merging zone; ``truncations`` is True for every agent at the end of the
duration. ``infos[agent]`` holds the raw reward terms. Needs the optional dependency:
``pip install -e '.[pettingzoo]'``.
"""
from __future__ import annotations

import numpy as np

from zmerge_jax.config import Config
from zmerge_jax.methods import KEEP
from zmerge_jax.v2x import OBS_DIM

from sumo_validate.settings import SumoSettings

PETTINGZOO_HINT = "the PettingZoo face needs pettingzoo: pip install -e '.[pettingzoo]'"


def _import_pettingzoo():
    try:
        from gymnasium import spaces
        from pettingzoo import ParallelEnv
    except ImportError as err:
        raise ImportError(f"{PETTINGZOO_HINT} ({err})") from None
    return ParallelEnv, spaces


def parallel_env(cfg: Config, settings: SumoSettings = SumoSettings(), duration: float = 300.0):
    """A ``ParallelEnv`` on a new ``SumoMergeEnv`` (module docstring)."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.actions import HybridAction, check_kinds
    from sumo_validate.env import SumoMergeEnv

    ParallelEnv, spaces = _import_pettingzoo()
    limits = cfg.agent

    class SumoMergeParallelEnv(ParallelEnv):
        metadata = {"name": "zmerge_sumo_merge_v0", "render_modes": []}

        def __init__(self):
            self.twin = SumoMergeEnv(cfg, settings, duration)
            self.possible_agents, self.agents = [], []
            self._observation_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
            self._action_space = spaces.Tuple((
                spaces.Discrete(5),
                spaces.Box(np.array([limits.accel_min, limits.gap_min], np.float32),
                           np.array([limits.accel_max, limits.gap_max], np.float32), dtype=np.float32)))
            self._key = jax.random.PRNGKey(0)

        def observation_space(self, agent):
            return self._observation_space

        def action_space(self, agent):
            return self._action_space

        def _agents_of(self, state):
            ids = self.twin.vehicle_ids
            return [ids[i] for i in np.flatnonzero(np.asarray(state.agents))]

        def _observations(self, obs, agents):
            obs, slot = np.asarray(obs), {vid: i for i, vid in enumerate(self.twin.vehicle_ids) if vid is not None}
            return {a: obs[slot[a]].astype(np.float32) for a in agents}

        def _seen(self, agents):
            known = set(self.possible_agents)
            self.possible_agents += [a for a in agents if a not in known]

        def reset(self, seed=None, options=None):
            seed = 0 if seed is None else int(seed)
            self._key = jax.random.PRNGKey(seed)
            self._steps = 0
            obs, state = self.twin.reset(seed)
            self.possible_agents = []
            self.agents = self._agents_of(state)
            self._seen(self.agents)
            return self._observations(obs, self.agents), {a: {} for a in self.agents}

        def step(self, actions):
            n = self.twin.num_slots
            kind, accel, gap = np.full(n, KEEP, np.int32), np.zeros(n, np.float32), np.full(n, limits.gap_min, np.float32)
            slot = {vid: i for i, vid in enumerate(self.twin.vehicle_ids) if vid is not None}
            for agent, (k, params) in actions.items():
                check_kinds(k, where=f"the action kind of agent {agent!r}")
                if agent in slot:
                    kind[slot[agent]], accel[slot[agent]], gap[slot[agent]] = int(k), params[0], params[1]
            before = list(self.agents)
            slot_before = {a: slot[a] for a in before}
            self._key, key = jax.random.split(self._key)
            obs, state, reward, done, info = self.twin.step(
                key, HybridAction(jnp.asarray(kind), jnp.asarray(accel), jnp.asarray(gap)))
            self._steps += 1
            truncated = self._steps >= self.twin.num_steps
            reward, done = np.asarray(reward), np.asarray(done)
            terms = {k: np.asarray(v) for k, v in info["reward_terms"].items()}
            ended = {a for a in before if done[slot_before[a]]}
            now = self._agents_of(state)
            live = [a for a in now if a not in ended]
            everyone = before + [a for a in live if a not in slot_before]
            observations = self._observations(obs, live)
            for a in ended:  # a vehicle that is gone keeps its last observation slot's zeros
                observations[a] = np.zeros(OBS_DIM, np.float32)
            rewards = {a: float(reward[slot_before[a]]) if a in slot_before else 0.0 for a in everyone}
            terminations = {a: a in ended for a in everyone}
            truncations = {a: truncated and a not in ended for a in everyone}
            infos = {a: {k: float(v[slot_before[a]]) for k, v in terms.items()} if a in slot_before else {}
                     for a in everyone}
            self.agents = [] if truncated else live
            self._seen(live)
            return observations, rewards, terminations, truncations, infos

        def close(self):
            self.twin.close()

    return SumoMergeParallelEnv()
