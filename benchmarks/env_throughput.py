"""Multi-agent environment throughput: random actions for all agents, observation and reward included.

Default demand at PR 0.6 (the paper's), method zmerge, 128 slots; after a warm-up, ``--steps`` steps are
timed for each size. The reference, in the same process and on the same warmed-up states, is the bare
simulator (AVs as HVs, no observation, action or reward): the ratio env/simulator is the comparable
number within one version of the simulator; across versions compare the ratio to the *reference kernel*
of ``sim_throughput.py`` (a bare IDM step, unchanged between versions), also run on the same states.

    python benchmarks/env_throughput.py [--envs 64 1024 4096] [--steps 300] [--host-devices 2] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _devices  # noqa: E402,F401  (--host-devices, before JAX starts)

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sim_throughput import machine, reference_kernel, time_call  # noqa: E402
from zmerge_jax.agents.reference import random_policy  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.env import MergeEnv  # noqa: E402
from zmerge_jax.rollout import ChunkedRollout  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=600)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--host-devices", type=int, default=1)
    parser.add_argument("--method", default="zmerge")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    args = parser.parse_args(argv)
    cfg = load_config(ROOT / "configs" / "default.yaml", [f"env.method={args.method}", "env.episode_steps=100000", *args.set])
    env, params = MergeEnv.from_config(cfg)
    rows = []
    for n_envs in args.envs:
        warm = ChunkedRollout(env.sim, params, n_envs, args.warmup, env=env, policy=random_policy(env))
        carry = warm.reset(jax.random.PRNGKey(0))
        carry, _, _ = warm.run_chunk(carry, jax.random.PRNGKey(1))
        timed = ChunkedRollout(env.sim, params, n_envs, args.steps, env=env, policy=random_policy(env))
        dt, (_, sums, _) = time_call(timed.run_chunk, carry, jax.random.PRNGKey(2), repeat=args.repeat)
        bare = ChunkedRollout(env.sim, params, n_envs, args.steps)
        dt_sim, (_, sums_sim, _) = time_call(bare.run_chunk, carry[1].sim, jax.random.PRNGKey(2), repeat=args.repeat)
        ref = reference_kernel(env.sim, params, args.steps)
        dt_ref, (_, ref_active) = time_call(ref, carry[1].sim.vehicles, repeat=args.repeat)
        veh = float(np.sum(sums["active"]))
        row = dict(envs=n_envs, devices=len(jax.devices()), steps=args.steps,
                   mean_active=veh / (n_envs * args.steps),
                   mean_agents=float(np.sum(sums["agent_steps"])) / (n_envs * args.steps),
                   vehicle_steps_per_s=veh / dt, env_steps_per_s=n_envs * args.steps / dt,
                   agent_steps_per_s=float(np.sum(sums["agent_steps"])) / dt,
                   simulator_vehicle_steps_per_s=float(np.sum(sums_sim["active"])) / dt_sim)
        row["ratio_to_simulator"] = row["vehicle_steps_per_s"] / row["simulator_vehicle_steps_per_s"]
        row["reference_vehicle_steps_per_s"] = float(np.sum(ref_active)) / dt_ref
        row["ratio_to_reference"] = row["vehicle_steps_per_s"] / row["reference_vehicle_steps_per_s"]
        rows.append(row)
        if not args.json:
            print(f"envs {n_envs:5d}: {row['vehicle_steps_per_s'] / 1e6:5.2f} M vehicle-steps/s, "
                  f"{row['env_steps_per_s']:8.0f} env-steps/s, {row['agent_steps_per_s'] / 1e6:5.2f} M agent-steps/s "
                  f"({row['mean_agents']:.1f} agents, {row['mean_active']:.1f} vehicles per env); bare simulator "
                  f"{row['simulator_vehicle_steps_per_s'] / 1e6:.2f} M (ratio {row['ratio_to_simulator']:.2f}); reference "
                  f"{row['reference_vehicle_steps_per_s'] / 1e6:.2f} M (ratio {row['ratio_to_reference']:.3f})",
                  flush=True)
    result = dict(benchmark="env_throughput", date=time.strftime("%Y-%m-%d"), machine=machine(),
                  jax=jax.__version__, method=args.method, rows=rows)
    if args.json:
        print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
