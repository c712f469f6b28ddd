"""The paper's six reward terms, one definition for the JAX environment and the SUMO twin.

Both fill the same ``RewardInputs`` arrays (fixed vehicle slots, shape ``(N,)``, plus three
segment-wide scalars) and call ``compute_reward``. Every function is a pure, elementwise ``jnp``
function with no Python control flow on traced values, so it jits and vmaps (over environments,
and over the reward parameters like any other parameter pytree). Terms are computed for every slot;
masking inactive slots or human-driven vehicles is the caller's job.

Definitions (Z-Merge paper, "Reward Function"; the choices that resolve what the paper leaves open
are marked *choice*):

- efficiency = e_g + e_l with v_M = ``road.speed_limit`` and v_m = ``reward.speed_min``:
  e_g = -|mean_speed - v_M| / (v_M - v_m), the same for every agent;
  e_l = -|v - v_M| / (v_M - v_m).
  *choice*: the paper's "minimum/maximum average speed of the segment" are taken as the fixed
  bounds v_m, v_M (not running statistics), so e_g and e_l share one scale. A speed above the limit
  is penalised like one below it (the absolute value), so the term can fall below -1 there.
  *choice*: v_M - v_m is floored at ``_EPS`` so a degenerate configuration stays finite.
- safety, first match wins:
  -1 if the vehicle was removed by a collision in this step (whatever its TTC or lateral gap);
  -exp(-TTC) if TTC <= ``ttc_threshold``, with TTC = leader_gap / (v - leader_speed) only where
  ``has_leader`` and v > leader_speed, else TTC = inf (no penalty; also for equal speeds);
  *choice*: a gap <= 0 to a closing leader counts as TTC = 0 (penalty -1); a gap <= 0 to a leader
  that is not closing in gives no TTC penalty (the paper's TTC is infinite then);
  -``lateral_threshold`` / max(lateral_gap, ``lateral_min``) if lateral_gap <= ``lateral_threshold``;
  *choice*: the paper's lateral distance D is the smaller of the bumper gaps to the new leader and
  from the new follower in the target lane, measured after a lane change; the inputs carry +inf when
  the vehicle did not change lane or has no such neighbour, so the term only acts on lane-change
  steps; D is floored at ``lateral_min`` so the penalty stays bounded (-threshold / lateral_min at
  worst) instead of diverging at D -> 0;
  0 otherwise.
- comfort = -(|a| - ``comfort_accel``) / |a| if |a| > ``comfort_accel``, else 0 (in [-1, 0)); with
  ``comfort_jerk`` > 0 (not the paper's: off by default) plus the same of the jerk, -(|j| - ``comfort_jerk``) / |j|
  above ``comfort_jerk``, j = (a - a of the step before) / dt.
- queue = -log10(1 + Q_pre + Q_acc), the same for every agent.
  *choice*: the paper's -log10(Q) is undefined at Q = 0 and positive below Q = 1; the shift by 1
  makes an empty road exactly 0 and the penalty monotone in the queue.
- deadlock, on the acceleration lane only (lane 0 and ``merge_start`` <= x <= ``accel_lane_end``;
  the on-ramp upstream of the merging point is not part of it): with the lane length
  L = accel_lane_end - merge_start and the position along it s = x - merge_start,
  -exp(-(s - L)^2 / (10 L)); 0 elsewhere.
  *choice*: the paper's x is measured from the start of the acceleration lane (the merging point),
  so the penalty is -1 at the dead end and -exp(-L/10) at the merging point.
- lane_change = -1 if the vehicle changed lane in this step, else 0.

The total is the paper's squashed weighted sum, sum_k w_k tanh(r_k), with the weights
``w_efficiency, w_safety, w_comfort, w_queue, w_deadlock, w_lane_change`` of ``RewardParams``, minus the
optional ``collision_penalty`` in a collision step (``compute_reward``).

Every division and exponential is guarded with ``jnp.where`` on the safe branch (zero accel, equal
speeds, infinite lateral gaps, missing leaders), so values and gradients stay finite.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from zmerge_jax.types import RewardParams, RoadParams

TERMS = ("efficiency", "safety", "comfort", "queue", "deadlock", "lane_change")

_EPS = 1e-6  # floor of denominators that only degenerate parameters can make zero


class RewardInputs(NamedTuple):
    """What the rewards need from one step; every field (N,) over vehicle slots unless noted."""

    v: jax.Array              # (N,) m/s, speed after the step
    accel: jax.Array          # (N,) m/s^2, realised acceleration in the step
    x: jax.Array              # (N,) m, front position after the step
    lane: jax.Array           # (N,) int32 lane after the step (0 = ramp/acceleration lane)
    collided: jax.Array       # (N,) bool, removed by a collision in this step
    changed_lane: jax.Array   # (N,) bool, changed lane in this step
    leader_gap: jax.Array     # (N,) m, bumper gap to the own-lane leader after the step
    leader_speed: jax.Array   # (N,) m/s
    has_leader: jax.Array     # (N,) bool
    lateral_gap: jax.Array    # (N,) m, after a lane change: min(gap to new leader, gap from new follower); +inf when none / not changing
    mean_speed: jax.Array     # () m/s, mean speed of all vehicles on the segment
    queue_premerge: jax.Array  # () vehicles, mainline queue in the pre-merging zone
    queue_accel: jax.Array    # () vehicles, queue on the acceleration lane
    prev_accel: jax.Array | None = None  # (N,) m/s^2, realised in the step before (for the jerk; None: no jerk term)
    step_length: float | jax.Array = 1.0  # () s, the step (jerk = (accel - prev_accel) / step_length)


def _efficiency_reward(p: RewardParams, road: RoadParams, v: jax.Array, mean_speed: jax.Array) -> jax.Array:
    """e_g + e_l: (N,) from speeds v (N,) m/s and the segment mean speed () m/s."""
    v_max = road.speed_limit
    speed_range = jnp.maximum(v_max - p.speed_min, _EPS)
    global_eff = -jnp.abs(mean_speed - v_max) / speed_range
    local_eff = -jnp.abs(v - v_max) / speed_range
    return global_eff + local_eff


def _time_to_collision(v: jax.Array, leader_gap: jax.Array, leader_speed: jax.Array,
                      has_leader: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(TTC (N,) s, closing (N,) bool); TTC is only meaningful where ``closing`` (finite there).

    Where the vehicle is not closing in on a leader the returned TTC is a finite placeholder (0);
    callers must gate on ``closing`` (the paper's TTC is infinite there).
    """
    closing_speed = v - leader_speed
    closing = has_leader & (closing_speed > 0.0)
    gap = jnp.where(closing, jnp.maximum(leader_gap, 0.0), 0.0)  # a gap <= 0 is TTC 0
    ttc = gap / jnp.where(closing, closing_speed, 1.0)
    return ttc, closing


