"""Program identity for structural changes: the compiled programs' text, hashed, against saved hashes.

A change that only moves code (a function into another module, a method into a free function) leaves every
traced program the same. This lowers the main batched programs (the simulator stepped on compacted views,
the multi-agent environment under the rule policy, one training step of ``configs/smoke.yaml``) to StableHLO
without debug information and hashes the text. Equal hashes mean the same XLA input, hence bit-identical
outputs and the same speed; a difference says to run ``benchmarks/bit_identity.py`` and the throughput
benchmarks. Seconds, where ``bit_identity.py`` takes minutes.

    python benchmarks/program_identity.py --save /tmp/ref.json     # on the reference commit
    python benchmarks/program_identity.py --check /tmp/ref.json    # on the branch: exit 1 on a difference
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zmerge_jax.agents.reference import rule_policy  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.env import MergeEnv  # noqa: E402
from zmerge_jax.rollout import scan_env_steps_envs, scan_steps_envs  # noqa: E402
from zmerge_jax.training.train import Trainer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# small roads, both view tiers on, so that every batching branch is in the programs
VIEWS = ["sim.view_min_envs=1", "sim.view_slots=32", "sim.small_view_slots=16"]
ENVS, STEPS = 4, 3


def programs() -> dict[str, str]:
    cfg = load_config(ROOT / "configs" / "default.yaml", [*VIEWS, "traffic.max_vehicles=64"])
    env, params = MergeEnv.from_config(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), ENVS)
    sims = jax.vmap(env.sim.reset, in_axes=(0, None))(keys, params)
    carry = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    policy = rule_policy(env)
    trainer = Trainer(load_config(ROOT / "configs" / "smoke.yaml", VIEWS))
    return {
        "simulator_views": jax.jit(lambda s, k: scan_steps_envs(env.sim, params, s, k, STEPS)).lower(
            sims, keys).as_text(),
        "env_views_rule": jax.jit(lambda c, k: scan_env_steps_envs(env, policy, params, c, k, STEPS)).lower(
            carry, keys).as_text(),
        "train_step_smoke": jax.jit(trainer.train_step).lower(trainer._init(jax.random.PRNGKey(0))).as_text(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = ap.add_mutually_exclusive_group(required=True)
    group.add_argument("--save", type=Path, help="write the hashes to this JSON file")
    group.add_argument("--check", type=Path, help="compare against hashes saved with --save")
    args = ap.parse_args(argv)
    hashes = {name: hashlib.sha1(text.encode()).hexdigest() for name, text in programs().items()}
    if args.save:
        args.save.write_text(json.dumps(hashes, indent=1))
        print(f"saved {len(hashes)} program hashes to {args.save}")
        return 0
    saved = json.loads(args.check.read_text())
    differ = [name for name in saved if saved[name] != hashes.get(name)]
    for name in saved:
        print(f"{name}: {'same' if name not in differ else 'DIFFERENT'} ({hashes.get(name)})")
    if differ:
        print("programs differ: run benchmarks/bit_identity.py and the throughput benchmarks")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
