"""SUMO's default car-following model, Krauss (MSCFModel_Krauss), with the Euler update at one step dt.

SUMO's ``carFollowModel="Krauss"`` (the default; MOSAIC's human drivers) differs from IDM in three ways:

- safe speed: the largest speed from which the driver can still stop behind its leader if the leader
  brakes at ``decel`` to a stop, after reacting for ``tau`` seconds, braking at ``decel`` per step itself
  (``maximumSafeFollowSpeed`` on the gap *after* minGap, ``maximumSafeStopSpeedEuler`` and the stepwise
  ``brakeGapEuler``); where that would take more than ``decel``, SUMO brakes at 1.2 x the deceleration that
  just avoids a collision (``calculateEmergencyDeceleration``), at least ``decel``;
- acceleration: ``min(v + accel dt, maxSpeed)`` up to the desired speed (no IDM free-road term);
- dawdling: after every safety bound, the speed drops by ``sigma x accel x dt x u`` (``sigma x v x dt x u``
  below ``v = accel`` in m/s, SUMO's own comparison), ``u ~ U[0, 1)`` drawn per vehicle and step
  (``dawdle2``), never below the step's minimum speed (``finalizeSpeed``'s vMin). SUMO's default
  ``sigmaStep`` equals the step length, so a fresh draw every step.

A lane end is approached with ``stopSpeed``: ``maximumSafeStopSpeed`` with the step length as headway and the
emergency relaxation. Insertion (``departSpeed="max"``) takes ``maximumSafeFollowSpeed`` without it
(``insertionFollowSpeed``). All functions are elementwise; ``p`` is ``DriverParams``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from zmerge_jax.types import DriverParams

NUMERICAL_EPS = 1e-3              # SUMO's NUMERICAL_EPS
EMERGENCY_DECEL_AMPLIFIER = 1.2   # SUMO's EMERGENCY_DECEL_AMPLIFIER


def brake_gap(v, decel, headway, dt):
    """SUMO's brakeGapEuler: distance covered braking by ``decel dt`` per step to a stop, plus ``v headway``."""
    reduction = decel * dt
    steps = jnp.floor(v / reduction)
    return dt * (steps * v - reduction * steps * (steps + 1.0) / 2.0) + v * headway


def safe_stop_speed(gap, decel, headway, dt):
    """SUMO's maximumSafeStopSpeedEuler: the largest speed that still stops within ``gap`` (0 below 1e-3 m)."""
    g = gap - NUMERICAL_EPS
    gp = jnp.maximum(g, 0.0)
    b = decel * dt
    n = jnp.floor(0.5 - (headway - 0.5 * jnp.sqrt(dt * dt + 4.0 * (dt * (2.0 * gp / b - headway) + headway * headway)))
                  / dt)
    h = 0.5 * n * (n - 1.0) * b * dt + n * b * headway
    x = n * b + (gp - h) / (n * dt + headway)
    return jnp.where(g < 0.0, 0.0, x)


def emergency_decel(p: DriverParams, gap, v, v_leader, leader_decel, dt):
    """SUMO's calculateEmergencyDeceleration: the deceleration that just avoids a collision."""
    pred_brake = 0.5 * v_leader * v_leader / leader_decel
    b1 = 0.5 * v * v / jnp.maximum(gap + pred_brake, NUMERICAL_EPS * NUMERICAL_EPS)
    b2 = 0.5 * (v * v - v_leader * v_leader) / jnp.where(gap > 0.0, gap, 1.0)
    return jnp.where(b1 <= leader_decel, b1, jnp.where(gap <= 0.0, -p.emergency_decel * dt, b2))