def _safety_reward(p: RewardParams, inp: RewardInputs) -> jax.Array:
    """(N,) in [-max(1, threshold / lateral_min), 0]: collision, then TTC, then lateral gap."""
    collided = jnp.asarray(inp.collided, bool)
    ttc, closing = _time_to_collision(inp.v, inp.leader_gap, inp.leader_speed, jnp.asarray(inp.has_leader, bool))
    ttc_penalised = closing & (ttc <= p.ttc_threshold)
    ttc_penalty = -jnp.exp(-jnp.where(ttc_penalised, ttc, 0.0))

    lateral_penalised = inp.lateral_gap <= p.lateral_threshold  # False for +inf (no lane change)
    lateral_gap = jnp.where(lateral_penalised, inp.lateral_gap, p.lateral_threshold)
    lateral_penalty = -p.lateral_threshold / jnp.maximum(lateral_gap, p.lateral_min)

    return jnp.where(collided, -1.0,
                     jnp.where(ttc_penalised, ttc_penalty,
                               jnp.where(lateral_penalised, lateral_penalty, 0.0)))


def _above(value: jax.Array, threshold) -> jax.Array:
    """(N,) in (-1, 0]: -(|value| - threshold) / |value| where |value| > threshold, else 0."""
    abs_value = jnp.abs(value)
    penalised = abs_value > threshold
    safe_abs = jnp.where(penalised, abs_value, 1.0)
    return jnp.where(penalised, -(safe_abs - threshold) / safe_abs, 0.0)


