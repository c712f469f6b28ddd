"""Bit-identity of training across checkouts: the learner and per-step losses after N steps, in ONE process.

For each checkout (its own ``zmerge_jax`` modules, imported in turn as ``step_versions.py`` does), train
``--chunks`` chunks of ``configs/smoke.yaml`` (with ``--set`` overrides) from the same key and compare every
parameter, optimiser state, buffer leaf and per-step metric with the first checkout's, bit for bit. Not a
test: it compares two versions of the code.

    git archive 6562476 | tar -x -C /tmp/ref
    python benchmarks/train_identity.py --roots /tmp/ref . [--chunks 3] [--set KEY=VALUE] [--other-set KEY=VALUE]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _checkout import import_checkout  # noqa: E402


def run(root: str, overrides: list[str], chunks: int) -> dict:
    """Flat arrays of the final ``TrainState`` and the per-step metrics of the checkout at ``root``."""
    config, train = import_checkout(root, "zmerge_jax.config", "zmerge_jax.training.train")
    trainer = train.Trainer(config.load_config(str(Path(root) / "configs" / "smoke.yaml"), overrides))
    ts, series = trainer.init(jax.random.PRNGKey(0)), []
    for _ in range(chunks):
        ts, m = trainer.run_chunk(ts)
        series.append(m)
    out = {"state" + jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(ts)}
    out.update({f"metrics[{k}]": np.concatenate([np.asarray(m[k]) for m in series]) for k in series[0]})
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--roots", nargs="+", required=True, help="checkouts to compare (folders), the first the reference")
    parser.add_argument("--set", dest="overrides", action="append", default=["train.learning_starts=200"],
                        metavar="KEY=VALUE")
    parser.add_argument("--other-set", dest="other", action="append", default=[], metavar="KEY=VALUE",
                        help="overrides for the checkouts after the first only (e.g. a setting that should not "
                             "change the results)")
    parser.add_argument("--chunks", type=int, default=3)
    args = parser.parse_args(argv)
    roots = [str(Path(r).resolve()) for r in args.roots]
    ref = run(roots[0], args.overrides, args.chunks)
    status = 0
    for root in roots[1:]:
        other = run(root, args.overrides + args.other, args.chunks)
        differ = [k for k in ref if k not in other or ref[k].shape != other[k].shape
                  or not np.array_equal(ref[k], other[k], equal_nan=True)]
        missing = [k for k in other if k not in ref]
        print(f"{root} against {roots[0]}: {len(ref) - len(differ)} of {len(ref)} arrays bit-identical"
              + (f"; differ: {differ[:8]}" if differ else "") + (f"; only in {root}: {missing[:8]}" if missing else ""))
        print(f"  final q_loss {ref['metrics[q_loss]'][-1]:.6f} / {other['metrics[q_loss]'][-1]:.6f}, "
              f"gradient steps {int(ref['state.learner.updates'])} / {int(other['state.learner.updates'])}")
        status |= bool(differ)
    return status


if __name__ == "__main__":
    sys.exit(main())
