"""Bit-identity check for performance work: final states and per-step metrics against saved outputs.

Runs 64 environments x 400 steps of the fast simulator (PR 0 and 0.6, ``rollout``: per-environment
per-step metrics, and ``ChunkedRollout`` in two chunks: final states and env-summed metrics) and of the
multi-agent environment (rule and random policies under zmerge, baseline2 and baseline3), and either
saves every array to an ``.npz`` (``--save``, e.g. on main) or compares bit for bit against one
(``--check``). Not a test: it takes minutes and compares two versions of the code.

    python benchmarks/bit_identity.py --save /tmp/main.npz        # on the reference commit
    python benchmarks/bit_identity.py --check /tmp/main.npz       # on the branch (any --host-devices)
    python benchmarks/bit_identity.py --compare /tmp/main.npz /tmp/branch.npz   # two saved runs
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _devices  # noqa: E402,F401  (--host-devices, before JAX starts)

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.rollout import ChunkedRollout, rollout  # noqa: E402
from zmerge_jax.simulator import Simulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "default.yaml"


def flat(prefix: str, tree) -> dict:
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    return {prefix + jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def outputs(num_envs: int, num_steps: int) -> dict:
    from zmerge_jax.agents.reference import POLICIES
    from zmerge_jax.env import MergeEnv
    out = {}
    half = num_steps // 2
    for pr in (0.0, 0.6):
        sim, params = Simulator.from_config(load_config(CONFIG, [f"traffic.penetration_rate={pr}"]))
        final, metrics = rollout(sim, jax.random.PRNGKey(7), params, num_envs, num_steps)
        out.update(flat(f"sim{pr}/rollout/final", final))
        out.update(flat(f"sim{pr}/rollout/metrics", metrics))
        chunked = ChunkedRollout(sim, params, num_envs, half)
        states = chunked.reset(jax.random.PRNGKey(8))
        for i in range(2):
            states, sums, _ = chunked.run_chunk(states, jax.random.PRNGKey(9 + i))
            out.update(flat(f"sim{pr}/chunked/sums{i}", sums))
        out.update(flat(f"sim{pr}/chunked/final", states))
    for method in ("zmerge", "baseline2", "baseline3"):
        env, params = MergeEnv.from_config(load_config(CONFIG, [f"env.method={method}"]))
        for name in ("rule", "random"):
            chunked = ChunkedRollout(env.sim, params, num_envs, half, env=env, policy=POLICIES[name](env))
            carry = chunked.reset(jax.random.PRNGKey(10))
            for i in range(2):
                carry, sums, _ = chunked.run_chunk(carry, jax.random.PRNGKey(11 + i))
                out.update(flat(f"env/{method}/{name}/sums{i}", sums))
            out.update(flat(f"env/{method}/{name}/final", carry))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--save", type=Path)
    group.add_argument("--check", type=Path)
    group.add_argument("--compare", type=Path, nargs=2, metavar=("REF", "OTHER"),
                       help="compare two files written by --save (runs nothing)")
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--host-devices", type=int, default=1)
    args = parser.parse_args(argv)
    if args.compare:
        return compare(dict(np.load(args.compare[0])), dict(np.load(args.compare[1])), "saved runs")
    out = outputs(args.envs, args.steps)
    if args.save:
        np.savez_compressed(args.save, **out)
        print(f"saved {len(out)} arrays to {args.save} ({len(jax.devices())} devices)")
        return 0
    return compare(dict(np.load(args.check)), out, f"{len(jax.devices())} devices")


def compare(ref: dict, out: dict, what: str) -> int:
    """Print the arrays that differ (shape or bytes) and the count of identical ones; 1 if any differ."""
    bad = sorted(k for k in set(ref) | set(out)
                 if k not in ref or k not in out or ref[k].shape != out[k].shape
                 or ref[k].tobytes() != out[k].tobytes())
    for k in bad[:200]:
        print("DIFFERS:", k)
    total = len(set(ref) | set(out))
    print(f"{total - len(bad)} of {total} arrays bit-identical ({what})")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
