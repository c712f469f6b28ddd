"""The metrics (docs/metrics.md, docs/scenario.md), one definition for the fast simulator and the SUMO twin.

Per step, ``step_metrics`` reduces one environment's arrays to a dict of scalars (sums and counts,
so that they add up exactly over environments and steps); ``summarize`` turns the totals into the
reported figures. Definitions (written down once, also in docs/metrics.md):

- average speed: mean speed over all vehicle-steps on the segment (m/s);
- collision rate: % of inserted AVs removed by a collision (and the count of all vehicles removed);
- ramp success rate: % of resolved ramp vehicles that reached lane 1 without having stopped on the
  acceleration lane (speed below ``stop_speed``) and without colliding. A ramp vehicle is resolved when
  it merges (success), when it first stops on the acceleration lane (failure, even if it merges later)
  or when a collision removes it before or in its merge step (failure); one still moving on lane 0 at
  the end is unresolved and not counted;
- beside it, so that starving the ramp cannot look successful (``ramp_demand_metrics``): ramp vehicles
  served (merged onto lane 1) and merged successfully per simulated hour, the share of ramp arrivals still
  waiting at the end (on lane 0 unresolved, or never inserted), and successful merges as a share of all
  ramp arrivals;
- queue length: the number of consecutive vehicles below ``queue_speed`` counted upstream from the
  most downstream vehicle of a zone; the acceleration lane (lane 0, merge_start..accel_lane_end) and the
  mainline in the pre-merging zone (warmup_end..merge_start, summed over the mainline lanes); also
  reported: the on-ramp before the merging point (lane 0, ramp_start..merge_start);
- outflow: vehicles leaving at x = length per hour; backlog: arrivals still waiting for insertion;
- slot-starved insertions: lane-steps in which a waiting vehicle would have fitted on the road but every
  vehicle slot (``traffic.max_vehicles``) was taken; anything above 0 means the road under-inserts
  (``slot_starved_warning``);
- comfort: mean |a|, share of vehicle-steps with |a| above ``comfort_accel`` and ``acceptable_accel``,
  mean |jerk| over vehicles present in both steps; the same three (``av_past_warmup_*``) over the AVs past the
  warm-up zone (front bumper x > ``road.warmup_end``), where mainline vehicles accelerate from their insertion
  speed (ramp AVs count from their insertion at the ramp's start, which lies past the zone).
"""
from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from zmerge_jax.types import SimParams, SimState, StepEvents, VehicleState

MERGE_BINS = 10  # bins of the acceleration lane in ``merge_stats`` (10 m each on the default road)


def zone_queues(veh: VehicleState, zones, queue_speed):
    """Queue of each zone ``(lane, lo, hi)``: slow vehicles downstream of the zone's most downstream fast one.

    The zones are stacked, so that all of them take one max- and one sum-reduction.
    """
    lane = jnp.stack([jnp.asarray(z[0], jnp.int32) for z in zones])[:, None]
    lo = jnp.stack([jnp.asarray(z[1], jnp.float32) for z in zones])[:, None]
    hi = jnp.stack([jnp.asarray(z[2], jnp.float32) for z in zones])[:, None]
    in_zone = veh.active & (veh.lane == lane) & (veh.x >= lo) & (veh.x <= hi)  # (Z, N)
    slow = veh.v < queue_speed
    x_fast = jnp.max(jnp.where(in_zone & ~slow, veh.x, -jnp.inf), axis=-1, keepdims=True)
    return jnp.sum(in_zone & slow & (veh.x > x_fast), axis=-1)


def zone_queue(veh: VehicleState, lane, lo, hi, queue_speed):
    """Queue in ``lane`` over [lo, hi]: slow vehicles downstream of the most downstream fast one."""
    return zone_queues(veh, [(lane, lo, hi)], queue_speed)[0]


def ramp_queue_zones(road):
    """The zones ``(lane, lo, hi)`` of the acceleration-lane and on-ramp queues (``road``: anything with
    ``merge_start``, ``accel_lane_end`` and ``ramp_start``)."""
    return [(0, road.merge_start, road.accel_lane_end), (0, road.ramp_start, road.merge_start)]