def relax_emergency(p: DriverParams, v, v_safe, gap, v_leader, leader_decel, dt):
    """Where ``v_safe`` needs more than ``decel``: brake at 1.2 x the emergency deceleration instead, at least
    ``decel`` and at most what ``v_safe`` asked (SUMO, in maximumSafeFollowSpeed and stopSpeed)."""
    asked = (v - v_safe) / dt
    decel = jnp.minimum(jnp.maximum(EMERGENCY_DECEL_AMPLIFIER * emergency_decel(p, gap, v, v_leader, leader_decel, dt),
                                    p.decel), asked)
    relaxed = jnp.maximum(v - decel * dt, 0.0)
    return jnp.where((p.decel != p.emergency_decel) & (asked > p.decel + NUMERICAL_EPS), relaxed, v_safe)


def safe_follow_speed(p: DriverParams, v, gap, v_leader, dt, on_insertion: bool = False):
    """SUMO's maximumSafeFollowSpeed for a leader ``gap`` ahead *after* minGap (both vehicles brake at decel)."""
    x = safe_stop_speed(gap + brake_gap(v_leader, p.decel, 0.0, dt), p.decel, p.tau, dt)
    return x if on_insertion else relax_emergency(p, v, x, gap, v_leader, p.decel, dt)


def secure_gap(p: DriverParams, v, v_leader, dt):
    """SUMO's getSecureGap (MSCFModel, which Krauss keeps): own brake gap with tau minus the leader's, at least 0;
    lane changing uses it (IDM overrides it with its s* term)."""
    return jnp.maximum(0.0, brake_gap(v, p.decel, p.tau, dt) - brake_gap(v_leader, p.decel, 0.0, dt))


def max_next_speed(p: DriverParams, v, dt):
    return jnp.minimum(v + p.accel * dt, p.max_speed)


def follow_speed(p: DriverParams, v, gap, v_leader, has_leader, s0, dt):
    """followSpeed for a leader at bumper ``gap`` where ``has_leader`` (the free road: no bound, inf)."""
    v_safe = jnp.minimum(safe_follow_speed(p, v, gap - s0, v_leader, dt), max_next_speed(p, v, dt))
    return jnp.where(has_leader, v_safe, jnp.inf)


def stop_speed(p: DriverParams, v, gap, dt):
    """stopSpeed at a lane end ``gap`` ahead (headway = the step length, emergency relaxed)."""
    x = relax_emergency(p, v, safe_stop_speed(gap, p.decel, dt, dt), gap, 0.0, 1.0, dt)
    return jnp.minimum(x, max_next_speed(p, v, dt))


def insertion_speed(p: DriverParams, gap, v_tail, has_tail, v0, dt):
    """departSpeed="max": min(v0, insertionFollowSpeed) behind a tail at bumper ``gap`` (v0 on an empty lane)."""
    v = jnp.minimum(v0, safe_follow_speed(p, v0, gap - p.min_gap, v_tail, dt, on_insertion=True))
    return jnp.where(has_tail, v, v0)


def dawdle(p: DriverParams, v_max, u, dt):
    """SUMO's dawdle2: ``v_max`` reduced by sigma x accel x dt x u (sigma x v_max x dt x u below v_max < accel)."""
    scale = jnp.where(v_max < p.accel, v_max, p.accel)
    return jnp.maximum(0.0, v_max - p.sigma * scale * u * dt)


def finalize_speed(p: DriverParams, v, v_safe, v0, dt, key: jax.Array):
    """SUMO's finalizeSpeed with Krauss's patchSpeedBeforeLC: bounds, then dawdling with ``U[0, 1)`` draws of ``key``."""
    v_min_emergency = jnp.maximum(0.0, v - p.emergency_decel * dt)
    v_min = jnp.minimum(jnp.maximum(0.0, v - p.decel * dt), jnp.maximum(v_safe, v_min_emergency))
    v_max = jnp.maximum(v_min, jnp.minimum(jnp.minimum(v0, max_next_speed(p, v, dt)), v_safe))
    u = jax.random.uniform(key, jnp.shape(v), jnp.float32)
    return jnp.maximum(v_min, dawdle(p, v_max, u, dt))
