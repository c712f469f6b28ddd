"""Fast-simulator throughput: HV traffic at the default demand for 1, 64, 1024 and 4096 environments.

A vehicle-step is one vehicle on the road (an active slot) advanced by one step. Each size is warmed
up first (compile + filling the road), then timed over ``--steps`` steps. Beside every measurement,
in the same process, a *reference kernel* runs on the same states: a bare single-pass IDM step with the
leader found by one packed-key sort and no lane changes, insertion or metrics. The ratio
full/reference is what to compare across machines and days. ``--profile`` times each stage of the
step separately (sort, movement planning, collision check, lane changes, insertion, metrics).

    python benchmarks/sim_throughput.py [--envs 1 64 1024 4096] [--steps 500] [--json] [--profile] [--clock process]

``--clock process`` times with this process's CPU clock (all its threads) instead of wall time: steadier
where other jobs share the cores, though separate runs still differ by about 10 % under a load of 8 to 10
(BENCHMARKS.md 2026-12-16); ``benchmarks/step_versions.py`` compares versions within one process.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _devices  # noqa: E402,F401  (--host-devices, before JAX starts)

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.dynamics import idm  # noqa: E402
from zmerge_jax.dynamics.neighbours import sort_keys  # noqa: E402
from zmerge_jax.rollout import ChunkedRollout  # noqa: E402
from zmerge_jax.simulator import Simulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def reference_kernel(sim: Simulator, params, num_steps: int):
    """Bare IDM on (lane, x)-sorted slots: the cost floor of any step that must find leaders."""
    layout, d = sim.layout, params.driver
    dt = params.sim.step_length
    v0 = idm.desired_speed(d, params.road.speed_limit)

    def one(veh):
        def body(veh, _):
            keys = sort_keys(layout, veh.active, veh.lane, veh.x)
            # The leader by jnp.searchsorted and plain indexing, as in every earlier release of this
            # benchmark (the simulator's own search has changed since; the reference must not).
            query = layout.pack(veh.lane, veh.x, jnp.full((sim.num_slots,), 2 ** layout.slot_bits - 1))
            pos = jnp.searchsorted(keys, query, side="right", method="scan_unrolled")
            lead_key = keys[jnp.clip(pos, 0, sim.num_slots - 1)]
            has_lead = veh.active & (pos < sim.num_slots) & (layout.lane(lead_key) == veh.lane)
            li = layout.slot(lead_key)
            # the float power as every earlier release computed it (idm.free_term squares at delta 4 since session 21)
            free = (veh.v / jnp.maximum(v0, idm.NUMERICAL_EPS)) ** d.delta
            v_safe = idm.follow_speed(d, veh.v, veh.x[li] - d.length - veh.x, veh.v[li], has_lead, v0,
                                      veh.min_gap, dt, free)
            v_next = idm.finalize_speed(d, veh.v, v_safe, v0, dt)
            # keep the road filled: wrap positions so the active count stays that of the input states
            x = jnp.where(veh.active, jnp.mod(veh.x + v_next * dt, params.road.accel_lane_end), veh.x)
            return veh.replace(x=x, v=v_next), jnp.sum(veh.active)
        return jax.lax.scan(body, veh, None, length=num_steps)

    return jax.jit(jax.vmap(one))


CLOCKS = {"wall": time.perf_counter, "process": time.process_time}  # process: this process's CPU time, all threads
CLOCK = CLOCKS["wall"]


def time_call(fn, *args, repeat=3):
    jax.block_until_ready(fn(*args))  # compile / warm
    best = float("inf")
    out = None
    for _ in range(repeat):
        t0 = CLOCK()
        out = jax.block_until_ready(fn(*args))
        best = min(best, CLOCK() - t0)
    return best, out


def require_positive(parser: argparse.ArgumentParser, args, *names: str) -> None:
    """A clear error for each of ``names`` (``--name`` options) below 1."""
    for name in names:
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")


def warmed_roads(config: str, num_envs: int, warmup: int):
    """(sim, params, states): ``num_envs`` default-demand roads of ``config`` (HV as configured) after ``warmup``
    steps from empty, the states the stage benchmarks time on."""
    sim, params = Simulator.from_config(load_config(config))
    warm = ChunkedRollout(sim, params, num_envs, warmup)
    states, _, _ = warm.run_chunk(warm.reset(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    return sim, params, states


def profile_stages(sim: Simulator, params, states):
    """Seconds per environment-step of each stage, each jitted and vmapped alone on the same states."""
    from zmerge_jax.dynamics.insertion import insert_arrivals
    from zmerge_jax.dynamics.lane_change import lane_changes
    from zmerge_jax.metrics import step_metrics
    from zmerge_jax.types import VehicleControl

    n_envs = states.step.shape[0]
    control = VehicleControl.none(sim.num_slots)
    keys = jax.random.split(jax.random.PRNGKey(3), n_envs)
    events = jax.jit(jax.vmap(lambda s, k: sim.step(k, s, params)[1]))(states, keys)
    stages = {
        "sort (packed int32 keys)": lambda s, k, e: sort_keys(sim.layout, s.vehicles.active, s.vehicles.lane,
                                                             s.vehicles.x),
        "plan speeds (own lane from the sort, 1 search, IDM)": lambda s, k, e: sim.plan_speeds(
            params, s.vehicles, s.sorted_keys, control)[0],
        "lane changes (2 searches)": lambda s, k, e: lane_changes(params, sim.layout, s.vehicles, s.sorted_keys,
                                                                  control, accel_slots=sim.accel_slots).direction,
        "insertion (SUMO insertion speed, 32 iterations)": lambda s, k, e: insert_arrivals(
            k, k, params, s.vehicles, s.backlog, s.next_id, s.step, sim.num_lanes, ~s.vehicles.active)[1],
        "metrics": lambda s, k, e: step_metrics(params, s, s, e, sim.num_lanes),
        "full step": lambda s, k, e: sim.step(k, s, params)[0].vehicles.x,
    }
    out = {}
    for name, fn in stages.items():
        f = jax.jit(jax.vmap(fn))
        dt, _ = time_call(f, states, keys, events, repeat=5)
        out[name] = dt / n_envs
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=500, help="timed steps per size")
    parser.add_argument("--warmup", type=int, default=600, help="steps to fill the road before timing")
    parser.add_argument("--config", default=str(ROOT / "configs" / "default.yaml"))
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    parser.add_argument("--profile", action="store_true", help="time each stage at the largest size")
    parser.add_argument("--host-devices", type=int, default=1,
                        help="split the CPU into this many XLA devices and shard the environments over them")
    parser.add_argument("--repeat", type=int, default=3, help="timed repetitions per size (best is kept)")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="wall time, or this process's CPU time (steadier on a shared machine; same clock for both)")
    args = parser.parse_args(argv)
    global CLOCK
    CLOCK = CLOCKS[args.clock]

    cfg = load_config(args.config, ["traffic.penetration_rate=0.0", *args.set])
    sim, params = Simulator.from_config(cfg)
    rows = []
    for n_envs in args.envs:
        warm = ChunkedRollout(sim, params, n_envs, args.warmup)
        states = warm.reset(jax.random.PRNGKey(0))
        states, _, _ = warm.run_chunk(states, jax.random.PRNGKey(1))
        timed = ChunkedRollout(sim, params, n_envs, args.steps)
        dt, (_, sums, _) = time_call(timed.run_chunk, states, jax.random.PRNGKey(2), repeat=args.repeat)
        veh_steps = float(np.sum(sums["active"]))
        ref = reference_kernel(sim, params, args.steps)
        dt_ref, (_, ref_active) = time_call(ref, states.vehicles, repeat=args.repeat)
        ref_veh_steps = float(np.sum(ref_active))
        row = dict(envs=n_envs, devices=len(jax.devices()), steps=args.steps, wall_s=dt,
                   mean_active=veh_steps / (n_envs * args.steps),
                   vehicle_steps_per_s=veh_steps / dt, env_steps_per_s=n_envs * args.steps / dt,
                   reference_vehicle_steps_per_s=ref_veh_steps / dt_ref,
                   ratio_to_reference=(veh_steps / dt) / (ref_veh_steps / dt_ref))
        rows.append(row)
        if not args.json:
            print(f"envs {n_envs:5d}: {row['vehicle_steps_per_s'] / 1e6:6.2f} M vehicle-steps/s, "
                  f"{row['env_steps_per_s']:9.0f} env-steps/s, {row['mean_active']:.1f} vehicles/env; "
                  f"reference {row['reference_vehicle_steps_per_s'] / 1e6:.2f} M (ratio {row['ratio_to_reference']:.2f})",
                  flush=True)
    result = dict(benchmark="sim_throughput", date=time.strftime("%Y-%m-%d"), machine=machine(),
                  jax=jax.__version__, config=args.config, clock=args.clock, rows=rows)
    if args.profile:
        prof = profile_stages(sim, params, states)
        result["profile_us_per_env_step"] = {k: v * 1e6 for k, v in prof.items()}
        if not args.json:
            print(f"profile at {args.envs[-1]} envs (us per env-step, each stage alone):")
            for k, v in prof.items():
                print(f"  {k:45s} {v * 1e6:7.2f}")
    if args.json:
        print(json.dumps(result, indent=2))
    return result


def machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}"


if __name__ == "__main__":
    main()
