"""Figures: a space-time diagram of one environment and the speed over time."""
from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt  # figures are only saved: any backend, Agg where there is no display
import numpy as np


def space_time_axes(axes, traj, step_length: float, speed_limit: float, num_lanes: int, label: str = ""):
    """Draw ``traj`` into ``axes`` (one per lane, left lane first): (time, x) coloured by speed."""
    x, v, lane, active = (np.asarray(a) for a in (traj.x, traj.v, traj.lane, traj.active))
    t = np.broadcast_to(np.arange(x.shape[0])[:, None] * step_length, x.shape)
    sc = None
    for ln, ax in zip(range(num_lanes - 1, -1, -1), axes):
        m = active & (lane == ln)
        sc = ax.scatter(t[m], x[m], c=v[m], s=0.3, cmap="RdYlGn", vmin=0.0, vmax=speed_limit, rasterized=True)
        name = "lane 0 (ramp + acceleration lane)" if ln == 0 else f"lane {ln}"
        ax.set_title(f"{label}: {name}" if label else name, fontsize=9)
        ax.set_xlabel("time [s]")
    axes[0].set_ylabel("x [m]")
    return sc


def space_time_diagram(traj, step_length: float, speed_limit: float, num_lanes: int, path: Path) -> Path:
    """Scatter of (time, x) coloured by speed, one panel per lane (lane 0 = ramp + acceleration lane)."""
    return space_time_grid({"": traj}, step_length, speed_limit, num_lanes, path)


def space_time_grid(trajs: dict, step_length: float, speed_limit: float, num_lanes: int, path: Path | None = None):
    """One row of lane panels per entry of ``trajs`` (label -> Trajectory), e.g. SUMO above the fast simulator.
    Saved to ``path`` when given; returns the path, or the figure when there is none."""
    rows = len(trajs)
    fig, axes = plt.subplots(rows, num_lanes, figsize=(4.2 * num_lanes, 3.8 * rows), sharey=True, sharex=True,
                             constrained_layout=True, squeeze=False)
    sc = None
    for row, (label, traj) in zip(axes, trajs.items()):
        sc = space_time_axes(row, traj, step_length, speed_limit, num_lanes, label)
    fig.colorbar(sc, ax=axes, label="speed [m/s]")
    if path is None:
        return fig
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def speed_over_time(series: dict, step_length: float, path: Path) -> Path:
    """Mean speed of the vehicles on the segment per step (over all environments) and vehicles on the road."""
    active = np.asarray(series["active"], dtype=float)
    speed = np.divide(np.asarray(series["speed_sum"], dtype=float), active, out=np.full_like(active, np.nan),
                      where=active > 0)
    t = np.arange(active.shape[0]) * step_length
    fig, ax = plt.subplots(figsize=(7, 3.5), constrained_layout=True)
    ax.plot(t, speed, lw=1.0, color="tab:blue")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("average speed [m/s]", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(t, active / max(1, series.get("num_envs", 1)), lw=0.8, color="tab:gray")
    ax2.set_ylabel("vehicles on the segment (per env)", color="tab:gray")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
