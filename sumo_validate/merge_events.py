"""Merger by merger, from trajectories: what each ramp vehicle met at the merging point and what it did.

    python -m sumo_validate.merge_events --out R --seeds 1001-1010 --envs 32 --mainline 0.5 --ramp 0.5 1 \\
        [--config C] [--fast-seed 7] [--markdown F]

Where ``merge_grid`` compares a cell's totals, this compares the single merges that make them, in both
simulators from the same kind of record (``zmerge_jax.rollout.Trajectory``: every slot's x, v, lane and
``active`` after each step; SUMO's from the twin's trace, kept by ``merge_grid`` in ``<out>/sumo/<cell>/``
and run here if missing, the fast model's from ``calibration.simulate(..., record=True)`` on the roads of
``merge_grid.fast_grid``). A vehicle is a slot's stretch of active steps (both simulators keep a vehicle in
its slot while it is on the road and leave a freed slot empty for a step); a ramp vehicle is one whose first
step is on lane 0. Per ramp vehicle (``merger_records``), at the first step it is at or past the merging
point (``road.merge_start``):

- its own speed there; the lane-1 gap around it: from the nearest lane-1 follower's front bumper to the
  nearest lane-1 leader's rear (``driver.length``), in m (inf where either is missing), and the follower's
  speed;
- whether it stops on the acceleration lane (below ``metrics.stop_speed``, the ramp-success definition of
  docs/metrics.md) before it merges, when and where; whether it merges, when and at what x.

Per run (``run_record``): the mean speed over the trajectory's vehicle-steps (a run at or above
``merge_grid.FLOWING_SPEED`` kept flowing) and the time of the first stop (nan: none). A run's breakdown
starts with a stop on the acceleration lane (docs/sim2sim.md 6.4), though not every first stop leads to one
(6.7). The tables (``markdown``): per cell, the first stops and the regimes; each run's first stopper (what
it met at the merging point, how long it took to stop and where); then the mergers of the *flow phase*
(those that reach the merging point no later than the run's first stop, the first stopper included, and so
also mergers queued behind it) by lane-1 gap: how many meet each gap, the share of those that stop, and
their speed at the merging point; those meeting an ample gap by their phase in it; so that the two
simulators' chance of a first stop can be read as (how often a merger meets each gap) x (how often it stops
there). Over every merger of a run (``standing_stats``): how long the stoppers stand and how they get in;
per run (``queue_record``): the queues as ``merge_grid`` counts them and the seconds *stuck* (a queue of
``STUCK_QUEUE`` or more beside a lane 1 flowing at ``FAST_LANE1`` m/s or more; docs/sim2sim.md 6.9).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config, replace

from sumo_validate import merge_grid as mg

GAP_EDGES = (0.0, 20.0, 40.0, 55.0, 70.0, math.inf)   # m, lane-1 bumper gap bins at the merging point
QUANTILES = (10, 50, 90)
PHASE_EDGES = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)           # the merger's phase in its gap, near the follower .. leader
AMPLE_GAP = 55.0                                      # m, the phase table's gaps (GAP_EDGES' upper bins)
REUSE_DROP = 1.0                                     # m
STUCK_QUEUE = 4          # vehicles queued on the acceleration lane ...
FAST_LANE1 = 15.0        # m/s ... beside a lane 1 this fast over the merging zone: the stuck state (queue_record)


@dataclass(frozen=True)
class Geometry:
    merge_start: float   # m, the merging point
    length: float        # m, vehicle length (every type's)
    stop_speed: float    # m/s
    step_length: float   # s
    accel_lane_end: float  # m, the dead end
    ramp_start: float    # m, where the on-ramp's queue zone starts (zmerge_jax.metrics.queue_lengths)
    queue_speed: float   # m/s, below it a vehicle is queued

    @classmethod
    def from_config(cls, cfg: Config) -> "Geometry":
        r = cfg.road
        return cls(r.merge_start, cfg.driver.length, cfg.metrics.stop_speed, cfg.sim.step_length, r.accel_lane_end,
                   r.ramp_start, cfg.metrics.queue_speed)


def vehicle_spans(active: np.ndarray, x: np.ndarray) -> list:
    """``[(slot, first step, last step + 1), ...]``: every vehicle's stretch of steps in its slot: consecutive
    active steps, split where x falls by more than ``REUSE_DROP`` (a slot freed and refilled between two
    records, should a simulator do that: vehicles only move forwards)."""
    a = np.asarray(active, bool)
    x = np.asarray(x, np.float64)
    reused = np.zeros_like(a)
    reused[1:] = a[1:] & a[:-1] & (x[1:] < x[:-1] - REUSE_DROP)
    starts_at = a & ~np.concatenate([np.zeros((1, a.shape[1]), bool), a[:-1]]) | reused
    ends_at = a & ~np.concatenate([a[1:], np.zeros((1, a.shape[1]), bool)]) | np.concatenate(
        [reused[1:], np.zeros((1, a.shape[1]), bool)])
    spans = []
    for slot in range(a.shape[1]):
        starts, ends = np.flatnonzero(starts_at[:, slot]), np.flatnonzero(ends_at[:, slot]) + 1
        spans.extend((slot, int(s), int(e)) for s, e in zip(starts, ends))
    return spans


def lane1_gap(x: np.ndarray, v: np.ndarray, lane: np.ndarray, active: np.ndarray, slot: int, length: float):
    """``(gap, follower speed, phase)`` on lane 1 around vehicle ``slot`` at one step (slot arrays (N,)), the
    vehicle itself left out: from the nearest follower's front bumper to the nearest leader's rear, m (inf
    where either is missing; the speed nan where there is no follower); the phase is where the vehicle's front
    sits between the follower's and the leader's fronts, 0 to 1 (``scenes.Scene.phase``; nan without both)."""
    x_m = float(x[slot])
    on1 = active & (lane == 1)
    on1[slot] = False
    ahead, behind = on1 & (x >= x_m), on1 & (x < x_m)
    fv = float(v[behind][np.argmax(x[behind])]) if behind.any() else math.nan
    if not ahead.any() or not behind.any():
        return math.inf, fv, math.nan
    x_l, x_f = float(x[ahead].min()), float(x[behind].max())
    return x_l - length - x_f, fv, (x_m - x_f) / max(x_l - x_f, 1e-9)


def back_gap(x: np.ndarray, v: np.ndarray, lane: np.ndarray, active: np.ndarray, slot: int, length: float):
    """``(gap, follower speed)`` behind vehicle ``slot`` on lane 1 at one step: from the nearest lane-1 follower's
    front bumper to the vehicle's rear, m (inf and nan without a follower)."""
    behind = active & (lane == 1) & (x < x[slot])
    behind[slot] = False
    if not behind.any():
        return math.inf, math.nan
    i = int(np.flatnonzero(behind)[np.argmax(x[behind])])
    return float(x[slot]) - length - float(x[i]), float(v[i])


