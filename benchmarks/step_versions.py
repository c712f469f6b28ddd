"""The vmapped step of several checkouts, timed interleaved in ONE process (steadier than separate runs on a
shared machine): for each checkout and slot count, one ``Simulator.step`` over ``--envs`` default-demand roads
(HV, PR 0, warmed up ``--warmup`` steps), best of ``--repeat`` on this process's CPU clock.

    git archive <commit> | tar -x -C /tmp/ref       # each other version in a folder of its own
    python benchmarks/step_versions.py --roots /tmp/ref . [--slots 32 128] [--envs 256]

A smaller slot count steps the roads' first slots as a view (``batching.view_of``), as ``step_envs`` does
for the emptier roads of a batch.

``--rollout STEPS`` times instead what ``sim_throughput.py`` times: one chunk of STEPS steps of each checkout's
``ChunkedRollout`` over ``--envs`` roads (its slot views, blocks and metrics as the checkout's default config sets
them), per env-step. The single-step figures alone can mislead: a cost that only the views' smaller steps or the
per-lane insertion pay shows here (BENCHMARKS.md, session 23).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _checkout import import_checkout  # noqa: E402


def load(root: str):
    """(Simulator, params, ChunkedRollout, view_of) of the checkout at ``root`` (its own ``zmerge_jax`` modules);
    ``view_of(sim, n)`` is ``batching.view_of`` where the checkout has it (issue 16), else ``Simulator.view_of``."""
    names = ["zmerge_jax.config", "zmerge_jax.rollout", "zmerge_jax.simulator"]
    has_batching = (Path(root) / "zmerge_jax" / "batching.py").is_file()
    config, rollout, simulator, *batching = import_checkout(root, *names, *(["zmerge_jax.batching"] if has_batching else []))
    Simulator, ChunkedRollout, load_config = simulator.Simulator, rollout.ChunkedRollout, config.load_config
    view_of = batching[0].view_of if has_batching else Simulator.view_of
    sim, params = Simulator.from_config(load_config(str(Path(root) / "configs" / "default.yaml"),
                                                    ["traffic.penetration_rate=0.0"]))
    return sim, params, ChunkedRollout, view_of


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--roots", nargs="+", required=True, help="checkouts to compare (folders)")
    parser.add_argument("--slots", type=int, nargs="+", default=[32, 128])
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--rollout", type=int, default=0, metavar="STEPS",
                        help="time a ChunkedRollout chunk of this many steps instead of single steps per slot count")
    args = parser.parse_args(argv)
    keys = jax.random.split(jax.random.PRNGKey(3), args.envs)
    fns = {}
    for root in args.roots:
        root = str(Path(root).resolve())
        sim, params, chunked, view_of = load(root)
        warm = chunked(sim, params, args.envs, args.warmup)
        states = warm.run_chunk(warm.reset(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))[0]
        if args.rollout:
            roll = chunked(sim, params, args.envs, args.rollout)
            f = (lambda k, s, roll=roll: roll.run_chunk(s, jax.random.PRNGKey(2)))
            jax.block_until_ready(f(keys, states))
            fns[(root, "rollout")] = (f, states)
            continue
        for n in args.slots:
            view = sim if n == sim.num_slots else view_of(sim, n)
            st = states if n == sim.num_slots else jax.tree_util.tree_map(
                lambda a: a[:, :n] if a.ndim == 2 and a.shape[1] == sim.num_slots else a, states)
            f = jax.jit(jax.vmap(lambda k, s, view=view, p=params: view.step(k, s, p)[0]))
            jax.block_until_ready(f(keys, st))
            fns[(root, n)] = (f, st)
    best = {k: float("inf") for k in fns}
    walls = {k: [] for k in fns}
    for _ in range(args.repeat):
        for k, (f, st) in fns.items():
            t0, w0 = time.process_time(), time.perf_counter()
            jax.block_until_ready(f(keys, st))
            best[k] = min(best[k], time.process_time() - t0)
            walls[k].append(time.perf_counter() - w0)
    per = args.envs * max(args.rollout, 1)  # env-steps per call
    for (root, n), t in best.items():
        what = f"rollout chunk of {args.rollout} steps" if n == "rollout" else f"{n:4d} slots"
        print(f"{root}: {what} {t / per * 1e6:7.2f} us per env-step (CPU clock, best of {args.repeat}); "
              f"wall clock median {statistics.median(walls[(root, n)]) / per * 1e6:7.2f}")


if __name__ == "__main__":
    main()
