"""The step's ramp and merge events from per-slot masks: one definition for the fast simulator
(``Simulator.step``) and the SUMO twin (``sumo_validate.env``), on JAX or NumPy arrays alike.

A ramp vehicle fails when it first stops on the acceleration lane (lane 0 from ``merge_start``, slower than
``stop_speed`` after moving), or when a collision removes it before or in its merge step without its having
stopped; it succeeds when it reaches lane 1 without having stopped and is not removed in that step. Each ramp
vehicle is counted once, success or failure (``Counters.add`` counts the events; docs/metrics.md).
"""
from __future__ import annotations


def stops(merge_start, stop_speed, on_road, lane, x, v, was_stopped):
    """``(stopped, newly_stopped)`` (N,) after the step's movement: ``on_road``, ``lane``, ``x`` and ``v`` are the
    slots' after moving and before the step's lane changes; a stop on the acceleration lane is kept for good."""
    on_accel = on_road & (lane == 0) & (x >= merge_start)
    stopped = was_stopped | (on_accel & (v < stop_speed))
    return stopped, stopped & ~was_stopped


def ramp_events(from_ramp, lane, new_lane, remaining, stopped, newly_stopped, collided, collided_late):
    """``(merged, merge_success, ramp_failed)`` (N,) of one step.

    ``lane``: each slot's lane before the step's lane changes; ``new_lane``: at the end of the step;
    ``remaining``: on the road after moving (not removed by the movement); ``stopped``, ``newly_stopped``:
    from ``stops``; ``collided``: removed by any collision of the step; ``collided_late``: by one after the
    lane changes (the merge itself)."""
    merged = remaining & (lane == 0) & (new_lane == 1)
    merge_success = merged & ~stopped & ~collided_late
    ramp_pending = from_ramp & ((new_lane == 0) | merged)
    ramp_failed = newly_stopped | (collided & ramp_pending & ~stopped)
    return merged, merge_success, ramp_failed