def merger_records(traj, geo: Geometry) -> dict:
    """Per ramp vehicle that reached the merging point: arrays ``t_mp`` (s), ``v_mp`` (its own speed there,
    m/s), ``gap`` (m), ``follower_v`` (m/s), ``phase`` (``lane1_gap``), ``stopped`` (bool), ``t_stop`` (s, nan),
    ``x_stop`` (m, nan), ``merged`` (bool), ``t_merge`` (s, nan), ``x_merge`` (m, nan), and at its first step on
    lane 1 ``merge_back_gap`` (m, to the lane-1 follower, ``back_gap``) and ``merge_follower_v`` (m/s), with
    ``v_before_merge`` (its own speed the step before; nan where not merged). ``traj``: one run's (T, N) arrays.
    The merging point is the first record at x >= merge_start (on lane 1 already where the vehicle crossed it
    and merged in one step)."""
    x, v, lane, active = (np.asarray(getattr(traj, k)) for k in ("x", "v", "lane", "active"))
    active = active.astype(bool)
    dt = geo.step_length
    rows = []
    for slot, t0, t1 in vehicle_spans(active, x):
        if lane[t0, slot] != 0:
            continue
        ln, xs, vs = lane[t0:t1, slot], x[t0:t1, slot], v[t0:t1, slot]
        at_mp = np.flatnonzero(xs >= geo.merge_start)
        if at_mp.size == 0:
            continue
        k = t0 + int(at_mp[0])
        gap, fv, phase = lane1_gap(x[k], v[k], lane[k], active[k], slot, geo.length)
        on1 = np.flatnonzero(ln == 1)
        m = int(on1[0]) if on1.size else None
        before = slice(0, m) if m is not None else slice(None)
        stop = np.flatnonzero((ln[before] == 0) & (xs[before] >= geo.merge_start) & (vs[before] < geo.stop_speed))
        bg, bv = back_gap(x[t0 + m], v[t0 + m], lane[t0 + m], active[t0 + m], slot, geo.length) if m is not None \
            else (math.nan, math.nan)
        rows.append((
            (k + 1) * dt, float(v[k, slot]), gap, fv, phase, stop.size > 0,
            (t0 + int(stop[0]) + 1) * dt if stop.size else math.nan, float(xs[stop[0]]) if stop.size else math.nan,
            m is not None, (t0 + m + 1) * dt if m is not None else math.nan,
            float(xs[m]) if m is not None else math.nan, bg, bv, float(vs[m - 1]) if m else math.nan))
    names = ("t_mp", "v_mp", "gap", "follower_v", "phase", "stopped", "t_stop", "x_stop", "merged", "t_merge",
             "x_merge", "merge_back_gap", "merge_follower_v", "v_before_merge")
    cols = list(zip(*rows)) if rows else [()] * len(names)
    out = {n: np.asarray(c, np.float64) for n, c in zip(names, cols)}
    out["stopped"], out["merged"] = out["stopped"].astype(bool), out["merged"].astype(bool)
    return out


