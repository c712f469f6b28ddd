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


# ---------------------------------------------------------------------------------------------------
# Krauss (MSCFModel_Krauss, SUMO's default), Euler update: scalar float64, from SUMO's equations.
# ---------------------------------------------------------------------------------------------------
def krauss_brake_gap(v, decel=4.5, headway=0.0, dt=0.1):
    """brakeGapEuler: brake by decel dt every step until stopped, plus v headway."""
    dv = decel * dt
    steps = int(v / dv)
    return dt * (steps * v - dv * steps * (steps + 1) / 2.0) + v * headway


def krauss_stop_speed_euler(gap, decel=4.5, headway=1.0, dt=0.1):
    """maximumSafeStopSpeedEuler."""
    g = gap - EPS
    if g < 0.0:
        return 0.0
    b = decel * dt
    n = math.floor(0.5 - ((headway + math.sqrt(dt * dt + 4.0 * (dt * (2.0 * g / b - headway) + headway * headway))
                           * -0.5) / dt))
    h = 0.5 * n * (n - 1) * b * dt + n * b * headway
    return n * b + (g - h) / (n * dt + headway)


def _krauss_emergency(gap, v, v_leader, leader_decel, emergency, dt):
    b1 = 0.5 * v * v / (gap + 0.5 * v_leader * v_leader / leader_decel)
    if b1 <= leader_decel:
        return b1
    if gap <= 0.0:
        return -emergency * dt
    return 0.5 * (v * v - v_leader * v_leader) / gap


def _krauss_relax(v, x, gap, v_leader, leader_decel, decel, emergency, dt):
    asked = (v - x) / dt
    if decel != emergency and asked > decel + EPS:
        safe = min(max(1.2 * _krauss_emergency(gap, v, v_leader, leader_decel, emergency, dt), decel), asked)
        return max(v - safe * dt, 0.0)
    return x


def krauss_follow_speed(v, gap_after_min_gap, v_leader, a=2.6, b=4.5, tau=1.0, emergency=9.0, max_speed=55.56,
                        dt=0.1, on_insertion=False):
    """Krauss followSpeed (maximumSafeFollowSpeed, with the emergency relaxation unless on insertion)."""
    x = krauss_stop_speed_euler(gap_after_min_gap + krauss_brake_gap(v_leader, b, 0.0, dt), b, tau, dt)
    if on_insertion:
        return x
    return min(_krauss_relax(v, x, gap_after_min_gap, v_leader, b, b, emergency, dt), v + a * dt, max_speed)


def krauss_next_speed(v, v0, leader=None, lane_end_gap=None, u=0.0, sigma=0.5, s0=2.5, a=2.6, b=4.5,
                      emergency=9.0, dt=0.1, max_speed=55.56, v_safe=math.inf):
    """finalizeSpeed + patchSpeedBeforeLC: bounds, then dawdling by the uniform draw ``u`` (``v_safe``: a
    further safe-speed bound, e.g. a cooperation advice)."""
    if leader is not None:
        v_safe = krauss_follow_speed(v, leader[0] - s0, leader[1], a=a, b=b, emergency=emergency, dt=dt)
    if lane_end_gap is not None:
        stop = _krauss_relax(v, krauss_stop_speed_euler(lane_end_gap, b, dt, dt), lane_end_gap, 0.0, 1.0, b,
                             emergency, dt)
        v_safe = min(v_safe, stop, v + a * dt, max_speed)
    v_min = min(max(0.0, v - b * dt), max(v_safe, max(0.0, v - emergency * dt)))
    v_max = max(v_min, min(v0, v + a * dt, max_speed, v_safe))
    dawdled = v_max - sigma * (v_max if v_max < a else a) * u * dt
    return max(v_min, max(0.0, dawdled))
