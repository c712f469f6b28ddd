"""The SUMO twin of ``MergeEnv``: SUMO moves the vehicles, zmerge_jax's own functions do everything else.

    twin = SumoMergeEnv(cfg, duration=60.0)
    obs, state = twin.reset(seed=1)
    obs, state, reward, done, info = twin.step(key, action)   # action: HybridAction of (N,) arrays
    twin.close()

Each step:
1. ``MergeEnv.act`` (the same profiler and decoding as the fast simulator) turns the agents' actions on
   the current snapshot into a ``VehicleControl``, applied with libsumo: an agent AV runs at
   ``speedMode`` 32 (``setSpeed`` applied exactly; ``setSpeed(-1)`` hands the speed back to IDM when it
   does not accelerate), at ``laneChangeMode`` 0 where the method lets the agent change lanes
   (``changeLaneRelative`` carried out without safety checks, and no lane changes of its own), and
   ``setMinGap`` for the gap action. An AV that stops being an agent (baseline-3 outside the merging zone)
   gets SUMO's default modes back.
2. ``simulationStep()``: SUMO moves, changes lanes, detects collisions (``--collision.action remove
   --collision.mingap-factor`` from the config) and inserts.
3. SUMO's vehicles are read into fixed slots (lane, lane position and speed by libsumo's getters, which
   cost less here than libsumo's subscriptions, BENCHMARKS.md): a vehicle keeps its slot while on the road,
   a slot freed in a step is not reused in that step (as in zmerge_jax), x = the edge's offset + the lane
   position of the front bumper, acceleration = (v - v_prev) / dt, 0 in the insertion step; departures,
   exits and collisions from SUMO's lists, and the vehicles loaded and departed per entry lane.
4. One compiled call does the rest on the device, from those arrays and the snapshot before the step that
   it holds (``_snapshot``): the fixed-slot ``SimState`` (``Simulator.state_from_arrays`` plus an ``active``
   mask), the step's ``StepEvents`` and ``Counters`` with the accounting of ``Simulator.step`` (merges, lane
   changes, stops; a ramp vehicle fails when it first stops on the acceleration lane or is removed by a
   collision before or in its merge step; it succeeds when it reaches lane 1 without having stopped), the
   insertion backlog (SUMO's pending vehicles per lane: loaded in, departed out), then
   ``MergeEnv.after_sim_step`` (the same rewards, dones, V2X channel and observation) and
   ``rollout.env_step_metrics`` (the same per-step metrics as the fast simulator's, the agents' sums included).
   Where every vehicle before and after the step is in the first 32 or 48 slots (``batching.view_tiers``),
   the sort and ``after_sim_step`` run on those (``batching.after_sim_step_on_view``: the same results).

Per step there are two compiled calls (the action's profiling and decoding with the check of the action's
kinds, or, with ``decider``, the policy and these as one program; then everything after SUMO's step) and a
handful of array transfers; libsumo's setters are called only where a control changes. Between the compiled
calls the ``EnvState`` stays on the device packed as one flat array per dtype (``Packing``: three arrays
where the state has 50 leaves, each output array of a compiled call costing about as much as a small
computation on this CPU), and the parameters are handed over packed too; ``state`` unpacks the state when it
is asked for, and ``on_state`` compiles a function of the state (a policy) that unpacks it inside. ``advance``
is ``step`` without building the unpacked state, the events and the info dict (``evaluate.run_seed``'s loop);
both give the same results.

There is no truncation: an evaluation is one run of the scenario's duration. libsumo holds one SUMO per
process; one ``SumoMergeEnv`` at a time in a process.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from zmerge_jax.accounting import ramp_events, stops
from zmerge_jax.actions import NUM_ACTIONS, PROFILER_REASONS, HybridAction, check_kinds
from zmerge_jax.config import Config
from zmerge_jax.batching import after_sim_step_on_view, view_tiers
from zmerge_jax.dynamics.neighbours import INACTIVE_KEY, sort_keys
from zmerge_jax.env import EnvState, MergeEnv
from zmerge_jax.rollout import env_step_metrics
from zmerge_jax.types import Counters, SimParams, SimState, StepEvents

from sumo_validate.network import AV_TYPE, Scenario, build_scenario
from sumo_validate.settings import SumoSettings, import_sumo

SUMO_DEFAULT_SPEED_MODE = 31         # all speed checks on (docs/sumo_reference.md)
SUMO_DEFAULT_LANE_CHANGE_MODE = 1621  # SUMO's default laneChangeMode
RELEASE_SPEED = -1.0                 # setSpeed(-1): the car-following model drives again
COUNTER_NAMES = tuple(f.name for f in dataclasses.fields(Counters))
FLOAT_FIELDS = ("x", "v", "accel", "min_gap")  # what the host reads or sets per slot, packed per dtype for the transfer
BOOL_FIELDS = ("active", "is_av", "from_ramp")
EVENT_FLAGS = ("inserted", "exited", "collided")  # the events SUMO reports; the others follow in the program


class TwinError(RuntimeError):
    """The SUMO run left what the twin can represent (more vehicles than slots, an unknown lane)."""


@dataclasses.dataclass(frozen=True)
class Packing:
    """A pytree of fixed structure as one flat array per dtype: ``pack`` and ``unpack`` (pure, for use inside
    ``jit``) copy the leaves' bits, nothing else, so a packed state gives the results of the state itself."""
    treedef: object
    shapes: tuple
    groups: tuple  # ((dtype, leaf indices), ...)

    @classmethod
    def of(cls, tree) -> "Packing":
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        dtypes = [jnp.dtype(leaf.dtype) for leaf in leaves]
        order = sorted(set(dtypes), key=str)
        return cls(treedef, tuple(tuple(leaf.shape) for leaf in leaves),
                   tuple((d, tuple(i for i, di in enumerate(dtypes) if di == d)) for d in order))

    def pack(self, tree) -> tuple:
        leaves = jax.tree_util.tree_leaves(tree)
        return tuple(jnp.concatenate([jnp.ravel(leaves[i]) for i in idx]) for _, idx in self.groups)

    def unpack(self, packed: tuple):
        leaves = [None] * len(self.shapes)
        for (_, idx), flat in zip(self.groups, packed):
            start = 0
            for i in idx:
                size = int(np.prod(self.shapes[i], dtype=np.int64))
                leaves[i] = flat[start:start + size].reshape(self.shapes[i])
                start += size
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