def queue_record(traj, geo: Geometry) -> dict:
    """One run's acceleration-lane and on-ramp queues, each step's by ``zmerge_jax.metrics.zone_queues`` on
    ``ramp_queue_zones`` (the simulator's own metric), mean over the steps; and the *stuck* state: the seconds
    with at least ``STUCK_QUEUE`` vehicles queued on the acceleration lane while lane 1 over the merging zone
    runs at ``FAST_LANE1`` m/s or more on average, and the merges from the acceleration lane in those seconds."""
    import jax

    from zmerge_jax.metrics import ramp_queue_zones, zone_queues

    x, v, lane, active = (np.asarray(getattr(traj, k)) for k in ("x", "v", "lane", "active"))
    active = active.astype(bool)
    steps = type(traj)(*(np.asarray(a) for a in (x, v, lane, active)))
    accel, ramp = np.asarray(jax.vmap(lambda veh: zone_queues(veh, ramp_queue_zones(geo), geo.queue_speed))(steps)).T
    zone1 = active & (lane == 1) & (x >= geo.merge_start) & (x <= geo.accel_lane_end)
    n1 = zone1.sum(1)
    v1 = np.where(zone1, v, 0.0).sum(1) / np.maximum(n1, 1)
    stuck = (accel >= STUCK_QUEUE) & (n1 > 0) & (v1 >= FAST_LANE1)
    merges = np.zeros(len(x), int)
    merges[1:] = (active[:-1] & active[1:] & (lane[:-1] == 0) & (lane[1:] == 1)).sum(1)
    return dict(accel=float(accel.mean()), ramp=float(ramp.mean()), stuck_s=float(stuck.sum() * geo.step_length),
                stuck_merges=int(merges[stuck].sum()))


def run_record(traj, geo: Geometry) -> dict:
    """One run: its mergers (``merger_records``), its mean speed over the vehicle-steps, its first stop and its
    queues (``queue_record``)."""
    rec = merger_records(traj, geo)
    active = np.asarray(traj.active, bool)
    speed = float(np.asarray(traj.v)[active].mean()) if active.any() else math.nan
    stops = rec["t_stop"][rec["stopped"]]
    return dict(mergers=rec, mean_speed=speed, first_stop=float(stops.min()) if stops.size else math.nan,
                queues=queue_record(traj, geo))


def first_stopper(run: dict) -> dict | None:
    """The record of ``run``'s first stopper (the merger whose stop is the run's first), None without a stop."""
    rec = run["mergers"]
    if not math.isfinite(run["first_stop"]):
        return None
    i = int(np.argmin(np.where(rec["stopped"], rec["t_stop"], np.inf)))
    return {k: v[i] for k, v in rec.items()}


