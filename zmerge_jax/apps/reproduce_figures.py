"""The figures of ``zmerge reproduce`` (PNG), drawn from the units' files in ``--out/units/sumo/``.

- ``speed_over_time.png``: average speed of all vehicles on the segment over time per method at the figure PR
  (mean over training x SUMO seeds, 10 s moving average);
- ``space_time.png``: average speed over time and position in the pre-merging and merging zones per method
  (first training seed, first SUMO seed, figure PR);
- ``acceleration_profiles.png``: the ramp vehicle (top) and the mainline vehicle (bottom) with the largest
  variation of acceleration among those injected near 200, 290 and 360 s, per method;
- ``queue_length.png``: mean queue length against PR per method (pre-merging and acceleration lane);
- ``decision_time.png``: CDF of the decision latency (all agents of a step) and of the closed-loop step.
"""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from zmerge_jax.apps.reproduce import (COLORS, LABELS, MIN_DURATION, PAPER_DECISION_MS, PROFILE_TIMES,  # noqa: E402
                                       PROFILE_WINDOW, REFERENCES, figure_pr)
from zmerge_jax.metrics import accel_labels, accel_thresholds  # noqa: E402

SMOOTH_S = 10.0       # s, moving average of the speed over time
SPACE_BIN_M = 10.0    # m, space-time cells
TIME_BIN_S = 5.0      # s
MIN_LIFE_S = 2.0      # s: a profiled vehicle has been on the segment at least this long


def _finished(units, label, pr):
    return [u for u in units if u.kind == "sumo" and u.label == label and u.pr == pr and u.status in ("done", "cached")]


def _series(unit, out: Path) -> dict | None:
    path = unit.dir(out) / f"seed_{unit.sumo_seed}_series.csv"
    if not path.is_file():
        return None
    table = np.genfromtxt(path, delimiter=",", names=True)
    return {name: np.atleast_1d(table[name]) for name in table.dtype.names}


def _trajectory(unit, out: Path):
    path = unit.dir(out) / f"seed_{unit.sumo_seed}_trajectory.npz"
    if not path.is_file():
        return None
    with np.load(path) as z:
        return {k: z[k] for k in ("x", "v", "lane", "active")}


def _labels(plan):
    return list(plan.methods) + list(REFERENCES)


