"""Learning curves of training runs side by side: ramp success and reward of each evaluation (``eval.csv``)
against wall-clock minutes and against steps, and the minutes to the first evaluation at or above a ramp
success threshold.

    python benchmarks/train_curves.py RUN_DIR [RUN_DIR ...] [--labels A B] [--threshold 90] [--png out.png]
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path


def read_evals(run_dir: Path) -> list[dict]:
    with open(run_dir / "eval.csv") as f:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]


def first_at(evals: list[dict], threshold: float, column: str = "ramp_success_rate_pct"):
    """(step, minutes) of the first evaluation with ``column`` >= ``threshold``, or None."""
    for e in evals:
        if e[column] >= threshold:
            return int(e["step"]), e["wall_s"] / 60.0
    return None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--labels", nargs="+")
    parser.add_argument("--threshold", type=float, default=90.0, help="ramp success, %%")
    parser.add_argument("--png", type=Path)
    args = parser.parse_args(argv)
    labels = args.labels or [r.name for r in args.runs]
    curves = {label: read_evals(r) for label, r in zip(labels, args.runs)}
    for label, evals in curves.items():
        hit = first_at(evals, args.threshold)
        last = evals[-1]
        print(f"{label}: first evaluation >= {args.threshold:g} % ramp success: "
              + (f"step {hit[0]}, {hit[1]:.2f} min" if hit else "none")
              + f"; last (step {int(last['step'])}, {last['wall_s'] / 60:.2f} min): {last['ramp_success_rate_pct']:.1f} %, "
              f"{last['average_speed_mps']:.2f} m/s, AV collisions {last['av_collision_rate_pct']:.2f} %")
        print("  " + " ".join(f"{int(e['step'])}:{e['ramp_success_rate_pct']:.1f}%@{e['wall_s'] / 60:.1f}min" for e in evals))
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
        for label, evals in curves.items():
            success = [e["ramp_success_rate_pct"] for e in evals]
            axes[0].plot([e["wall_s"] / 60 for e in evals], success, "o-", label=label)
            axes[1].plot([e["step"] for e in evals], success, "o-", label=label)
        for ax, xlabel in zip(axes, ("wall-clock minutes", "environment steps")):
            ax.axhline(args.threshold, color="grey", lw=0.8, ls="--")
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("ramp success at PR 0.6, % (16 roads)")
        axes[1].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.png, dpi=80)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