def flow_phase(run: dict) -> dict:
    """The mergers of ``run`` that reached the merging point no later than its first stop."""
    rec, first = run["mergers"], run["first_stop"]
    keep = rec["t_mp"] <= first if math.isfinite(first) else np.ones(rec["t_mp"].shape, bool)
    return {k: v[keep] for k, v in rec.items()}


def _pool(records: list, key: str) -> np.ndarray:
    """``key``'s arrays of several ``merger_records`` (or subsets of them) end to end."""
    return np.concatenate([r[key] for r in records]) if records else np.zeros(0)


def standing_stats(runs: list, duration: float) -> dict:
    """Every run's mergers that stop on the acceleration lane (not only the flow phase's): how many, how long
    they stand (first stop to merge; those still there at ``duration`` s counted apart), and how they get in: their
    speed the step before, the gap to the lane-1 follower and its speed right after."""
    def pooled(key):
        return _pool([r["mergers"] for r in runs], key)

    stopped, merged = pooled("stopped").astype(bool), pooled("merged").astype(bool)
    t_stop, t_merge = pooled("t_stop"), pooled("t_merge")
    got_in = stopped & merged
    wait = t_merge[got_in] - t_stop[got_in]
    held = np.where(merged, t_merge, duration)[stopped] - t_stop[stopped]
    queues = [r["queues"] for r in runs]
    accel = np.array([q["accel"] for q in queues])
    return dict(queue_accel_mean=float(accel.mean()) if runs else math.nan, queue_accel_q=_quantiles(accel),
                queue_ramp_mean=float(np.mean([q["ramp"] for q in queues])) if runs else math.nan,
                stuck_runs=int(sum(q["stuck_s"] > 0 for q in queues)),
                stuck_s_per_run=float(np.mean([q["stuck_s"] for q in queues])) if runs else math.nan,
                stuck_merges=int(sum(q["stuck_merges"] for q in queues)),
                stoppers=int(stopped.sum()), merged=int(got_in.sum()), still_there=int((stopped & ~merged).sum()),
                wait_q=_quantiles(wait), wait_mean=float(wait.mean()) if wait.size else math.nan,
                standing_s_per_run=float(held.sum() / len(runs)) if runs else math.nan,
                v_before_q=_quantiles(pooled("v_before_merge")[got_in]),
                back_gap_median=_median(pooled("merge_back_gap")[got_in & np.isfinite(pooled("merge_back_gap"))]),
                follower_v_median=_median(pooled("merge_follower_v")[got_in & np.isfinite(pooled("merge_follower_v"))]))


def cell_stats(runs: list, duration: float = None) -> dict:
    """A cell's runs summarised: regimes, first stops, the flow phase's mergers by lane-1 gap, and every stopping
    merger's time standing (``standing_stats``; ``duration``: the runs' length, s, default merge_grid's)."""
    first = np.array([r["first_stop"] for r in runs])
    speed = np.array([r["mean_speed"] for r in runs])
    flow = [flow_phase(r) for r in runs]

    def pooled(key):
        return _pool(flow, key)

    gap, stopped, fv, v_mp, x_stop, phase = (pooled(k) for k in ("gap", "stopped", "follower_v", "v_mp", "x_stop",
                                                                  "phase"))
    stopped = stopped.astype(bool)
    ample = np.isfinite(gap) & (gap >= AMPLE_GAP)
    pbins = np.digitize(phase, PHASE_EDGES[1:-1])
    bins = np.digitize(gap, GAP_EDGES[1:-1])
    finite = gap[np.isfinite(gap)]
    with_stop = first[np.isfinite(first)]
    firsts = [f for f in (first_stopper(r) for r in runs) if f is not None]
    f_gap = np.array([f["gap"] for f in firsts])
    f_fin = f_gap[np.isfinite(f_gap)]
    return dict(
        standing=standing_stats(runs, mg.DURATION if duration is None else duration),
        runs=len(runs), flowing=int((speed >= mg.FLOWING_SPEED).sum()), no_stop=int(np.isnan(first).sum()),
        first_stop_q=_quantiles(with_stop),
        flow_mergers=int(gap.size), flow_minutes=float(sum(
            (r["first_stop"] if math.isfinite(r["first_stop"]) else mg.DURATION) for r in runs) / 60.0),
        gap_q=_quantiles(finite),
        follower_v_median=float(np.nanmedian(fv)) if np.isfinite(fv).any() else math.nan,
        v_mp_q=_quantiles(v_mp),
        x_stop_median=float(np.nanmedian(x_stop)) if np.isfinite(x_stop).any() else math.nan,
        first_stopper=dict(
            runs=len(firsts), gap_q=_quantiles(f_fin),
            gap_ample=int((f_gap >= GAP_EDGES[-2]).sum()),
            v_mp_median=_median(np.array([f["v_mp"] for f in firsts])),
            follower_v_median=float(np.nanmedian([f["follower_v"] for f in firsts])) if firsts else math.nan,
            to_stop_median=_median(np.array([f["t_stop"] - f["t_mp"] for f in firsts])),
            x_stop_median=_median(np.array([f["x_stop"] for f in firsts]))),
        per_phase=[dict(mergers=int((ample & (pbins == b)).sum()),
                        stopped=int((ample & (pbins == b) & stopped).sum())) for b in range(len(PHASE_EDGES) - 1)],
        per_bin=[dict(mergers=int((bins == b).sum()), stopped=int(stopped[bins == b].sum()),
                      v_mp_stopped=_median(v_mp[(bins == b) & stopped]),
                      v_mp_not_stopped=_median(v_mp[(bins == b) & ~stopped]))
                 for b in range(len(GAP_EDGES) - 1)])