def _comfort_reward(p: RewardParams, inp: RewardInputs) -> jax.Array:
    """(N,) in (-1, 0]: -(|a| - a_max) / |a| above the comfort threshold a_max; with ``comfort_jerk`` > 0 and a
    ``prev_accel``, plus the same of the jerk above ``comfort_jerk`` (then in (-2, 0])."""
    comfort = _above(inp.accel, p.comfort_accel)
    if inp.prev_accel is None:
        return comfort
    jerk = (inp.accel - inp.prev_accel) / inp.step_length
    return comfort + jnp.where(p.comfort_jerk > 0.0, _above(jerk, p.comfort_jerk), 0.0)


def _queue_reward(queue_premerge: jax.Array, queue_accel: jax.Array) -> jax.Array:
    """() -log10(1 + Q_pre + Q_acc) from the two queue lengths () in vehicles; 0 for no queue."""
    queue = jnp.maximum(jnp.asarray(queue_premerge, jnp.float32) + jnp.asarray(queue_accel, jnp.float32), 0.0)
    return -jnp.log10(1.0 + queue)


def _deadlock_reward(road: RoadParams, x: jax.Array, lane: jax.Array) -> jax.Array:
    """(N,) in [-1, 0]: -exp(-(s - L)^2 / (10 L)) on the acceleration lane; x (N,) m, lane (N,) int."""
    lane_length = jnp.maximum(road.accel_lane_end - road.merge_start, _EPS)
    s = x - road.merge_start
    on_accel_lane = (lane == 0) & (x >= road.merge_start) & (x <= road.accel_lane_end)
    penalty = -jnp.exp(-jnp.square(jnp.where(on_accel_lane, s, lane_length) - lane_length) / (10.0 * lane_length))
    return jnp.where(on_accel_lane, penalty, 0.0)


def _lane_change_reward(changed_lane: jax.Array) -> jax.Array:
    """(N,) -1 where the vehicle changed lane in this step, else 0."""
    return jnp.where(jnp.asarray(changed_lane, bool), -1.0, 0.0)


def reward_terms(p: RewardParams, road: RoadParams, inp: RewardInputs) -> dict[str, jax.Array]:
    """The raw (unsquashed) terms, keyed by ``TERMS``, each (N,) float32.

    Segment-wide terms (global efficiency, queue) are broadcast to every slot.
    """
    shape = jnp.shape(inp.v)
    terms = dict(
        efficiency=_efficiency_reward(p, road, inp.v, inp.mean_speed),
        safety=_safety_reward(p, inp),
        comfort=_comfort_reward(p, inp),
        queue=_queue_reward(inp.queue_premerge, inp.queue_accel),
        deadlock=_deadlock_reward(road, inp.x, inp.lane),
        lane_change=_lane_change_reward(inp.changed_lane),
    )
    return {k: jnp.broadcast_to(terms[k], shape).astype(jnp.float32) for k in TERMS}


def squashed_total(p: RewardParams, terms: dict[str, jax.Array]) -> jax.Array:
    """(N,) sum_k w_k tanh(r_k) over ``TERMS`` (the paper's squashed weighted sum)."""
    return sum(getattr(p, f"w_{k}") * jnp.tanh(terms[k]) for k in TERMS)


def compute_reward(p: RewardParams, road: RoadParams, inp: RewardInputs) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(total (N,), raw terms dict of (N,)): ``squashed_total`` of ``reward_terms``, minus ``collision_penalty``
    where the vehicle collided.

    *choice*: every term is <= 0 and a collision ends the agent's episode, so with the paper's reward alone a
    crash also ends all future penalties and can look attractive to a learner; ``collision_penalty`` (0 by
    default, the paper's form) prices that in. ``configs/fast.yaml`` sets it (docs/training.md).
    """
    terms = reward_terms(p, road, inp)
    return squashed_total(p, terms) - p.collision_penalty * jnp.asarray(inp.collided, jnp.float32), terms
