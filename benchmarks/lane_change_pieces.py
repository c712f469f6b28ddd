"""What each LC2013 piece of ``lane_change.lane_changes`` costs: the phase alone, and with each piece left out.

On warmed-up default-demand roads (HV, PR 0, ``--envs`` environments, ``--warmup`` steps), ``lane_changes`` is
jitted and vmapped alone and timed (best of ``--repeat`` calls, microseconds per env-step) as it is, and with one
piece at a time replaced by "no advice" of the same shapes: the strategic advice of the acceleration lane
(``strategic.merge_advice``), the advice behind a leader that has just changed (``behind_changed_leader``),
``slow_down_for_blocked`` and the no-overtaking-on-the-right advice (``no_pass_right_advice``), then all four.
The variants are timed in turn, ``--rounds`` times, in one process; compare the smallest of each row. A left-out
piece also drops what only it needed (XLA removes the dead code), so the differences are upper bounds of each
piece's own cost, and they need not add up.

    python benchmarks/lane_change_pieces.py [--envs 1024] [--rounds 4] [--repeat 15] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sim_throughput import machine, require_positive, time_call, warmed_roads  # noqa: E402

from zmerge_jax.dynamics import lane_change, strategic  # noqa: E402
from zmerge_jax.types import VehicleControl  # noqa: E402

PIECES = ("merge_advice", "behind_changed_leader", "slow_down_for_blocked", "no_pass_right_advice")


def no_advice(n: int):
    """Stand-ins of each piece's outputs that advise nothing (shapes and dtypes as the real ones)."""
    def pairs(params, veh, q, *args, **kwargs):
        return jnp.full(q.shape, n, jnp.int32), jnp.full(q.shape, jnp.inf)

    def merge(params, veh, q, *args, **kwargs):
        dest, value = pairs(params, veh, q)
        return strategic.MergeAdvice(dest=dest, value=value, blocking_follower=jnp.zeros((n,), bool))

    def no_pass(params, veh, *args, **kwargs):
        none = jnp.zeros((n,), bool)
        return none, jnp.full((n,), jnp.inf), none, jnp.zeros((n,))

    return dict(merge_advice=(strategic, merge), behind_changed_leader=(strategic, pairs),
                slow_down_for_blocked=(strategic, pairs), no_pass_right_advice=(lane_change, no_pass))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs" / "default.yaml"))
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--warmup", type=int, default=300, help="steps to fill the roads before timing")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    require_positive(parser, args, "envs", "warmup", "rounds", "repeat")
    sim, params, states = warmed_roads(args.config, args.envs, args.warmup)
    control = VehicleControl.none(sim.num_slots)
    stand_ins = no_advice(sim.num_slots)
    originals = {name: getattr(module, name) for name, (module, _) in stand_ins.items()}
    variants = {"lane_changes as it is": ()} | {f"without {p}": (p,) for p in PIECES} | {"without all four": PIECES}

    def run_variant(left_out) -> float:
        for name, (module, stand_in) in stand_ins.items():
            setattr(module, name, stand_in if name in left_out else originals[name])
        try:
            fn = jax.jit(jax.vmap(lambda s: lane_change.lane_changes(
                params, sim.layout, s.vehicles, s.sorted_keys, control, sim.driver_model, sim.accel_slots,
                sim.no_pass_right)))
            best_s, _ = time_call(fn, states, repeat=args.repeat)  # compiled and warmed first
            return best_s / args.envs * 1e6
        finally:
            for name, (module, _) in stand_ins.items():
                setattr(module, name, originals[name])

    times = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, left_out in variants.items():
            times[name].append(run_variant(left_out))
    if args.json:
        print(json.dumps(dict(benchmark="lane_change_pieces", date=time.strftime("%Y-%m-%d"), machine=machine(),
                              jax=jax.__version__, envs=args.envs, us_per_env_step=times), indent=2))
        return
    print(f"lane_changes alone, {args.envs} envs, us per env-step (best of {args.repeat}; {args.rounds} rounds):")
    for name, row in times.items():
        print(f"  {name:36s} min {min(row):6.2f}   rounds " + " ".join(f"{t:6.2f}" for t in row))


if __name__ == "__main__":
    main()
