"""Plain-Python reference of SUMO 1.28's IDM (MSCFModel_IDM), written from ../shared/SUMO_NOTES.md.

Independent of zmerge_jax's implementation: float64, scalar, one vehicle at a time.
"""
import math

EPS = 1e-3


def idm_v(v, gap, v_leader, v0, s0, a=2.6, b=4.5, tau=1.0, delta=4.0, dt=0.1):
    """SUMO ``_v``: one sub-step (dt 0.1 / stepping 0.25 rounds to 1)."""
    s = s0 + max(0.0, v * tau + v * (v - v_leader) / (2.0 * math.sqrt(a * b)))
    g = max(gap, EPS)
    acc = a * (1.0 - (v / max(v0, EPS)) ** delta - (s / g) ** 2)
    return max(0.0, v + acc * dt)


def next_speed(v, v0, leader=None, lane_end_gap=None, s0=2.5, a=2.6, emergency=9.0, dt=0.1, **kw):
    """vNext = max(min(v + a dt, v0, vSafe), max(0, v - emergencyDecel dt)).

    ``leader``: (bumper gap, leader speed) or None (free road: 1e6 m gap, no minGap).
    ``lane_end_gap``: distance to a dead end (standing obstacle, no minGap; 0 below 1 cm).
    """
    if leader is None:
        v_safe = idm_v(v, 1e6, v, v0, 0.0, a=a, dt=dt, **kw)
    else:
        v_safe = idm_v(v, leader[0], leader[1], v0, s0, a=a, dt=dt, **kw)
    if lane_end_gap is not None:
        stop = 0.0 if lane_end_gap < 0.01 else idm_v(v, lane_end_gap, 0.0, v0, 0.0, a=a, dt=dt, **kw)
        v_safe = min(v_safe, stop)
    v_next = min(v + a * dt, v0, v_safe)
    return max(v_next, max(0.0, v - emergency * dt))
