"""Replay buffer: zmerge's packed ring (``zmerge_jax.training.buffer``) against flashbax's item buffer.

One step of the fast configuration hands the buffer ``--rows`` candidate rows (the packed agent capacity),
of which ``--valid`` share are real transitions; a gradient step samples ``--batch``. Both buffers are
timed on the same rows in the same process, jitted, for ``--steps`` steps of add + sample:

- zmerge: ``buffer_add`` packs the valid rows (one cumulative sum, one scatter) and drops the rest;
- flashbax (``make_item_buffer``, optional: ``pip install flashbax``): its ``add`` takes a fixed batch, so every
  candidate row is stored, padding included, and a sampled padding row must be masked out by the learner.

    python benchmarks/replay_buffer.py [--rows 492] [--valid 0.45] [--capacity 400000] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_throughput import machine, time_call  # noqa: E402
from zmerge_jax.training.buffer import Transition, buffer_add, buffer_init, buffer_sample  # noqa: E402
from zmerge_jax.v2x import OBS_DIM  # noqa: E402


def rows_of(key, n):
    k1, k2 = jax.random.split(key)
    return Transition(obs=jax.random.normal(k1, (n, OBS_DIM)), kind=jnp.zeros(n, jnp.int32), x=jnp.zeros((n, 2)),
                      reward=jnp.ones(n), next_obs=jax.random.normal(k2, (n, OBS_DIM)), terminal=jnp.zeros(n, bool),
                      vehicle_id=jnp.arange(n, dtype=jnp.int32), next_vehicle_id=jnp.arange(n, dtype=jnp.int32))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=492)
    parser.add_argument("--valid", type=float, default=0.45)
    parser.add_argument("--capacity", type=int, default=400_000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = rows_of(jax.random.PRNGKey(0), args.rows)
    valid = jax.random.uniform(jax.random.PRNGKey(1), (args.steps, args.rows)) < args.valid

    def ours(buf, key):
        def body(b, inp):
            v, k = inp
            b = buffer_add(b, rows, v)
            return b, buffer_sample(b, k, args.batch).reward.sum()
        return jax.lax.scan(body, buf, (valid, jax.random.split(key, args.steps)))

    buf = buffer_init(args.capacity, OBS_DIM, 2)
    dt_ours, _ = time_call(jax.jit(ours), buf, jax.random.PRNGKey(2), repeat=args.repeat)
    out = dict(machine=machine(), rows=args.rows, valid=args.valid, capacity=args.capacity, batch=args.batch,
               steps=args.steps, zmerge_us_per_step=1e6 * dt_ours / args.steps)
    try:
        import flashbax as fbx
    except ImportError:
        out["flashbax"] = "not installed (pip install flashbax)"
    else:
        fb = fbx.make_item_buffer(max_length=args.capacity, min_length=1, sample_batch_size=args.batch,
                                  add_batches=True)
        item = jax.tree.map(lambda a: a[0], rows)
        state = fb.init(item)

        def theirs(st, key):
            def body(s, inp):
                v, k = inp
                s = fb.add(s, rows.replace(reward=jnp.where(v, rows.reward, 0.0)))  # padding stored too
                return s, fb.sample(s, k).experience.reward.sum()
            return jax.lax.scan(body, st, (valid, jax.random.split(key, args.steps)))

        dt_fb, _ = time_call(jax.jit(theirs), state, jax.random.PRNGKey(2), repeat=args.repeat)
        out.update(flashbax_us_per_step=1e6 * dt_fb / args.steps, flashbax_over_zmerge=dt_fb / dt_ours,
                   flashbax_version=getattr(fbx, "__version__", "?"),
                   flashbax_padding_share=1.0 - args.valid)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
