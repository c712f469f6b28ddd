"""The sim-to-sim tables: metric labels, SUMO beside the fast simulator metric by metric, Markdown.

``gap_rows`` lines up SUMO summaries (``sweeps.sumo_traffic``) and fast ones (``calibration.fast_traffic``)
per demand level and metric; ``gap_markdown`` writes them as a table; ``mean_abs_gaps`` condenses them in
units of the calibration's tolerances.
"""
from __future__ import annotations

import math

import numpy as np

from sumo_validate.parity import TRAFFIC_METRICS

# (label, format) of each metric the sim-to-sim tables show: the parity study's traffic labels, and these.
METRIC_LABELS = {key: (label, fmt) for key, label, fmt in TRAFFIC_METRICS} | {
    "ramp_success_rate_pct": ("ramp success, %", "{:.1f}"),
    "merge_x_mean_m": ("mean merge position x, m", "{:.1f}"),
    "av_average_speed_mps": ("AV mean speed, m/s", "{:.2f}"),
    "av_collision_rate_pct": ("AV collisions, %", "{:.2f}"),
    "reward_per_agent_step": ("reward per agent-step", "{:.3f}"),
    "invalid_action_share_pct": ("actions replaced by the profiler, %", "{:.1f}"),
}


def metric_rows(*keys) -> tuple:
    """(key, label, format) rows of ``keys`` for the tables (``METRIC_LABELS``)."""
    return tuple((key,) + METRIC_LABELS[key] for key in keys)


GAP_METRICS = metric_rows("average_speed_mps", "outflow_veh_per_h", "mean_vehicles_on_road", "queue_accel_lane_mean",
                          "queue_premerge_mean", "queue_ramp_mean", "ramp_success_rate_pct", "merge_x_mean_m",
                          "lane_changes_per_veh", "mean_abs_accel_mps2")


TRANSFER_METRICS = metric_rows("ramp_success_rate_pct", "average_speed_mps", "av_average_speed_mps",
                               "av_collision_rate_pct", "share_above_comfort_pct", "reward_per_agent_step",
                               "invalid_action_share_pct")

def gap_rows(sumo: dict, fast: dict, metrics=GAP_METRICS) -> list:
    """Per demand level and metric: SUMO mean and std, each fast variant (``fast``: {name: {factor: summary}})
    and its gap (fast - SUMO)."""
    rows = []
    for factor, s in sumo.items():
        for key, label, fmt in metrics:
            row = dict(demand=factor, metric=key, label=label, fmt=fmt, sumo=s["mean"].get(key, math.nan),
                       sumo_std=s["std"].get(key, math.nan))
            for name, f in fast.items():
                row[name] = f[factor][key]
                row[f"{name}_gap"] = f[factor][key] - row["sumo"]
            rows.append(row)
    return rows


def gap_markdown(rows: list, variants: tuple) -> str:
    """A Markdown table of ``gap_rows``."""
    head = "| demand | metric | SUMO (mean +- std) | " + " | ".join(f"{v} | gap" for v in variants) + " |"
    lines = [head, "|" + "---|" * (3 + 2 * len(variants))]
    for r in rows:
        f = r["fmt"]
        cells = [f"x{r['demand']:g}", r["label"], f"{f.format(r['sumo'])} +- {f.format(r['sumo_std'])}"]
        for v in variants:
            cells += [f.format(r[v]), ("+" if r[f"{v}_gap"] >= 0 else "") + f.format(r[f"{v}_gap"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def mean_abs_gaps(rows: list, variants: tuple, metrics: tuple, tolerances: tuple) -> dict:
    """Per variant and metric: the mean over demand levels of |gap| / tolerance."""
    tol = dict(zip(metrics, tolerances))
    out = {}
    for v in variants:
        out[v] = {}
        for m in metrics:
            gaps = [abs(r[f"{v}_gap"]) / tol[m] for r in rows if r["metric"] == m and math.isfinite(r[f"{v}_gap"])]
            out[v][m] = float(np.mean(gaps)) if gaps else math.nan
    return out