def queue_lengths(params: SimParams, veh: VehicleState, num_lanes: int):
    """(acceleration-lane queue, pre-merging-zone mainline queue, on-ramp queue), vehicles."""
    road, q = params.road, params.metrics.queue_speed
    zones = ramp_queue_zones(road) + [(lane, road.warmup_end, road.merge_start) for lane in range(1, num_lanes)]
    queues = zone_queues(veh, zones, q)
    return queues[0], jnp.sum(queues[2:]), queues[1]


def step_metrics(params: SimParams, prev: SimState, state: SimState, events: StepEvents, num_lanes: int) -> dict:
    """Scalars of one step of one environment (sums and counts).

    The per-slot terms are stacked into one integer and one float array, so that each kind takes one
    reduction instead of one per metric.
    """
    veh, m = state.vehicles, params.metrics
    act = veh.active
    abs_a = jnp.abs(veh.accel)
    both = act & prev.vehicles.active & ~events.inserted
    jerk = jnp.abs(veh.accel - prev.vehicles.accel) / params.sim.step_length
    accel_q, pre_q, ramp_q = queue_lengths(params, veh, num_lanes)
    av = act & veh.is_av
    counts = dict(av_active=av, exits=events.exited,
                  collisions=events.collided, inserted=events.inserted, merges=events.merged,
                  lane_changes=events.lane_change != 0)
    sums = dict(speed_sum=jnp.where(act, veh.v, 0.0), av_speed_sum=jnp.where(av, veh.v, 0.0),
                abs_accel_sum=jnp.where(act, abs_a, 0.0))
    # comfort of every vehicle (no prefix) and of the AVs past the warm-up zone (AV_PAST_WARMUP)
    past_warmup = veh.is_av & (veh.x > params.road.warmup_end)
    for prefix, who in (("", act), (AV_PAST_WARMUP, act & past_warmup)):
        counts.update(comfort_counts(prefix, who, who & both, abs_a, m))
        sums[prefix + "jerk_sum"] = jnp.where(who & both, jerk, 0.0)
    count_totals = jnp.sum(jnp.stack([v.astype(jnp.int32) for v in counts.values()]), axis=-1)
    sum_totals = jnp.sum(jnp.stack(list(sums.values())), axis=-1)
    out = {k: count_totals[i] for i, k in enumerate(counts)}
    out.update({k: sum_totals[i] for i, k in enumerate(sums)})
    out.update(queue_accel=accel_q, queue_premerge=pre_q, queue_ramp=ramp_q, backlog=jnp.sum(state.backlog))
    out.update(counter_increments(prev, state))
    out.update(ramp_demand_metrics(state, events))
    return out


AV_PAST_WARMUP = "av_past_warmup_"  # prefix of the comfort series and figures of the AVs past the warm-up zone


def comfort_counts(prefix: str, who, jerk_who, abs_a, m) -> dict:
    """The comfort counts of the vehicles ``who`` (slot mask): vehicle-steps, those above ``comfort_accel`` and
    ``acceptable_accel``, and the vehicle-steps with a jerk (``jerk_who``: ``who`` present in both steps)."""
    return {prefix + "active": who, prefix + "above_comfort": who & (abs_a > m.comfort_accel),
            prefix + "above_acceptable": who & (abs_a > m.acceptable_accel), prefix + "jerk_count": jerk_who}


def comfort_summary(s: dict, prefix: str) -> dict:
    """Shares above the two thresholds (% of the vehicle-steps) and mean |jerk| from ``comfort_counts`` sums."""
    steps = s[prefix + "active"].sum()
    return {prefix + "share_above_comfort_pct": _ratio(s[prefix + "above_comfort"].sum(), steps, 100.0),
            prefix + "share_above_acceptable_pct": _ratio(s[prefix + "above_acceptable"].sum(), steps, 100.0),
            prefix + "mean_abs_jerk_mps3": _ratio(s[prefix + "jerk_sum"].sum(), s[prefix + "jerk_count"].sum())}


