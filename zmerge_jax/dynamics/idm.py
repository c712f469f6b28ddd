"""IDM exactly as SUMO 1.28 computes it (MSCFModel_IDM, one sub-step at dt = 0.1 s, Euler).

See docs/sumo_reference.md (IDM). All functions are elementwise and broadcast over vehicle slots.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from zmerge_jax.types import DriverParams

NUMERICAL_EPS = 1e-3   # SUMO's NUMERICAL_EPS, guards the gap and desired-speed divisions
FREE_ROAD_GAP = 1e6    # SUMO's freeSpeed uses a 1e6 m gap and no minGap
LANE_END_STOP_GAP = 0.01  # SUMO's stopSpeed returns 0 below this gap
SQUARED_DELTA = 4.0  # SUMO's default IDM delta: free_term computes (v / v0)^4 by two squarings


def desired_speed(p: DriverParams, speed_limit):
    """v0 = min(vType maxSpeed, speedFactor x lane speed limit)."""
    return jnp.minimum(p.max_speed, p.speed_factor * speed_limit)


def secure_gap(p: DriverParams, v, v_leader):
    """IDM secure gap used by lane changing: max(0, v T + v (v - v_l) / (2 sqrt(a b))); no s0."""
    return jnp.maximum(0.0, v * p.tau + v * (v - v_leader) / (2.0 * jnp.sqrt(p.accel * p.decel)))


def free_term(p: DriverParams, v, v0, in_chain: bool = False):
    """(v / v0)^delta: the free-road part of IDM, the same for every leader a vehicle looks at.

    At SUMO's default delta = 4 (a scalar, so one branch runs; batched parameters compute both and select) two
    squarings replace the float power, which XLA's CPU backend computes as a log and an exp per element.
    ``in_chain`` (static): both forms computed and selected instead of a ``cond``, for a long elementwise chain
    (``insertion.insertion_speed``'s 32 unrolled iterations on a few values per road): a ``cond`` is a kernel
    boundary, and in that chain it split one fused kernel into some 280 small ones per step (BENCHMARKS.md,
    session 23); the same values either way."""
    r = v / jnp.maximum(v0, NUMERICAL_EPS)

    def squared_twice(r):
        r2 = r * r
        return r2 * r2

    if in_chain:
        return jnp.where(p.delta == SQUARED_DELTA, squared_twice(r), r ** p.delta)
    return jax.lax.cond(p.delta == SQUARED_DELTA, squared_twice, lambda r: r ** p.delta, r)


def idm_acceleration(p: DriverParams, v, gap, v_leader, v0, s0, free=None):
    """a (1 - (v/v0)^delta - (s*/g)^2) with s* = s0 + max(0, v T + v dv / (2 sqrt(a b))).

    ``free`` may pass a precomputed ``free_term(p, v, v0)``.
    """
    s_star = s0 + secure_gap(p, v, v_leader)
    g = jnp.maximum(gap, NUMERICAL_EPS)
    free = free_term(p, v, v0) if free is None else free
    return p.accel * (1.0 - free - (s_star / g) ** 2)


def idm_speed(p: DriverParams, v, gap, v_leader, v0, s0, dt, free=None):
    """SUMO's ``_v``: the next speed, max(0, v + acc dt), for a leader at bumper-to-bumper ``gap``."""
    return jnp.maximum(0.0, v + idm_acceleration(p, v, gap, v_leader, v0, s0, free) * dt)


def follow_speed(p: DriverParams, v, gap, v_leader, has_leader, v0, s0, dt, free=None):
    """followSpeed for a leader where ``has_leader``, else freeSpeed (1e6 m gap, no minGap)."""
    return idm_speed(p, v,
                     jnp.where(has_leader, gap, FREE_ROAD_GAP),
                     jnp.where(has_leader, v_leader, v),
                     v0,
                     jnp.where(has_leader, s0, 0.0), dt, free)


def stop_speed(p: DriverParams, v, gap, v0, dt, free=None):
    """stopSpeed at a lane end ``gap`` ahead: a standing leader with no minGap; 0 below 1 cm.

    Also capped at ``(gap - 1 cm) / dt`` (the 1 cm keeps float32 rounding of ``x + v dt`` from carrying it
    past the end) so that a vehicle never passes the lane end (SUMO does not let a
    vehicle run off a dead end; the IDM term alone lets a standing vehicle creep on at gap > 1 cm).
    """
    v_idm = jnp.minimum(idm_speed(p, v, gap, 0.0, v0, 0.0, dt, free),
                        jnp.maximum(gap - LANE_END_STOP_GAP, 0.0) / dt)
    return jnp.where(gap < LANE_END_STOP_GAP, 0.0, v_idm)


def finalize_speed(p: DriverParams, v, v_safe, v0, dt):
    """min(v + a dt, v0, vSafe), floored at max(0, v - emergencyDecel dt)."""
    v_next = jnp.minimum(jnp.minimum(v + p.accel * dt, v0), v_safe)
    return jnp.maximum(v_next, jnp.maximum(0.0, v - p.emergency_decel * dt))
