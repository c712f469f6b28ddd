"""Where the twin's closed-loop step goes: per-segment times on a warm twin, one process.

``evaluate.run_seed``'s loop (the decision: the policy with the profiling and decoding of its action,
``SumoMergeEnv.decider``; then ``SumoMergeEnv.advance``; ``--separate-act``: the policy alone, then ``advance``
with its own profiling call ``_act``) with each part of ``advance`` timed to its result: the profiling call
(``_act``, until its outputs are on the host; with ``--separate-act``), libsumo's setters
(``_apply``), ``simulationStep``, reading SUMO back (``_read``) and the after-step call (``_after``, until its
outputs are ready), plus what is left of ``advance`` (packing its inputs, the info dict). The first
``--warmup`` steps (compiles) are left out; p50 and mean per segment over the rest, by the clock chosen
(``--clock process``: the process's CPU clock, less exposed to other load).

The process runs on one core (``--core``, as a ``zmerge sumo-eval`` worker; ``-1``: unpinned).

    python benchmarks/twin_segments.py [--duration 120] [--pr 0.6] [--policy rule] [--clock wall|process]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sumo_validate.evaluate import EvalSpec, pin_to_core, resolve, step_keys  # noqa: E402  (no JAX yet)

SEED = 1  # a development seed (docs/seeds.md)
SEGMENTS = ("decision", "act", "apply", "simulation_step", "read", "after", "rest_of_advance", "step")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs" / "default.yaml"))
    parser.add_argument("--duration", type=float, default=120.0)
    parser.add_argument("--pr", type=float, default=0.6)
    parser.add_argument("--policy", default="rule")
    parser.add_argument("--warmup", type=int, default=20, help="first steps left out")
    parser.add_argument("--clock", choices=("wall", "process"), default="wall")
    parser.add_argument("--set", action="append", default=[], help="further config overrides")
    parser.add_argument("--separate-act", action="store_true", help="the policy and the profiling as two calls")
    parser.add_argument("--core", type=int, default=0, help="the core to run on, as a sumo-eval worker (-1: any)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.core >= 0:
        pin_to_core(args.core)  # before JAX starts
    import jax

    from sumo_validate.env import SumoMergeEnv
    clock = time.perf_counter if args.clock == "wall" else time.process_time

    spec = EvalSpec(config=args.config, overrides=(f"traffic.penetration_rate={args.pr}", *args.set),
                    policy=args.policy, duration=args.duration)
    cfg, policy = resolve(spec)
    times = {name: [] for name in SEGMENTS}
    with SumoMergeEnv(cfg, spec.settings, spec.duration) as twin:
        def timed(name, fn, ready=lambda out: out):
            def run(*a, **kw):
                t0 = clock()
                out = ready(fn(*a, **kw))
                times[name].append(clock() - t0)
                return out
            return run

        twin._act = timed("act", twin._act)  # its caller pulls the outputs to the host at once
        twin._apply = timed("apply", twin._apply)
        twin._read = timed("read", twin._read)
        twin._after = timed("after", twin._after, jax.block_until_ready)
        sumo = twin.libsumo
        step_fn = sumo.simulationStep

        class Sumo:  # the module with simulationStep timed
            def __getattr__(self, name):
                return getattr(sumo, name)
        proxy = Sumo()
        proxy.simulationStep = timed("simulation_step", step_fn)
        obs, _ = twin.reset(SEED)
        twin.libsumo = proxy
        params = twin.params
        if args.separate_act:
            decide = twin.on_state(lambda state, key, obs_, p: policy(key, obs_, state, p))
        else:
            decide = twin.decider(policy)
        keys = step_keys(jax.random.PRNGKey(SEED), twin.num_steps)
        for t in range(twin.num_steps):
            t0 = clock()
            action = jax.block_until_ready(decide(twin.packed_state, keys[t][0], obs, *(
                (params,) if args.separate_act else ())))
            t1 = clock()
            obs, info = twin.advance(keys[t][1], action)
            t2 = clock()
            times["decision"].append(t1 - t0)
            times["step"].append(t2 - t0)
        twin.libsumo = sumo
    parts = ("act", "apply", "simulation_step", "read", "after")
    adv = np.array(times["step"]) - np.array(times["decision"])
    times["rest_of_advance"] = list(adv - sum(np.array(times[p]) for p in parts if times[p]))
    out = {name: dict(p50_ms=float(np.percentile(np.array(v[args.warmup:]) * 1e3, 50)),
                      mean_ms=float(np.mean(np.array(v[args.warmup:]) * 1e3))) for name, v in times.items() if v}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"clock {args.clock}, {twin.num_steps} steps ({args.warmup} left out), {args.policy} policy, PR {args.pr}")
    for name in (s for s in SEGMENTS if s in out):
        print(f"  {name:<16} p50 {out[name]['p50_ms']:.3f} ms   mean {out[name]['mean_ms']:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
