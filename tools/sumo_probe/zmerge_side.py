"""The zmerge side of the probe's table (docs/model.md): the same figures from the fast simulator.

    .venv/bin/python tools/sumo_probe/zmerge_side.py [--envs 8]
"""
import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.rollout import rollout  # noqa: E402
from zmerge_jax.simulator import Simulator  # noqa: E402

parser = argparse.ArgumentParser()
parser.add_argument("--envs", type=int, default=8)
parser.add_argument("--steps", type=int, default=3000)
args = parser.parse_args()
cfg = load_config(Path(__file__).resolve().parents[2] / "configs/default.yaml", ["traffic.penetration_rate=0.0"])
sim, params = Simulator.from_config(cfg)
final, m = rollout(sim, jax.random.PRNGKey(0), params, args.envs, args.steps)
c = {f.name: np.asarray(getattr(final.counters, f.name), float) for f in dataclasses.fields(final.counters)}
speed = np.asarray(m["speed_sum"]) / np.maximum(np.asarray(m["active"]), 1)  # (E, T)
window = int(30 / cfg.sim.step_length)
windows = speed.reshape(args.envs, -1, window).mean(axis=2).mean(axis=0)
minutes = args.steps * cfg.sim.step_length
print(f"{args.envs} envs x {minutes:.0f} s, HV traffic at the default demand (means per env)")
print(f"mainline inserted per lane: {(c['inserted'] - c['ramp_inserted']).mean() / cfg.road.mainline_lanes:.1f}")
print(f"outflow veh/h: {c['exited'].mean() / minutes * 3600:.0f}")
print(f"ramp inserted: {c['ramp_inserted'].mean():.1f}; merged: {c['ramp_merged'].mean():.1f}")
stopped = c["ramp_failed"]  # counted when they first stop (no collisions in HV traffic)
print(f"ramp vehicles that stopped on the acceleration lane: {stopped.mean():.1f} "
      f"({100 * stopped.sum() / c['ramp_inserted'].sum():.0f} % of ramp inserted)")
print("mean speed per 30 s window:", " ".join(f"{w:.1f}" for w in windows), f"| mean {windows.mean():.2f}")
print(f"mean vehicles on the road: {np.asarray(m['active']).mean():.1f}")
