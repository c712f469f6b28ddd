"""Sim-to-sim parity probes: the same scenario in zmerge_jax and in SUMO, side by side.

    python -m sumo_validate.parity platoon [--json]
    python -m sumo_validate.parity traffic [--seeds 3] [--duration 300] [--envs 8] [--json]
    python -m sumo_validate.parity scenes [--only NAME ...] [--set key=value] [--json]

``platoon``: one mainline lane, a scripted leader (speed profile applied exactly in both: SUMO speedMode 32
+ setSpeed, zmerge ``VehicleControl``) and IDM followers from the same initial state; the trajectories of
both simulators, their largest position and speed differences per vehicle. Both run the same IDM
equations (docs/sumo_reference.md), so what remains is floating point: zmerge computes in float32 (a position near
x = 1 km is resolved to 6e-5 m, a speed near 25 m/s to 2e-6 m/s), SUMO in float64.

``scenes``: the scripted merge scenes of ``sumo_validate.scenes`` (one merger, a lane-1 stream) in both.

``traffic``: human-driven traffic (PR 0) at the config's demand: SUMO seeds through the twin
(``sumo_validate.evaluate``) beside zmerge environments (``zmerge_jax.rollout``), the same metric definitions.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config, replace

from sumo_validate.settings import SumoSettings

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
PLATOON_ROAD = dict(length=2000.0, warmup_end=50.0, merge_start=1800.0, accel_lane_end=1900.0, ramp_length=100.0,
                    mainline_lanes=1)
PLATOON_LEADER_X = 300.0     # m, front bumper of the leader at t = 0
PLATOON_GAP = 40.0           # m, initial bumper gaps
PLATOON_SPEED = 25.0         # m/s, initial speed of every vehicle
PLATOON_FOLLOWERS = 4
PER_RUN_TOTALS = ("vehicle_steps", "collisions", "ramp_resolved", "ramp_inserted")
TRAFFIC_METRICS = (
    ("average_speed_mps", "mean speed, m/s", "{:.2f}"),
    ("mean_vehicles_on_road", "vehicles on the segment", "{:.1f}"),
    ("inflow_veh_per_h", "inflow (inserted), veh/h", "{:.0f}"),
    ("outflow_veh_per_h", "outflow, veh/h", "{:.0f}"),
    ("backlog_final_mean", "insertion backlog at the end, veh", "{:.0f}"),
    ("queue_accel_lane_mean", "queue, acceleration lane, veh", "{:.2f}"),
    ("queue_premerge_mean", "queue, pre-merging mainline, veh", "{:.2f}"),
    ("queue_ramp_mean", "queue, on-ramp, veh", "{:.2f}"),
    ("ramp_success_rate_pct", "ramp success rate, %", "{:.1f}"),
    ("ramp_inserted", "ramp vehicles inserted per run", "{:.1f}"),
    ("ramp_resolved", "ramp vehicles resolved per run", "{:.1f}"),
    ("mean_abs_accel_mps2", "|a| mean, m/s^2", "{:.2f}"),
    ("share_above_comfort_pct", "|a| > 1.47 m/s^2, %", "{:.1f}"),
    ("lane_changes_per_veh", "lane changes per vehicle", "{:.3f}"),
)


def leader_profile(num_steps: int, dt: float) -> np.ndarray:
    """(T,) leader speeds: 25 m/s for 5 s, -3 m/s^2 to 10 m/s, 10 m/s for 5 s, +1.5 m/s^2 back to 25 m/s."""
    t = np.arange(1, num_steps + 1) * dt
    v = np.full(num_steps, PLATOON_SPEED)
    v = np.where(t > 5.0, np.maximum(PLATOON_SPEED - 3.0 * (t - 5.0), 10.0), v)
    return np.where(t > 15.0, np.minimum(10.0 + 1.5 * (t - 15.0), PLATOON_SPEED), v)


def platoon_config(cfg: Config) -> Config:
    return replace(cfg, road=PLATOON_ROAD, traffic=dict(mainline_flow=0.0, ramp_flow=0.0, max_vehicles=8))


def platoon_initial(cfg: Config):
    """(x (K,), v (K,)) of the leader and its followers, leader first."""
    spacing = PLATOON_GAP + cfg.driver.length
    x = PLATOON_LEADER_X - spacing * np.arange(PLATOON_FOLLOWERS + 1)
    return x, np.full(x.shape, PLATOON_SPEED)


def platoon_zmerge(cfg: Config, profile: np.ndarray):
    """(x (T, K), v (T, K)) from zmerge_jax's simulator."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.simulator import Simulator
    from zmerge_jax.types import VehicleControl

    sim, params = Simulator.from_config(cfg)
    x0, v0 = platoon_initial(cfg)
    k = x0.shape[0]
    state = sim.state_from_arrays(params, x0, v0, np.ones(k, np.int32))
    mask = jnp.zeros(sim.num_slots, bool).at[0].set(True)

    def body(s, speed):
        control = VehicleControl.none(sim.num_slots).replace(speed=jnp.zeros(sim.num_slots).at[0].set(speed),
                                                             speed_mask=mask)
        s, _ = sim.step(jax.random.PRNGKey(0), s, params, control)
        return s, (s.vehicles.x[:k], s.vehicles.v[:k])

    _, (x, v) = jax.jit(lambda s, p: jax.lax.scan(body, s, p))(state, jnp.asarray(profile, jnp.float32))
    return np.asarray(x, np.float64), np.asarray(v, np.float64)