def accel_thresholds(metrics) -> tuple[float, float]:
    """(``comfort_accel``, ``acceptable_accel``) m/s^2 of a ``metrics`` config section: the comfort thresholds."""
    return float(metrics.comfort_accel), float(metrics.acceptable_accel)


def accel_labels(thresholds) -> dict:
    """``{comfort}``/``{acceptable}`` of a label template, from ``accel_thresholds`` (the one source of the
    numbers that tables and figures print beside the comfort shares)."""
    comfort, acceptable = thresholds
    return dict(comfort=f"{comfort:g}", acceptable=f"{acceptable:g}")


def _ratio(a, b, scale=1.0):
    return float(scale * a / b) if b > 0 else float("nan")


def ramp_demand_metrics(state: SimState, events: StepEvents) -> dict:
    """One step's ramp demand: arrivals on the ramp (into its backlog), ramp vehicles still waiting on the road
    (on lane 0, neither merged, stopped nor collided: unresolved) and in the insertion backlog."""
    veh = state.vehicles
    unresolved = veh.active & veh.from_ramp & (veh.lane == 0) & ~veh.stopped
    return dict(ramp_arrivals=events.arrivals[0], ramp_unresolved=jnp.sum(unresolved.astype(jnp.int32)),
                ramp_backlog=state.backlog[0])


def ramp_demand_summary(series: dict, counts: dict, hours: float) -> dict:
    """Served per hour and still waiting at the end, from ``ramp_demand_metrics`` series (summed over
    environments) and the run's counter totals; the share refers to runs from an empty road without resets."""
    arrivals = float(np.sum(series["ramp_arrivals"]))
    waiting = float(series["ramp_unresolved"][-1] + series["ramp_backlog"][-1])

    return {
        "ramp_arrivals": arrivals,
        "ramp_waiting_end": waiting,
        "ramp_waiting_share_pct": _ratio(waiting, arrivals, 100.0),
        "ramp_served_veh_per_h": _ratio(counts["ramp_merged"], hours),
        "ramp_success_veh_per_h": _ratio(counts["ramp_success"], hours),
        "ramp_success_of_arrivals_pct": _ratio(counts["ramp_success"], arrivals, 100.0),
    }


COUNT_PREFIX = "count_"


def counter_increments(prev: SimState, state: SimState) -> dict:
    """Each ``Counters`` field's increase over one step (``count_<name>``), so totals survive auto-resets."""
    return {COUNT_PREFIX + f.name: getattr(state.counters, f.name) - getattr(prev.counters, f.name)
            for f in dataclasses.fields(state.counters)}


def summarize(series: dict, num_envs: int, num_steps: int, step_length: float) -> dict:
    """Reported figures from per-step sums over environments (``series[k]``: (T,) from ``step_metrics``)."""
    s = {k: np.asarray(v, dtype=np.float64) for k, v in series.items()}
    c = {k[len(COUNT_PREFIX):]: float(v.sum()) for k, v in s.items() if k.startswith(COUNT_PREFIX)}
    veh_steps = s["active"].sum()
    hours = num_envs * num_steps * step_length / 3600.0
    resolved = c["ramp_success"] + c["ramp_failed"]

    out = {
        "envs": num_envs,
        "steps": num_steps,
        "simulated_hours": hours,
        "vehicle_steps": veh_steps,
        "mean_vehicles_on_road": _ratio(veh_steps, num_envs * num_steps),
        "average_speed_mps": _ratio(s["speed_sum"].sum(), veh_steps),
        "av_average_speed_mps": _ratio(s["av_speed_sum"].sum(), s["av_active"].sum()),
        "collisions": c["collided"],
        "av_collision_rate_pct": _ratio(c["av_collided"], c["av_inserted"], 100.0),
        "ramp_success_rate_pct": _ratio(c["ramp_success"], resolved, 100.0),
        "ramp_resolved": resolved,
        "ramp_inserted": c["ramp_inserted"],
        "queue_accel_lane_mean": _ratio(s["queue_accel"].sum(), num_envs * num_steps),
        "queue_premerge_mean": _ratio(s["queue_premerge"].sum(), num_envs * num_steps),
        "queue_ramp_mean": _ratio(s["queue_ramp"].sum(), num_envs * num_steps),
        "outflow_veh_per_h": _ratio(c["exited"], hours),
        "inflow_veh_per_h": _ratio(c["inserted"], hours),
        "backlog_final_mean": _ratio(s["backlog"][-1], num_envs),
        "mean_abs_accel_mps2": _ratio(s["abs_accel_sum"].sum(), veh_steps),
        "lane_changes_per_veh": _ratio(c["lane_changes"], c["inserted"]),
        "slot_starved": c.get("slot_starved", 0.0),
    }
    out.update(comfort_summary(s, ""))
    if AV_PAST_WARMUP + "active" in s:
        out.update(comfort_summary(s, AV_PAST_WARMUP))
    if "ramp_arrivals" in s:
        out.update(ramp_demand_summary(s, c, hours))
    return out