class Decision(NamedTuple):
    """A policy's action with its profiling and decoding on the same state (``SumoMergeEnv.decider``)."""
    action: HybridAction
    control: tuple  # ``SumoMergeEnv._act_step``'s packed outputs


def flow_of(vehicle_id: str) -> str:
    """SUMO names flow vehicles ``<flow id>.<n>``."""
    return vehicle_id.rsplit(".", 1)[0]


class SumoMergeEnv:
    """``MergeEnv``'s API on SUMO (module docstring). ``scenario`` may pass an already built ``Scenario``."""

    def __init__(self, cfg: Config, settings: SumoSettings = SumoSettings(), duration: float = 300.0,
                 scenario: Scenario | None = None):
        self.libsumo, _ = import_sumo()
        self.cfg, self.settings = cfg, settings
        self.env, self.params = MergeEnv.from_config(cfg)
        self.sim = self.env.sim
        self.num_slots, self.num_lanes = self.sim.num_slots, self.sim.num_lanes
        self.dt = cfg.sim.step_length
        self.scenario = scenario if scenario is not None else build_scenario(cfg, settings, duration)
        self.num_steps = int(round(self.scenario.duration / self.dt))
        self._from_sim = jax.jit(self.env.state_from_sim)
        self._build = jax.jit(self._build_state)
        # the compiled calls take the parameters packed too (one array instead of 56 leaves: about 0.01 ms less per
        # call to hand over, BENCHMARKS.md 2026-12-16 twin13)
        self._params_packing = Packing.of(self.params)
        self._packed_params = self._params_packing.pack(self.params)
        self._act = jax.jit(lambda pp, *a: self._act_step(self._params_packing.unpack(pp), *a))
        self._after = jax.jit(lambda key, pp, *a, view_slots=None: self._after_step(
            key, self._params_packing.unpack(pp), *a, view_slots=view_slots), static_argnames="view_slots")
        # the after-step program on the first slots where every vehicle is (no views with a lossy channel)
        self.view_tiers = () if self.env.lossy_v2x else view_tiers(self.sim)
        self._pack = jax.jit(lambda state: self._packing.pack(state))
        self._unpack = jax.jit(lambda packed: self._packing.unpack(packed))
        self._row_names: tuple = ()  # env_step_metrics' keys, in the order of the packed row
        self._running = False
        self._packing: Packing | None = None  # of the EnvState, set by the first reset
        self._packed: tuple | None = None     # the current EnvState, packed
        self._outcome_packing: Packing | None = None  # of the step's (reward, done, terms, events), set while tracing
        self._outcome: tuple | None = None    # the last step's, packed
        self._state: EnvState | None = None   # the same unpacked, once asked for

    # ----------------------------------------------------------------------------------------------
    def _build_state(self, params: SimParams, arrays: dict, backlog, step, next_id, counters: Counters,
                     sort_slots: int | None = None) -> SimState:
        """A SimState holding ``arrays`` (N,) slot by slot, inactive where ``arrays['active']`` is False;
        ``sort_slots``: every vehicle is in that many first slots, which are all that is sorted."""
        base = self.sim.state_from_arrays(params, arrays["x"], arrays["v"], arrays["lane"], is_av=arrays["is_av"],
                                          from_ramp=arrays["from_ramp"], min_gap=arrays["min_gap"],
                                          accel=arrays["accel"])
        active = arrays["active"]
        veh = base.vehicles.replace(active=active, vehicle_id=jnp.where(active, arrays["vehicle_id"], -1),
                                    stopped=arrays["stopped"], lane_changes=arrays["lane_changes"],
                                    depart_step=arrays["depart_step"])
        k = sort_slots or self.num_slots
        keys = jnp.concatenate([sort_keys(self.sim.layout, active[:k], veh.lane[:k], veh.x[:k]),
                                jnp.full((self.num_slots - k,), INACTIVE_KEY, jnp.int32)])
        return base.replace(vehicles=veh, sorted_keys=keys, backlog=backlog, step=step, next_id=next_id,
                            counters=counters)

    def _snapshot(self, params: SimParams, prev: SimState, read: dict, arrivals, departed, sort_slots=None):
        """The ``SimState`` after SUMO's step and its ``StepEvents``, from what was read (``read``: the slot arrays
        ``FLOAT_FIELDS``, ``BOOL_FIELDS``, ``EVENT_FLAGS`` and ``lane``; ``arrivals`` and ``departed`` (L,) per
        entry lane) and the snapshot before (``prev``), with ``Simulator.step``'s accounting
        (``zmerge_jax.accounting``, ``Counters.add``; module docstring, step 4): lane changes and stops of the
        vehicles that stayed; a slot filled in this step starts from zero, with the next vehicle ids in slot
        order; the backlog = loaded in, departed out."""
        pv, inserted, collided = prev.vehicles, read["inserted"], read["collided"]
        lane, x, v = read["lane"], read["x"], read["v"]
        stayed = read["active"] & ~inserted
        lane_change = jnp.where(stayed, jnp.clip(lane - pv.lane, -1, 1), 0).astype(jnp.int32)
        # movement comes before lane changes, so "on the acceleration lane after moving" is the lane before the
        # step; SUMO removes colliding vehicles at once
        stopped, newly_stopped = stops(params.road.merge_start, params.metrics.stop_speed, stayed, pv.lane, x, v,
                                       jnp.where(inserted, False, pv.stopped))
        merged, merge_success, ramp_failed = ramp_events(read["from_ramp"], pv.lane, lane, stayed, stopped,
                                                         newly_stopped, collided, jnp.zeros_like(collided))
        new_ids = prev.next_id + jnp.cumsum(inserted, dtype=jnp.int32) - 1  # departures take ids in slot order
        arrays = dict(read, stopped=stopped,
                      vehicle_id=jnp.where(inserted, new_ids, pv.vehicle_id),
                      lane_changes=jnp.where(inserted, 0, pv.lane_changes) + (lane_change != 0),
                      depart_step=jnp.where(inserted, prev.step, pv.depart_step))
        counters = prev.counters.add(inserted=inserted, exited=read["exited"], collided=collided, is_av=read["is_av"],
                                     from_ramp=read["from_ramp"], merged=merged, merge_success=merge_success,
                                     ramp_failed=ramp_failed, lane_change=lane_change)
        new_sim = self._build_state(params, arrays, prev.backlog + arrivals - departed, prev.step + 1,
                                    prev.next_id + jnp.sum(inserted, dtype=jnp.int32), counters, sort_slots)
        events = StepEvents(exited=read["exited"], collided=collided, merged=merged, merge_success=merge_success,
                            lane_change=lane_change, inserted=inserted, arrivals=arrivals)
        return new_sim, events

    def _act_step(self, params: SimParams, packed: tuple, action: HybridAction):
        """``MergeEnv.act`` packed for one transfer: (speed, min_gap) (2, N) float32, and one int32 array of the
        lane change, the checked kind (-1 for non-agents), the speed mask and the agents (N each), then the
        invalid counts (``PROFILER_REASONS``) and the number of agents whose kind is outside 0..4."""
        state = self._packing.unpack(packed)
        control, min_gap, kind, invalid = self.env.act(params, state, action)
        bad_kind = state.agents & ~jnp.isin(action.kind, jnp.arange(NUM_ACTIONS))  # as check_kinds, in the program
        ints = [control.lane_change, jnp.where(state.agents, kind, -1), control.speed_mask, state.agents,
                jnp.stack([invalid[k] for k in PROFILER_REASONS]), jnp.sum(bad_kind)[None]]
        return jnp.stack([control.speed, min_gap]), jnp.concatenate([a.astype(jnp.int32) for a in ints])

    def _int_sizes(self) -> tuple:
        """Sizes of the parts of ``_after``'s int32 input: the lanes (N), arrivals and departures per entry lane
        (L each) and the profiler's invalid counts."""
        return (self.num_slots, self.num_lanes, self.num_lanes, len(PROFILER_REASONS))

    def _after_step(self, key, params: SimParams, packed: tuple, floats, ints, flags, view_slots=None):
        """The snapshot (``_snapshot``) from what was read, packed (``FLOAT_FIELDS`` (4, N); the int32 parts of
        ``_int_sizes`` one after the other; ``BOOL_FIELDS`` then ``EVENT_FLAGS`` (6, N)), ``MergeEnv.after_sim_step``
        on it and its ``env_step_metrics`` packed as one float32 row. Returns the observation, the next state and
        the step's (reward, done, reward terms, events) packed (``Packing``) and the row. ``view_slots`` (static):
        every vehicle before and after the step is in that many first slots, the sort and
        ``MergeEnv.after_sim_step`` run on those (``batching.after_sim_step_on_view``: the same results)."""
        state = self._packing.unpack(packed)
        lane, arrivals, departed, invalid = jnp.split(ints, np.cumsum(self._int_sizes())[:-1])
        read = {**dict(zip(FLOAT_FIELDS, floats)), **dict(zip(BOOL_FIELDS + EVENT_FLAGS, flags)), "lane": lane}
        new_sim, events = self._snapshot(params, state.sim, read, arrivals, departed, view_slots)
        if view_slots:
            obs, next_state, reward, done, terms = after_sim_step_on_view(self.env, view_slots, key, params, state,
                                                                          new_sim, events)
        else:
            obs, next_state, reward, done, terms = self.env.after_sim_step(key, params, state, new_sim, events)
        info = dict(reward_terms=terms, invalid_actions=dict(zip(PROFILER_REASONS, invalid)), agents=state.agents,
                    events=events, sim_state=new_sim)
        row = env_step_metrics(self.env, params, state, reward, done, info)
        self._row_names = tuple(sorted(row))  # static: set while tracing
        self._outcome_packing = Packing.of((reward, done, terms, events))
        return (obs, self._packing.pack(next_state), self._outcome_packing.pack((reward, done, terms, events)),
                jnp.stack([row[k].astype(jnp.float32) for k in self._row_names]))

    @property
    def state(self) -> EnvState | None:
        """The current ``EnvState`` (after ``reset`` or the last step); None before the first ``reset``."""
        if self._state is None and self._packed is not None:
            self._state = self._unpack(self._packed)
        return self._state

    @property
    def packed_state(self) -> tuple | None:
        """The current ``EnvState`` packed (``Packing``): the argument of a function compiled by ``on_state``."""
        return self._packed

    def on_state(self, fn):
        """``fn(state, *args)`` compiled as ``g(packed_state, *args)``, the state unpacked inside the program
        (e.g. a policy: ``twin.on_state(lambda s, key, obs, params: policy(key, obs, s, params))``)."""
        return jax.jit(lambda packed, *args: fn(self._packing.unpack(packed), *args))

    # ----------------------------------------------------------------------------------------------
    def reset(self, seed: int = 0):
        """Start SUMO on the scenario with ``seed``; returns ``(obs (N, 42), EnvState)`` of the empty road."""
        self.close()
        self.libsumo.start(self.scenario.sumo_args(seed))
        self._running = True
        n = self.num_slots
        f32, i32 = np.zeros(n, np.float32), np.zeros(n, np.int32)
        # what the host keeps per slot (read from SUMO or set in it); the rest of the snapshot is the program's
        self._arrays = dict(active=np.zeros(n, bool), x=f32.copy(), v=f32.copy(), accel=f32.copy(), lane=i32.copy(),
                            is_av=np.zeros(n, bool), from_ramp=np.zeros(n, bool),
                            min_gap=np.full(n, self.cfg.driver.min_gap, np.float32))
        self._vid = [None] * n          # slot -> SUMO id
        self._slot = {}                 # SUMO id -> slot
        self._controlled = np.zeros(n, bool)  # modes set for an agent
        self._speed_set = np.zeros(n, bool)   # a speed commanded in the last step
        self._step, self.teleports = 0, 0
        empty = dict(self._arrays, vehicle_id=i32 - 1, stopped=np.zeros(n, bool), lane_changes=i32,
                     depart_step=i32)
        zero = np.int32(0)
        obs, state = self._from_sim(self.params, self._build(self.params, empty, np.zeros(self.num_lanes, np.int32),
                                                             zero, zero, Counters(*(zero,) * len(COUNTER_NAMES))))
        if self._packing is None:
            self._packing = Packing.of(state)
        self._packed, self._state = self._pack(state), state
        return obs, state

    def close(self) -> None:
        if self._running:
            self.libsumo.close()
            self._running = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def counters(self) -> dict:
        """The run's cumulative ``Counters`` (inserted, exited, collided, ramp_success, ...), as ints."""
        return {name: int(getattr(self.state.sim.counters, name)) for name in COUNTER_NAMES}

    @property
    def vehicle_ids(self) -> list:
        """SUMO id of each slot of the current state (None where empty)."""
        return list(self._vid)

    # ----------------------------------------------------------------------------------------------
    def step(self, key: jax.Array, action: HybridAction):
        """One SUMO step under ``action``; returns ``(obs, state, reward, done, info)`` like ``MergeEnv.step``.

        ``info``: ``reward_terms``, ``invalid_actions``, ``checked_kind``, ``agents``, ``events``,
        ``sim_state`` (the snapshot after the step), ``metrics`` (``rollout.env_step_metrics`` as a dict of
        floats: the fast simulator's per-step row, the agents' sums included), ``vehicle_ids`` (slot -> SUMO id
        before the step). ``checked_kind``, ``agents``, ``invalid_actions`` and ``events`` are NumPy arrays.
        """
        ids_before = list(self._vid)
        obs, info = self.advance(key, action)
        reward, done, terms = self.outcome()
        info.update(reward_terms=terms, sim_state=self.state.sim, vehicle_ids=ids_before, events=self.events(),
                    metrics=self.metrics(info.pop("metrics_row")))
        return obs, self.state, reward, done, info

    def outcome(self) -> tuple:
        """The last step's ``(reward, done, reward_terms)`` as NumPy arrays (``step`` returns them)."""
        return self._outcome_packing.unpack(jax.device_get(self._outcome))[:3]

    def events(self) -> StepEvents:
        """The last step's ``StepEvents`` as NumPy arrays (``step``'s ``info["events"]``)."""
        return self._outcome_packing.unpack(jax.device_get(self._outcome))[3]

    def metrics(self, row) -> dict:
        """``advance``'s ``info["metrics_row"]`` (or several stacked, (T, M)) as ``{name: float or (T,) array}``:
        ``rollout.env_step_metrics``, the fast simulator's per-step row."""
        row = np.asarray(row)
        return {name: (row[..., i].item() if row.ndim == 1 else row[:, i]) for i, name in enumerate(self._row_names)}

    def decider(self, policy):
        """``policy(key, obs, state, params) -> HybridAction`` compiled with the profiling and decoding of its action
        (``MergeEnv.act``) as one program, on the twin's parameters: ``g(packed_state, key, obs) -> Decision``;
        ``advance`` takes the ``Decision`` in place of the action and then makes no compiled call of its own before
        SUMO steps."""
        def decide(packed, key, obs, packed_params):
            params = self._params_packing.unpack(packed_params)
            action = policy(key, obs, self._packing.unpack(packed), params)
            return Decision(action, self._act_step(params, packed, action))
        compiled = jax.jit(decide)
        return lambda packed, key, obs: compiled(packed, key, obs, self._packed_params)

    def advance(self, key: jax.Array, action):
        """``step`` without unpacking what its caller may not need: ``(obs, info)``; ``action`` is a
        ``HybridAction`` or a ``Decision`` of ``decider``. The info has ``invalid_actions``, ``checked_kind``,
        ``agents`` and ``metrics_row``, the step's ``env_step_metrics`` as an (M,) array on the device (``metrics``
        names it); ``state``, ``packed_state``, ``outcome()`` and ``events()`` hold the rest. ``obs`` is ready
        when it returns (the step's compiled call has finished)."""
        if not self._running:
            raise TwinError("call reset() before step()")
        if isinstance(action, Decision):
            acted, action = action.control, action.action
        else:
            acted = self._act(self._packed_params, self._packed, action)
        # np.asarray, not jax.device_get: device_get's asynchronous copies hand each array to another thread
        # (about 0.08 ms per step here, BENCHMARKS.md 2026-12-16 twin13)
        (speed, min_gap), ints = (np.asarray(x) for x in acted)
        n = self.num_slots
        lane_change, checked, speed_mask, agents = ints[:4 * n].reshape(4, n)
        speed_mask, agents, invalid, bad_kinds = speed_mask != 0, agents != 0, ints[4 * n:-1], ints[-1]
        if bad_kinds:  # an agent's kind outside 0..4: check_kinds names it, before SUMO is touched
            check_kinds(np.asarray(action.kind), agents)
        self._apply(agents, speed, speed_mask, lane_change, min_gap)
        self.libsumo.simulationStep()
        a, (events, arrivals, departed, in_use) = self._arrays, self._read()
        flags = np.stack([a[k] for k in BOOL_FIELDS] + list(events))
        ints = np.concatenate([a["lane"], arrivals, departed, invalid]).astype(np.int32)
        used = np.flatnonzero(in_use)
        view = next((k for k in self.view_tiers if not used.size or used[-1] < k), None)
        obs, self._packed, self._outcome, row = self._after(key, self._packed_params, self._packed,
                                                            np.stack([a[k] for k in FLOAT_FIELDS]), ints, flags,
                                                            view_slots=view)
        self._state = None
        info = dict(invalid_actions=dict(zip(PROFILER_REASONS, invalid)), checked_kind=checked, agents=agents,
                    metrics_row=row)
        return jax.block_until_ready(obs), info

    def _apply(self, agents, speed, speed_mask, lane_change, min_gap) -> None:
        """The decoded control of the agents, in libsumo (module docstring, step 1): one setter call per change."""
        vehicle, s, vid = self.libsumo.vehicle, self.settings, self._vid
        released = self._controlled & ~agents  # no longer an agent: SUMO drives it as an HV again
        for slot in np.flatnonzero(released & self._speed_set):
            vehicle.setSpeed(vid[slot], RELEASE_SPEED)
        for slot in np.flatnonzero(released):
            vehicle.setSpeedMode(vid[slot], SUMO_DEFAULT_SPEED_MODE)
            vehicle.setLaneChangeMode(vid[slot], SUMO_DEFAULT_LANE_CHANGE_MODE)
        self._controlled &= agents
        self._speed_set &= agents
        for slot in np.flatnonzero(agents & ~self._controlled):
            vehicle.setSpeedMode(vid[slot], s.av_speed_mode)
            if self.env.spec.lateral_by_agent:
                vehicle.setLaneChangeMode(vid[slot], s.av_lane_change_mode)
        self._controlled |= agents
        commanded = agents & speed_mask
        for slot in np.flatnonzero(commanded):
            vehicle.setSpeed(vid[slot], float(speed[slot]))
        for slot in np.flatnonzero(agents & ~speed_mask & self._speed_set):
            vehicle.setSpeed(vid[slot], RELEASE_SPEED)
        self._speed_set = np.where(agents, commanded, self._speed_set)
        for slot in np.flatnonzero(agents & (lane_change != 0)):
            # relative, so that a vehicle crossing onto the next edge in this step still changes as decided
            vehicle.changeLaneRelative(vid[slot], int(lane_change[slot]), self.dt)
        gap_changed = agents & (min_gap != self._arrays["min_gap"])
        for slot in np.flatnonzero(gap_changed):
            vehicle.setMinGap(vid[slot], float(min_gap[slot]))
        self._arrays["min_gap"] = np.where(gap_changed, min_gap, self._arrays["min_gap"]).astype(np.float32)

    def _count_per_lane(self, vehicle_ids) -> np.ndarray:
        """(L,) flow vehicles per entry lane (vehicles added by hand, not from a flow, are not counted)."""
        counts = np.zeros(self.num_lanes, np.int32)
        for vid in vehicle_ids:
            lane = self.scenario.flow_lanes.get(flow_of(vid))
            if lane is not None:
                counts[lane] += 1
        return counts

    def _read(self) -> tuple:
        """SUMO after ``simulationStep`` -> the slot arrays and what SUMO reports of the step (module docstring,
        step 3): ``((inserted, exited, collided) (N,) each, arrivals (L,), departures (L,), the slots in use
        before or after the step (N,))``; the accounting is the after-step program's (``_snapshot``)."""
        ts, a = self.libsumo, self._arrays
        n, lane_map = self.num_slots, self.scenario.lane_map
        collided_ids = set(ts.simulation.getCollidingVehiclesIDList())
        gone_ids = set(ts.simulation.getArrivedIDList()) | collided_ids
        self.teleports += len(ts.simulation.getStartingTeleportIDList())

        exited = np.zeros(n, bool)
        collided = np.zeros(n, bool)
        for vid in gone_ids:
            slot = self._slot.pop(vid, None)
            if slot is None:
                continue
            collided[slot] = vid in collided_ids
            exited[slot] = not collided[slot]
            self._vid[slot] = None
            self._controlled[slot] = self._speed_set[slot] = False
        # a slot freed in this step is not reused before the next
        free, prev_v, in_use = ~a["active"], a["v"].copy(), a["active"].copy()
        a["active"] &= ~(exited | collided)

        inserted = np.zeros(n, bool)
        ids = ts.vehicle.getIDList()
        if ids:
            get = ts.vehicle
            lane_ids = [get.getLaneID(vid) for vid in ids]
            placed = [lane_map.get(lane_id) for lane_id in lane_ids]
            if None in placed:
                i = placed.index(None)
                raise TwinError(f"vehicle {ids[i]} is on lane {lane_ids[i]!r}, which is not part of the scenario")
            slots = [self._slot.get(vid) for vid in ids]
            new = [i for i, slot in enumerate(slots) if slot is None]
            free_slots = np.flatnonzero(free)
            if len(new) > free_slots.size:
                raise TwinError(f"more vehicles on the road than traffic.max_vehicles = {n} at step {self._step} "
                                f"({self._step * self.dt:.1f} s); raise it")
            for i, slot in zip(new, free_slots.tolist()):  # departures: a few per step at most
                vid = ids[i]
                slots[i], self._slot[vid], self._vid[slot] = slot, slot, vid
                inserted[slot] = True
                a["active"][slot], a["is_av"][slot] = True, ts.vehicle.getTypeID(vid) == AV_TYPE
                a["from_ramp"][slot] = placed[i][0] == 0
                a["min_gap"][slot] = self.cfg.driver.min_gap
            lane, offset = np.array(placed).T
            a["lane"][slots] = lane
            a["x"][slots] = offset + np.array([get.getLanePosition(vid) for vid in ids])
            a["v"][slots] = np.array([get.getSpeed(vid) for vid in ids])
        # acceleration = (v - v_prev) / dt, 0 in the insertion step, here in float32: the same division inside the
        # after-step program, fused there with the jerk's, rounded the jerk unlike the recorded results
        stayed = a["active"] & ~inserted
        a["accel"] = np.where(stayed, (a["v"] - prev_v) / self.dt, 0.0).astype(np.float32)
        self._step += 1
        # the insertion backlog (SUMO's pending vehicles per lane): loaded in, departed out
        return ((inserted, exited, collided), self._count_per_lane(ts.simulation.getLoadedIDList()),
                self._count_per_lane(ts.simulation.getDepartedIDList()), in_use | a["active"])
