"""Why the simulator packs (lane, x, slot) into one int32 key: XLA CPU sort and search costs.

Times, per environment of 128 slots over a batch of environments: a key-value sort of float keys, a
sort of packed int32 keys, and a binary search of 128 queries (jnp.searchsorted, scan_unrolled).

    python benchmarks/neighbour_search.py [--envs 4096] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zmerge_jax.dynamics.neighbours import KeyLayout  # noqa: E402


def best_time(fn, *args, repeat=10):
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--envs", type=int, default=4096)
    parser.add_argument("--slots", type=int, default=128)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    e, n = args.envs, args.slots
    layout = KeyLayout.make(n, 3)
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    x = jax.random.uniform(k1, (e, n)) * 320.0
    lane = jax.random.randint(k2, (e, n), 0, 3)
    slots = jnp.broadcast_to(jnp.arange(n), (e, n))
    packed = jax.vmap(lambda a, lx, xx: layout.keys(a, lx, xx))(jnp.ones((e, n), bool), lane, x)
    cases = {
        "key-value sort, float keys (lane*1000 + x, slot)": (
            jax.jit(lambda k, s: jax.lax.sort_key_val(k, s, dimension=-1)), (lane * 1000.0 + x, slots)),
        "sort of packed int32 keys": (jax.jit(lambda k: jnp.sort(k, axis=-1)), (packed,)),
        "searchsorted, 128 queries": (
            jax.jit(jax.vmap(lambda s, q: jnp.searchsorted(s, q, side="right", method="scan_unrolled"))),
            (jnp.sort(packed, axis=-1), packed)),
    }
    rows = {name: best_time(fn, *a) / e * 1e6 for name, (fn, a) in cases.items()}
    if args.json:
        print(json.dumps(dict(benchmark="neighbour_search", envs=e, slots=n, us_per_env=rows), indent=2))
    else:
        for name, us in rows.items():
            print(f"{name:52s} {us:6.2f} us per env")


if __name__ == "__main__":
    main()
