"""Training throughput: agent transitions/s, gradient steps/s and the share of the matrix-multiply rate.

For each configuration (default: the paper's and the fast one), in one process:

- *training*: ``Trainer.run_chunk`` (environments, exploring policy, buffer, gradient steps) after a warm-up
  that fills the buffer past ``learning_starts``: agent transitions stored per second and environment
  steps per second;
- *gradient steps alone*: ``PDQN.update`` in a ``lax.scan`` on batches from that buffer: gradient steps/s
  and their FLOP rate (dense-layer multiply-adds of all forward and backward passes, counted from the
  layer sizes);
- *ratio*: gradient steps/s in training over gradient steps/s alone (timed interleaved, best of ``--repeat``
  each): the learner's share of a training step (issue 15's goal: >= 0.8 at configs/fast.yaml);
- *reference*: a jitted float32 matrix product (``--matmul`` square) in the same process: the machine's
  matrix-multiply rate; the ratio is the achieved share;
- *training seeds* (``--seeds S`` > 1): S training runs as one compiled program (``jax.vmap`` of the chunk over
  the seeds' states) against the same S runs one after the other, aggregate agent transitions/s of both and
  their ratio (the choice of ``zmerge reproduce``, docs/reproduction.md).

    python benchmarks/train_throughput.py [--configs configs/paper.yaml configs/fast.yaml] [--seeds 3] [--json]
        [--variant KEY=VALUE,...] [--roots /tmp/ref .]     # cases / checkouts side by side, interleaved
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _devices  # noqa: E402,F401  (--host-devices, before JAX starts)
from _checkout import import_checkout  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_throughput import machine, time_call  # noqa: E402
from zmerge_jax.methods import NUM_ACTIONS  # noqa: E402
from zmerge_jax.networks import NUM_PARAMS  # noqa: E402
from zmerge_jax.training.train import Trainer  # noqa: E402  (type of ``warm_state``'s argument)
from zmerge_jax.v2x import OBS_DIM  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def mlp_flops(sizes) -> int:
    """Multiply-adds x 2 of one forward pass of one row through dense layers ``sizes[0] -> ... -> sizes[-1]``."""
    return 2 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def update_flops(hidden, batch: int, multi_pass: bool) -> int:
    """FLOPs of one ``PDQN.update``: the target (actor + Q online, actor + Q target), the Q loss (forward and
    backward, ~3 forwards) and the actor loss (actor and Q forward and backward, ~3 forwards each)."""
    actor = mlp_flops([OBS_DIM, *hidden, NUM_PARAMS])
    q = mlp_flops([OBS_DIM + NUM_PARAMS, *hidden, NUM_ACTIONS]) * (NUM_ACTIONS if multi_pass else 1)
    return batch * (2 * (actor + q) + 3 * q + 3 * (actor + q))


def matmul_rate(n: int, repeat: int) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    dt, _ = time_call(f, a, repeat=repeat)
    return 2.0 * n ** 3 / dt


def warm_state(trainer: Trainer, warm_chunks: int):
    """A training state past ``learning_starts`` after at least ``warm_chunks`` chunks (all compiled)."""
    ts = trainer.init(jax.random.PRNGKey(0))
    while int(ts.buffer.size) < trainer.cfg.train.learning_starts or warm_chunks > 0:  # fill the buffer, compile
        ts, _ = trainer.run_chunk(ts)
        warm_chunks -= 1
    return ts


def gradient_steps_alone(trainer: Trainer, ts, update_steps: int, repeat: int) -> float:
    """Gradient steps/s of ``PDQN.update`` in a ``lax.scan`` on batches from ``ts``'s buffer."""
    t = trainer.cfg.train
    sample = sys.modules[type(trainer).__module__].buffer_sample  # the trainer's own checkout's

    def updates(learner, key):
        def one(lrn, k):
            return trainer.agent.update(lrn, sample(ts.buffer, k, t.batch_size))
        return jax.lax.scan(one, learner, jax.random.split(key, update_steps))

    dt, _ = time_call(jax.jit(updates), ts.learner, jax.random.PRNGKey(3), repeat=repeat)
    return update_steps / dt


def load_checkout(root: str):
    """(load_config, Trainer) of the checkout at ``root``, its own ``zmerge_jax`` modules (as
    ``step_versions.py``); the modules of an earlier call are dropped first."""
    config, train = import_checkout(root, "zmerge_jax.config", "zmerge_jax.training.train")
    return config.load_config, train.Trainer


def bench_configs(cases, warm_chunks: int, update_steps: int, repeat: int) -> list[dict]:
    """Training (``run_chunk``) and the gradient step alone of every case ``(label, Trainer)``, interleaved
    over ``repeat`` rounds (best of each), so that a change of the machine's load hits all of them: a case's
    ratio is the learner's share of its training step."""
    states = [warm_state(trainer, warm_chunks) for _, trainer in cases]
    best = [dict(chunk=float("inf"), alone=0.0, transitions=0.0) for _ in cases]
    for _ in range(repeat):
        for (_, trainer), ts, b in zip(cases, states, best):
            t0 = time.perf_counter()
            _, series = jax.block_until_ready(trainer.run_chunk(ts))  # compiled in ``warm_state``
            dt = time.perf_counter() - t0
            if dt < b["chunk"]:
                b.update(chunk=dt, transitions=float(np.sum(series["transitions"])))
            b["alone"] = max(b["alone"], gradient_steps_alone(trainer, ts, update_steps, 1))
    rows = []
    for (label, trainer), b in zip(cases, best):
        cfg = trainer.cfg
        t = cfg.train
        flops = update_flops(cfg.agent.hidden, t.batch_size, cfg.agent.multi_pass)
        train_grad = t.chunk_steps * t.updates_per_step / b["chunk"]
        rows.append(dict(case=label, num_envs=t.num_envs, hidden=list(cfg.agent.hidden),
                         multi_pass=cfg.agent.multi_pass, batch=t.batch_size, updates_per_step=t.updates_per_step,
                         chunk_steps=t.chunk_steps, transitions_per_s=b["transitions"] / b["chunk"],
                         env_steps_per_s=t.chunk_steps / b["chunk"], train_gradient_steps_per_s=train_grad,
                         gradient_steps_per_s=b["alone"], ratio=train_grad / b["alone"], update_gflop=flops / 1e9,
                         update_gflops_per_s=flops * b["alone"] / 1e9))
    return rows