def _median(a: np.ndarray) -> float:
    return float(np.median(a)) if a.size else math.nan


def _quantiles(a: np.ndarray) -> dict:
    """{q: the q-th percentile of ``a``} over ``QUANTILES`` (nan for an empty ``a``)."""
    return {q: float(np.percentile(a, q)) if a.size else math.nan for q in QUANTILES}


def bin_label(b: int) -> str:
    lo, hi = GAP_EDGES[b], GAP_EDGES[b + 1]
    return f">= {lo:g} m" if math.isinf(hi) else f"{lo:g}-{hi:g} m"


def markdown(stats: dict) -> str:
    """``stats``: {cell: {"sumo": cell_stats, "fast": cell_stats}} -> the markdown tables (module docstring)."""
    def q(d, fmt="{:.0f}"):
        return " / ".join("nan" if math.isnan(d[k]) else fmt.format(d[k]) for k in QUANTILES)

    lines = ["| cell | side | runs | flowing | no stop in 300 s | first stop p10 / p50 / p90, s | flow-phase mergers "
             "(per min) | lane-1 gap at MP p10 / p50 / p90, m | follower speed p50, m/s | merger speed at MP p10 / p50 / "
             "p90, m/s | stop x p50, m |",
             "|---|---|---:|---:|---:|---|---:|---|---:|---|---:|"]
    def regime_row(s):
        rate = s["flow_mergers"] / s["flow_minutes"] if s["flow_minutes"] > 0 else math.nan
        return (f"{s['runs']} | {s['flowing']} | {s['no_stop']} | {q(s['first_stop_q'])} | {s['flow_mergers']} "
                f"({rate:.1f}) | {q(s['gap_q'], '{:.1f}')} | {s['follower_v_median']:.1f} | {q(s['v_mp_q'], '{:.1f}')} | "
                f"{s['x_stop_median']:.0f}")

    def first_stopper_row(s):
        f = s["first_stopper"]
        return (f"{f['runs']} | {q(f['gap_q'], '{:.1f}')} | {f['gap_ample']} | {f['v_mp_median']:.1f} | "
                f"{f['follower_v_median']:.1f} | {f['to_stop_median']:.1f} | {f['x_stop_median']:.0f}")

    def standing_row(s):
        w = s["standing"]
        return (f"{w['stoppers'] / s['runs']:.1f} | {w['still_there']} | {w['standing_s_per_run']:.0f} | "
                f"{q(w['wait_q'], '{:.1f}')} ({w['wait_mean']:.1f}) | {q(w['v_before_q'], '{:.2f}')} | "
                f"{w['back_gap_median']:.1f} | {w['follower_v_median']:.1f}")

    def queue_row(s):
        w = s["standing"]
        return (f"{w['queue_accel_mean']:.2f} ({q(w['queue_accel_q'], '{:.2f}')}) | {w['queue_ramp_mean']:.2f} | "
                f"{w['stuck_runs']} of {s['runs']} | {w['stuck_s_per_run']:.1f} | {w['stuck_merges']}")

    lines += _side_rows(stats, regime_row)
    lines += ["", "Each run's first stopper (the merger whose stop is the run's first): at the merging point and after:", "",
              f"| cell | side | runs with a stop | lane-1 gap at MP p10 / p50 / p90 (finite), m | gap >= {GAP_EDGES[-2]:g} m "
              "or open | its speed at MP p50, m/s | follower speed p50, m/s | MP to stop p50, s | stop x p50, m |",
              "|---|---|---:|---|---:|---:|---:|---:|---:|"]
    lines += _side_rows(stats, first_stopper_row)
    lines += ["", "Flow-phase mergers by the lane-1 gap they meet at the merging point: share of them, % / of those "
              "that stop, % (count), SUMO | fast:", "",
              "| cell | " + " | ".join(bin_label(b) for b in range(len(GAP_EDGES) - 1)) + " |",
              "|---|" + "---|" * (len(GAP_EDGES) - 1)]
    lines += _share_rows(stats, "per_bin")
    lines += ["", "The same mergers' median speed at the merging point, m/s: of those that stop / of those that do not, "
              "SUMO | fast:", "", lines[-len(stats) - 2], lines[-len(stats) - 1]]
    for cell, sides in stats.items():
        cols = [" \\| ".join(f"{sides[side]['per_bin'][b]['v_mp_stopped']:.1f} / "
                              f"{sides[side]['per_bin'][b]['v_mp_not_stopped']:.1f}" for side in ("sumo", "fast"))
                for b in range(len(GAP_EDGES) - 1)]
        lines.append(f"| {cell} | " + " | ".join(cols) + " |")
    lines += ["", "Every merger that stops on the acceleration lane (the whole run, not only the flow phase): per run, "
              "how many and the seconds they stand in all (still standing at the end counted to the end); of those "
              "that get in, the wait from the first stop, their speed the step before and the lane-1 follower right "
              "after:", "",
              "| cell | side | stoppers per run | still there at the end | standing s per run | wait p10 / p50 / p90 "
              "(mean), s | speed before p10 / p50 / p90, m/s | back gap p50, m | follower speed p50, m/s |",
              "|---|---|---:|---:|---:|---|---|---:|---:|"]
    lines += _side_rows(stats, standing_row)
    lines += ["", f"Queues (vehicles below the queue speed, mean over the run; as merge_grid) and the stuck state: at "
              f"least {STUCK_QUEUE} queued on the acceleration lane while lane 1 over the merging zone runs at "
              f"{FAST_LANE1:g} m/s or more:", "",
              "| cell | side | queue accel. lane (runs p10 / p50 / p90) | queue ramp | runs ever stuck | stuck s per run | "
              "merges while stuck |", "|---|---|---|---:|---:|---:|---:|"]
    lines += _side_rows(stats, queue_row)
    plabels = [f"{PHASE_EDGES[b]:.2f}-{PHASE_EDGES[b + 1]:.2f}" for b in range(len(PHASE_EDGES) - 1)]
    lines += ["", f"Flow-phase mergers meeting a lane-1 gap of {AMPLE_GAP:g} m or more (both neighbours present) by "
              "their phase in it (0: at the follower, 1: at the leader): share of them, % / of those that stop, % "
              "(count), SUMO | fast:", "", "| cell | " + " | ".join(plabels) + " |",
              "|---|" + "---|" * len(plabels)]
    lines += _share_rows(stats, "per_phase")
    return "\n".join(lines) + "\n"


