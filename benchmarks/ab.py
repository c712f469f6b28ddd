"""In-process A/B of two versions of one vmapped function on the same warmed-up states (development aid).

    python benchmarks/ab.py MODULE:FUNC_A MODULE:FUNC_B [--envs 1024] [--rounds 8]

Each ``FUNC(sim, params)`` returns ``f(state, key) -> pytree`` for one environment; both are jitted and
vmapped over ``--envs`` environments warmed up for ``--warmup`` steps, checked for bit-identical outputs,
then timed alternately (A, B, A, B, ...), best of ``--rounds``, with the load average beside.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _devices  # noqa: E402,F401

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.rollout import ChunkedRollout  # noqa: E402
from zmerge_jax.simulator import Simulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def load(spec):
    mod, name = spec.split(":")
    return getattr(importlib.import_module(mod), name)


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("a"); p.add_argument("b")
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--warmup", type=int, default=400)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--repeat", type=int, default=5, help="calls per timing")
    p.add_argument("--pr", type=float, default=0.0)
    p.add_argument("--host-devices", type=int, default=1)
    args = p.parse_args(argv)
    cfg = load_config(ROOT / "configs" / "default.yaml", [f"traffic.penetration_rate={args.pr}"])
    sim, params = Simulator.from_config(cfg)
    warm = ChunkedRollout(sim, params, args.envs, args.warmup)
    states, _, _ = warm.run_chunk(warm.reset(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    keys = jax.random.split(jax.random.PRNGKey(5), args.envs)
    fns = [jax.jit(jax.vmap(load(s)(sim, params))) for s in (args.a, args.b)]
    outs = [jax.block_until_ready(f(states, keys)) for f in fns]
    same = all(np.asarray(x).tobytes() == np.asarray(y).tobytes()
               for x, y in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])))
    best = [float("inf")] * 2
    for _ in range(args.rounds):
        for i, f in enumerate(fns):
            t0 = time.perf_counter()
            for _ in range(args.repeat):
                out = f(states, keys)
            jax.block_until_ready(out)
            best[i] = min(best[i], (time.perf_counter() - t0) / args.repeat / args.envs * 1e6)
    print(f"A {best[0]:.2f} us/env  B {best[1]:.2f} us/env  A/B {best[0] / best[1]:.3f}  "
          f"bit-identical {same}  load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