def slot_starved_warning(count: float, max_vehicles: int, where: str = "") -> str | None:
    """The warning for ``count`` slot-starved insertions (``summarize``'s ``slot_starved``), or None when 0."""
    if not count > 0:
        return None
    place = f" {where}" if where else ""
    return (f"warning: {count:.0f} insertions{place} found every vehicle slot taken (traffic.max_vehicles = "
            f"{max_vehicles}): arrivals waited in the backlog that the road had room for, so the road under-"
            f"inserts; raise traffic.max_vehicles")


def summarize_agents(series: dict) -> dict:
    """The agents' figures from ``rollout.env_step_metrics`` sums: reward per agent-step (total and per term)
    and the share of actions the profiler replaced."""
    agent_steps = float(np.sum(series["agent_steps"]))
    per = lambda k: float(np.sum(series[k])) / max(agent_steps, 1.0)  # noqa: E731
    return {
        "agent_steps": agent_steps,
        "reward_per_agent_step": per("reward_sum"),
        "reward_terms_per_agent_step": {k[len("reward_"):]: per(k) for k in series
                                        if k.startswith("reward_") and k != "reward_sum"},
        "invalid_action_share_pct": 100.0 * per("invalid_actions"),
    }


def merge_stats(params: SimParams, state: SimState, events: StepEvents, num_bins: int = MERGE_BINS) -> dict:
    """This step's merges: ``merge_bins`` (num_bins,) counts by x over [merge_start, accel_lane_end] and
    ``merge_x_sum`` (the mergers' front-bumper x summed), on ``state`` = the snapshot after the step."""
    road = params.road
    x, merged = state.vehicles.x, events.merged
    frac = (x - road.merge_start) / (road.accel_lane_end - road.merge_start)
    b = jnp.clip(jnp.floor(frac * num_bins).astype(jnp.int32), 0, num_bins - 1)
    bins = jnp.sum((b[:, None] == jnp.arange(num_bins)) & merged[:, None], axis=0).astype(jnp.int32)
    return dict(merge_bins=bins, merge_x_sum=jnp.sum(jnp.where(merged, x, 0.0)))


def traffic_summary(series: dict, num_envs: int, num_steps: int, step_length: float) -> dict:
    """``summarize`` of ``series`` plus ``merge_x_mean_m`` (mean x of a merge) and ``merge_share``
    (each bin's share of the merges) from ``merge_stats`` sums (``merge_bins`` (T, B), ``merge_x_sum`` (T,))."""
    out = summarize({k: v for k, v in series.items() if k not in ("merge_bins", "merge_x_sum")},
                    num_envs, num_steps, step_length)
    bins = np.asarray(series["merge_bins"], np.float64).reshape(-1, np.shape(series["merge_bins"])[-1]).sum(axis=0)
    merges = bins.sum()
    out["merges"] = float(merges)
    out["merge_x_mean_m"] = float(np.sum(series["merge_x_sum"]) / merges) if merges > 0 else math.nan
    out["merge_share"] = (bins / merges if merges > 0 else np.full(bins.shape, math.nan)).tolist()
    return out