def _side_rows(stats: dict, cells) -> list:
    """One table row per cell and side (SUMO first): ``| cell | side | cells(side's cell_stats) |``."""
    return [f"| {cell} | {side} | {cells(sides[side])} |" for cell, sides in stats.items() for side in ("sumo", "fast")]


def _share_rows(stats: dict, key: str) -> list:
    """Rows of a table of ``cell_stats[key]`` bins: per bin, its share of the bins' mergers and the share of them
    that stop (with the counts), SUMO | fast."""
    rows = []
    for cell, sides in stats.items():
        cols = []
        for b in range(len(sides["sumo"][key])):
            parts = []
            for side in ("sumo", "fast"):
                bins = sides[side][key]
                total, pb = sum(c["mergers"] for c in bins), bins[b]
                share = 100.0 * pb["mergers"] / total if total else math.nan
                stop = 100.0 * pb["stopped"] / pb["mergers"] if pb["mergers"] else math.nan
                parts.append(f"{share:.0f} / {stop:.0f} ({pb['stopped']}/{pb['mergers']})")
            cols.append(" \\| ".join(parts))
        rows.append(f"| {cell} | " + " | ".join(cols) + " |")
    return rows


# --------------------------------------------------------------------------------------------------
def sumo_runs(out: Path, cell, seeds) -> list:
    from zmerge_jax.rollout import Trajectory

    where = Path(out) / "sumo" / mg.cell_name(cell)
    runs = []
    for n in seeds:
        with np.load(where / f"seed_{n}_trajectory.npz") as z:
            runs.append(Trajectory(**{k: z[k] for k in z.files}))
    return runs