def platoon_sumo(cfg: Config, profile: np.ndarray, settings: SumoSettings = SumoSettings()):
    """(x (T, K), v (T, K)) from SUMO on the network built from ``cfg``."""
    from sumo_validate.network import HV_TYPE, MAIN, build_scenario
    from sumo_validate.settings import import_sumo

    ts, _ = import_sumo()
    scenario = build_scenario(cfg, settings, duration=len(profile) * cfg.sim.step_length + 1.0)
    x0, v0 = platoon_initial(cfg)
    ids = [f"p{i}" for i in range(len(x0))]
    ts.start(scenario.sumo_args(seed=0))
    try:
        for vid, x, v in zip(ids, x0, v0):
            ts.vehicle.add(vid, f"r_{MAIN}", typeID=HV_TYPE, departLane="0", departPos=str(x), departSpeed=str(v))
        ts.simulationStep()  # insertion: nobody moves
        ts.vehicle.setSpeedMode(ids[0], settings.av_speed_mode)
        xs, vs = [], []
        for speed in profile:
            ts.vehicle.setSpeed(ids[0], float(speed))
            ts.simulationStep()
            row = [(scenario.lane_map[ts.vehicle.getLaneID(v)], ts.vehicle.getLanePosition(v), ts.vehicle.getSpeed(v))
                   for v in ids]
            xs.append([off + pos for (_, off), pos, _ in row])
            vs.append([speed for _, _, speed in row])
    finally:
        ts.close()
    return np.asarray(xs), np.asarray(vs)


def platoon(cfg: Config, duration: float = 30.0, settings: SumoSettings = SumoSettings()) -> dict:
    """Both simulators on the scripted platoon; largest |dx| and |dv| per vehicle and overall."""
    pcfg = platoon_config(cfg)
    profile = leader_profile(int(round(duration / pcfg.sim.step_length)), pcfg.sim.step_length)
    xz, vz = platoon_zmerge(pcfg, profile)
    xs, vs = platoon_sumo(pcfg, profile, settings)
    dx, dv = np.abs(xz - xs).max(axis=0), np.abs(vz - vs).max(axis=0)
    return dict(steps=len(profile), vehicles=len(dx), max_dx_m=dx.tolist(), max_dv_mps=dv.tolist(),
                max_dx_overall_m=float(dx.max()), max_dv_overall_mps=float(dv.max()),
                min_follower_speed_sumo=float(vs[:, 1:].min()), min_follower_speed_zmerge=float(vz[:, 1:].min()),
                final_x_sumo=xs[-1].tolist(), final_x_zmerge=xz[-1].tolist())


def traffic(config: str | Path = DEFAULT_CONFIG, overrides: tuple = (), seeds: int = 3, duration: float = 300.0,
            envs: int = 8, settings: SumoSettings = SumoSettings(), out: Path | None = None) -> dict:
    """HV traffic (PR 0) of ``config`` + ``overrides`` in both simulators (module docstring)."""
    import tempfile

    import jax

    from zmerge_jax.metrics import summarize
    from zmerge_jax.rollout import rollout
    from zmerge_jax.simulator import Simulator
    from sumo_validate.evaluate import EvalSpec, run_seeds

    overrides = tuple(overrides) + ("traffic.penetration_rate=0.0",)
    spec = EvalSpec(config=str(config), overrides=overrides, policy="keep", duration=duration, settings=settings)
    out = Path(out or tempfile.mkdtemp(prefix="zmerge_parity_"))
    sumo = run_seeds(spec, list(range(1, seeds + 1)), out, workers=min(seeds, 2), show_progress=False)
    hv = load_config(config, list(overrides))
    sim, params = Simulator.from_config(hv)
    steps = int(round(duration / hv.sim.step_length))
    _, metrics = rollout(sim, jax.random.PRNGKey(hv.seed), params, envs, steps)
    zmerge = summarize({k: np.asarray(v).sum(axis=0) for k, v in metrics.items()}, envs, steps, hv.sim.step_length)
    zmerge.update({k: zmerge[k] / envs for k in PER_RUN_TOTALS})  # totals over envs -> per run, as SUMO's per seed
    return dict(sumo=sumo["aggregate"], zmerge=zmerge, seeds=seeds, envs=envs, duration=duration,
                failed=sumo["failed"], sumo_results=str(out / "results.json"))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["scenes"]:
        from sumo_validate import scenes
        return scenes.main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m sumo_validate.parity", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("probe", choices=("platoon", "traffic", "scenes"))
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--duration", type=float, default=None, help="s (default: 30 platoon, 300 traffic)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    if args.probe == "platoon":
        result = platoon(cfg, args.duration or 30.0)
        if not args.json:
            print(f"platoon: leader + {result['vehicles'] - 1} IDM followers, {result['steps']} steps of "
                  f"{cfg.sim.step_length} s")
            for i, (dx, dv) in enumerate(zip(result["max_dx_m"], result["max_dv_mps"])):
                print(f"  vehicle {i}: max |dx| {dx:.2e} m, max |dv| {dv:.2e} m/s")
            print(f"  slowest follower: SUMO {result['min_follower_speed_sumo']:.3f} m/s, "
                  f"zmerge {result['min_follower_speed_zmerge']:.3f} m/s")
    else:
        result = traffic(args.config, (), args.seeds, args.duration or 300.0, args.envs)
        if not args.json:
            print(f"HV traffic (PR 0), {result['duration']:.0f} s: SUMO {result['seeds']} seeds (mean +- std) | "
                  f"zmerge {result['envs']} envs")
            for key, label, fmt in TRAFFIC_METRICS:
                s = result["sumo"].get(key, {})
                print(f"  {label:<36} {fmt.format(s.get('mean', float('nan'))):>8} +- "
                      f"{fmt.format(s.get('std', float('nan'))):<7} | {fmt.format(result['zmerge'][key]):>8}")
    if args.json:
        print(json.dumps(result, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
