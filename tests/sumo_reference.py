"""Plain-Python reference of SUMO 1.28's IDM (MSCFModel_IDM), written from docs/sumo_reference.md.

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


def insertion_speed(gap, v_tail, v0=32.0, s0=2.5, a=2.6, b=4.5, tau=1.0, dt=0.1, settle_accel=1.0):
    """SUMO's departSpeed="max" for IDM (MSCFModel_IDM::insertionFollowSpeed, iterated until it settles).

    ``gap``: bumper gap to the last vehicle of the lane. From v = v0: keep v if gap - s0 covers the
    secure gap; else one IDM step v2, a second v3; stop when v2 - v3 < settle_accel x dt, else repeat.
    """
    v = v0
    for _ in range(1000):
        if gap - s0 >= max(0.0, v * tau + v * (v - v_tail) / (2.0 * math.sqrt(a * b))):
            return v
        v2 = idm_v(v, gap, v_tail, v0, s0, a=a, b=b, tau=tau, dt=dt)
        v3 = idm_v(v2, gap, v_tail, v0, s0, a=a, b=b, tau=tau, dt=dt)
        if v2 - v3 < settle_accel * dt:
            return v2
        v = v2
    return v