def fast_runs(cfg: Config, envs: int, seed: int, grid) -> dict:
    """{cell name: [Trajectory per road]}: the roads of ``merge_grid.fast_grid`` (same keys), recorded."""
    import jax

    from zmerge_jax.calibration import simulate, stack
    from zmerge_jax.rollout import Trajectory
    from zmerge_jax.simulator import Simulator

    base = replace(cfg, traffic=dict(penetration_rate=0.0))
    sim, params = Simulator.from_config(base)
    t = params.traffic
    groups = [params.replace(traffic=t.replace(mainline_flow=t.mainline_flow * m, ramp_flow=t.ramp_flow * r))
              for m, r in grid]
    steps = int(round(mg.DURATION / base.sim.step_length))
    _, traj = jax.device_get(simulate(sim, stack(groups), jax.random.PRNGKey(seed), envs, steps, record=True))
    return {mg.cell_name(c): [Trajectory(*(np.asarray(getattr(traj, f))[g, e] for f in ("x", "v", "lane", "active")))
                              for e in range(envs)] for g, c in enumerate(grid)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sumo_validate.merge_events", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(mg.DEFAULT_CONFIG))
    ap.add_argument("--out", required=True, help="results folder (SUMO traces in <out>/sumo/<cell>/, as merge_grid)")
    ap.add_argument("--seeds", default="1001-1010", help="SUMO seeds, 'A-B' or 'a,b,c' (default %(default)s)")
    ap.add_argument("--envs", type=int, default=32, help="fast roads per cell (default %(default)s)")
    ap.add_argument("--fast-seed", type=int, default=7)
    ap.add_argument("--mainline", type=float, nargs="+", default=list(mg.MAINLINE_FACTORS))
    ap.add_argument("--ramp", type=float, nargs="+", default=list(mg.RAMP_FACTORS))
    ap.add_argument("--workers", type=int, default=1, help="SUMO processes for missing seeds")
    ap.add_argument("--markdown", help="also write the tables here")
    ap.add_argument("--json", help="also write the per-cell statistics here")
    args = ap.parse_args(argv)
    try:
        seeds = mg.parse_seeds(args.seeds)
    except ValueError as e:
        ap.error(str(e))
    if args.envs < 1:
        ap.error(f"--envs {args.envs}: give at least 1 road per cell")
    cfg = load_config(args.config)
    grid = mg.cells(args.mainline, args.ramp)
    mg.sumo_grid(args.config, seeds, Path(args.out), grid=grid, workers=args.workers)
    geo = Geometry.from_config(cfg)
    fast = fast_runs(cfg, args.envs, args.fast_seed, grid)
    stats = {}
    for cell in grid:
        name = mg.cell_name(cell)
        stats[name] = dict(sumo=cell_stats([run_record(t, geo) for t in sumo_runs(Path(args.out), cell, seeds)]),
                           fast=cell_stats([run_record(t, geo) for t in fast[name]]))
    text = markdown(stats)
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(stats, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