def speed_over_time(plan, units, step_length: float, path: Path) -> Path:
    pr = figure_pr(plan.prs)
    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    w = max(1, int(round(SMOOTH_S / step_length)))
    for label in _labels(plan):
        curves = []
        for u in _finished(units, label, pr):
            s = _series(u, plan.out)
            if s is not None:
                curves.append(np.divide(s["speed_sum"], s["active"], out=np.full_like(s["active"], np.nan),
                                        where=s["active"] > 0))
        if not curves:
            continue
        n = min(len(c) for c in curves)
        stack = np.stack([c[:n] for c in curves])
        runs = np.isfinite(stack).sum(axis=0)  # a run with no vehicle on the segment at a step has no speed there
        mean = np.divide(np.nansum(stack, axis=0), runs, out=np.full(n, np.nan), where=runs > 0)
        smooth = np.convolve(np.nan_to_num(mean), np.ones(w) / w, mode="valid")
        t = (np.arange(len(smooth)) + w - 1) * step_length
        ax.plot(t, smooth, color=COLORS[label], label=f"{LABELS[label]} ({len(curves)} runs)",
                ls="-" if label in plan.methods else "--")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"average speed [m/s] ({SMOOTH_S:g} s moving average)")
    ax.set_title(f"Average speed of all vehicles on the segment, PR {100 * pr:g} % (SUMO)")
    ax.legend(fontsize=8, ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def space_time(plan, units, cfg, path: Path) -> Path:
    """Mean speed per (time, position) cell over every lane, pre-merging zone to the end of the acceleration lane."""
    pr, r = figure_pr(plan.prs), cfg.road
    dt = cfg.sim.step_length
    panels = []
    for label in _labels(plan):
        traced = [u for u in _finished(units, label, pr) if u.trace]
        traj = _trajectory(traced[0], plan.out) if traced else None
        if traj is not None:
            panels.append((label, traj))
    x_edges = np.arange(r.warmup_end, r.accel_lane_end + SPACE_BIN_M, SPACE_BIN_M)
    fig, axes = plt.subplots(1, max(1, len(panels)), figsize=(3.3 * max(1, len(panels)), 3.8), sharey=True,
                             constrained_layout=True, squeeze=False)
    im = None
    for ax, (label, traj) in zip(axes[0], panels):
        T = traj["x"].shape[0]
        t_edges = np.arange(0.0, T * dt + TIME_BIN_S, TIME_BIN_S)
        t = np.broadcast_to((np.arange(T) * dt)[:, None], traj["x"].shape)
        m = traj["active"].astype(bool) & (traj["x"] >= x_edges[0]) & (traj["x"] <= x_edges[-1])
        total, _, _ = np.histogram2d(t[m], traj["x"][m], bins=(t_edges, x_edges), weights=traj["v"][m])
        count, _, _ = np.histogram2d(t[m], traj["x"][m], bins=(t_edges, x_edges))
        speed = np.divide(total, count, out=np.full_like(total, np.nan), where=count > 0)
        im = ax.imshow(speed.T, origin="lower", aspect="auto", cmap="RdYlGn", vmin=0.0, vmax=r.speed_limit,
                       extent=(t_edges[0], t_edges[-1], x_edges[0], x_edges[-1]))
        ax.axhline(r.merge_start, color="k", lw=0.8, ls="--")
        ax.set_title(LABELS[label])
        ax.set_xlabel("time [s]")
    axes[0][0].set_ylabel(f"position [m] (pre-merging {r.warmup_end:g}-{r.merge_start:g}, merging "
                          f"{r.merge_start:g}-{r.accel_lane_end:g})")
    if im is not None:
        fig.colorbar(im, ax=axes, label="average speed [m/s]")
    fig.suptitle(f"Space-time diagram of the average speed, PR {100 * pr:g} %, SUMO seed {plan.sumo_seeds[0]}")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def vehicles(traj) -> list[tuple[int, int, int]]:
    """(slot, first step, last step + 1) of every vehicle: each unbroken run of a slot's ``active``."""
    active = traj["active"].astype(bool)
    out = []
    for slot in range(active.shape[1]):
        a = np.concatenate([[False], active[:, slot], [False]]).astype(np.int8)
        starts, ends = np.flatnonzero(np.diff(a) == 1), np.flatnonzero(np.diff(a) == -1)
        out += [(slot, s, e) for s, e in zip(starts, ends)]
    return out


def profile_times(duration: float) -> tuple:
    """The paper's 200, 290, 360 s, scaled into shorter runs (``--quick``)."""
    return PROFILE_TIMES if duration >= MIN_DURATION else tuple(t * duration / MIN_DURATION for t in PROFILE_TIMES)


def pick_profile(traj, dt: float, t_inject: float, ramp: bool):
    """(x, a) of the ramp (or mainline) vehicle injected within PROFILE_WINDOW of ``t_inject`` whose
    acceleration varies most (std), or None."""
    best, best_std = None, -1.0
    for slot, s, e in vehicles(traj):
        if abs(s * dt - t_inject) > PROFILE_WINDOW or (e - s) * dt < MIN_LIFE_S:
            continue
        if (int(traj["lane"][s, slot]) == 0) != ramp:
            continue
        a = np.diff(traj["v"][s:e, slot]) / dt
        if a.std() > best_std:
            best, best_std = (traj["x"][s + 1:e, slot], a), float(a.std())
    return best


def acceleration_profiles(plan, units, cfg, path: Path) -> Path:
    pr, dt = figure_pr(plan.prs), cfg.sim.step_length
    times = profile_times(plan.duration)
    thresholds = accel_thresholds(cfg.metrics)
    fig, axes = plt.subplots(2, len(times), figsize=(4.2 * len(times), 6.5), sharey=True, constrained_layout=True)
    for label in list(plan.methods) + ["hv"]:
        traced = [u for u in _finished(units, label, pr) if u.trace]
        traj = _trajectory(traced[0], plan.out) if traced else None
        if traj is None:
            continue
        for row, ramp in enumerate((True, False)):
            for col, t_inj in enumerate(times):
                picked = pick_profile(traj, dt, t_inj, ramp)
                if picked is not None:
                    axes[row, col].plot(picked[0], picked[1], color=COLORS[label], label=LABELS[label], lw=1.1)
    for row, who in enumerate(("ramp vehicle", "mainline vehicle")):
        for col, t_inj in enumerate(times):
            ax = axes[row, col]
            for thr, ls in zip(thresholds, (":", "--")):
                ax.axhline(thr, color="grey", lw=0.7, ls=ls)
                ax.axhline(-thr, color="grey", lw=0.7, ls=ls)
            ax.axvspan(cfg.road.merge_start, cfg.road.accel_lane_end, color="khaki", alpha=0.3, lw=0)
            ax.set_title(f"{who} injected near {t_inj:.0f} s")
            ax.set_xlabel("position [m] (shaded: merging zone)")
            if col == 0:
                ax.set_ylabel("acceleration [m/s^2] (lines: ±{comfort}, ±{acceptable})".format(**accel_labels(thresholds)))
            ax.legend(fontsize=7)
    fig.suptitle(f"Acceleration profiles, largest variation among the vehicles injected within ±{PROFILE_WINDOW:g} s, "
                 f"PR {100 * pr:g} %, SUMO seed {plan.sumo_seeds[0]}")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def queue_length(plan, results, path: Path) -> Path:
    agg = results["aggregate"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, (key, title) in zip(axes, (("queue_premerge_mean", "pre-merging zone (mainline)"),
                                       ("queue_accel_lane_mean", "acceleration lane"))):
        for label in _labels(plan):
            rows = [(pr, agg.get(label, {}).get(f"{pr:g}", {}).get(key)) for pr in plan.prs]
            rows = [(100 * pr, c["mean"], c["std"]) for pr, c in rows if c and math.isfinite(c["mean"])]
            if rows:
                x, m, s = zip(*rows)
                ax.errorbar(x, m, yerr=s, color=COLORS[label], label=LABELS[label], marker="o", capsize=3,
                            ls="-" if label in plan.methods else "--")
        ax.set_xlabel("penetration rate [%]")
        ax.set_ylabel("mean queue length [vehicles below 2 m/s]")
        ax.set_title(title)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def decision_time(plan, units, path: Path) -> Path:
    pr = figure_pr(plan.prs)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, (col, title) in zip(axes, (("decision_ms", "decision (all agents of a step)"),
                                       ("step_ms", "closed-loop step (decision + SUMO + observation)"))):
        for label in list(plan.methods) + ["rule"]:
            samples = [s[col][1:] for u in _finished(units, label, pr) if (s := _series(u, plan.out)) is not None]
            if samples:
                v = np.sort(np.concatenate(samples))
                ax.plot(v, np.arange(1, v.size + 1) / v.size, color=COLORS[label], label=LABELS[label])
        ax.axvline(PAPER_DECISION_MS["p90_below"], color="k", ls=":", lw=0.8, label="paper: p90 below 16 ms")
        ax.axvline(PAPER_DECISION_MS["mean"], color="k", ls="--", lw=0.8, label="paper: mean 11.70 ms")
        ax.set_xscale("log")
        ax.set_xlabel("time per step [ms]")
        ax.set_ylabel("CDF")
        ax.set_title(f"{title}, PR {100 * pr:g} %")
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_all(plan, units, results) -> list[Path]:
    from zmerge_jax.config import load_config

    cfg = load_config(plan.config, list(plan.overrides))
    out = plan.out
    return [speed_over_time(plan, units, cfg.sim.step_length, out / "speed_over_time.png"),
            space_time(plan, units, cfg, out / "space_time.png"),
            acceleration_profiles(plan, units, cfg, out / "acceleration_profiles.png"),
            queue_length(plan, results, out / "queue_length.png"),
            decision_time(plan, units, out / "decision_time.png")]