def bench_seeds(load, trainer_cls, path: str, overrides: list[str], seeds: int, repeat: int) -> dict:
    """``seeds`` training runs vmapped as one program against the same runs one after the other (same process)."""
    cfg = load(path, overrides)
    trainer = trainer_cls(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    states = [trainer.init(k) for k in keys]
    init_v, chunk_v = jax.jit(jax.vmap(trainer._init)), jax.jit(jax.vmap(trainer._run_chunk))
    batched = init_v(keys)
    while min(int(s.buffer.size) for s in states) < cfg.train.learning_starts:  # fill the buffers, compile
        states = [trainer.run_chunk(s)[0] for s in states]
        batched, _ = chunk_v(batched)

    def sequential(states):
        out = [trainer.run_chunk(s) for s in states]
        return [o[0] for o in out], [o[1] for o in out]

    dt_seq, (_, series) = time_call(sequential, states, repeat=repeat)
    seq_transitions = float(sum(np.sum(s["transitions"]) for s in series))
    dt_vmap, (_, vseries) = time_call(chunk_v, batched, repeat=repeat)
    vmap_transitions = float(np.sum(vseries["transitions"]))
    seq_rate, vmap_rate = seq_transitions / dt_seq, vmap_transitions / dt_vmap
    return dict(config=path, seeds=seeds, num_envs=cfg.train.num_envs, chunk_steps=cfg.train.chunk_steps,
                sequential_transitions_per_s=seq_rate, vmapped_transitions_per_s=vmap_rate, ratio=vmap_rate / seq_rate,
                sequential_chunk_s=dt_seq, vmapped_chunk_s=dt_vmap)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=[str(ROOT / "configs" / "paper.yaml"),
                                                           str(ROOT / "configs" / "fast.yaml")])
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--warm-chunks", type=int, default=1)
    parser.add_argument("--update-steps", type=int, default=200)
    parser.add_argument("--matmul", type=int, default=1024)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--host-devices", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=3, help="training seeds vmapped vs one after the other (1: skip)")
    parser.add_argument("--no-single", action="store_true", help="only the training-seeds comparison")
    parser.add_argument("--variant", dest="variants", action="append", default=None, metavar="KEY=VALUE[,KEY=VALUE]",
                        help="a case on top of --set (repeatable; default: one case without extra settings); "
                             "with --roots, on the last checkout only (the others run the plain case)")
    parser.add_argument("--roots", nargs="+", default=[str(ROOT)],
                        help="checkouts to compare in this process (their own zmerge_jax and configs/)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    args.variants = args.variants or [""]
    rate = matmul_rate(args.matmul, args.repeat)
    rows, seed_rows = [], []
    cases = []
    for root in args.roots:
        root = str(Path(root).resolve())
        load, trainer_cls = load_checkout(root)
        for path in args.configs:
            path = str(Path(root) / "configs" / Path(path).name) if args.roots != [str(ROOT)] else path
            if args.seeds > 1:
                sr = bench_seeds(load, trainer_cls, path, args.overrides, args.seeds, args.repeat)
                seed_rows.append(sr)
                if not args.json:
                    print(f"{Path(path).name}: {args.seeds} training seeds as one vmapped program "
                          f"{sr['vmapped_transitions_per_s']:,.0f} agent transitions/s, one after the other "
                          f"{sr['sequential_transitions_per_s']:,.0f}/s: ratio {sr['ratio']:.2f}")
            for variant in args.variants if root == str(Path(args.roots[-1]).resolve()) else [""]:
                extra = [v for v in variant.split(",") if v]
                try:
                    cfg = load(path, args.overrides + extra)
                except Exception as e:  # noqa: BLE001  (a setting this checkout does not have)
                    print(f"{root}: {Path(path).name} {variant}: skipped ({e})")
                    continue
                label = f"{'' if len(args.roots) == 1 else root + ': '}{Path(path).name} {' '.join(extra)}".strip()
                cases.append((label, trainer_cls(cfg)))
    if not args.no_single:
        for row in bench_configs(cases, args.warm_chunks, args.update_steps, args.repeat):
            row["matmul_gflops_per_s"] = rate / 1e9
            row["matmul_share"] = row["update_gflops_per_s"] * 1e9 / rate
            rows.append(row)
            if not args.json:
                print(f"{row['case']}: {row['transitions_per_s']:,.0f} agent transitions/s "
                      f"({row['env_steps_per_s']:.0f} env steps/s x {row['num_envs']} envs, "
                      f"{row['train_gradient_steps_per_s']:.0f} gradient steps/s in training); "
                      f"gradient steps alone {row['gradient_steps_per_s']:.0f}/s = {row['update_gflops_per_s']:.1f} GFLOP/s "
                      f"= {100 * row['matmul_share']:.1f} % of the {rate / 1e9:.1f} GFLOP/s matmul rate; "
                      f"ratio (gradient steps/s in training / alone) {row['ratio']:.2f}")
    if args.json:
        print(json.dumps(dict(machine=machine(), devices=len(jax.devices()), rows=rows, seeds=seed_rows), indent=2))


if __name__ == "__main__":
    main()
