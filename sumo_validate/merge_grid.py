"""Human merging over a demand grid: HV traffic (PR 0) in SUMO and in the fast simulator, cell by cell.

    python -m sumo_validate.merge_grid --seeds 1001-1010 --out results/merge_grid [--envs 32] [--markdown F]

Cells: mainline demand ``MAINLINE_FACTORS`` x the config's ``traffic.mainline_flow``, each with the ramp
demands ``RAMP_FACTORS`` x ``traffic.ramp_flow``; 300 s from an empty road. SUMO runs every seed of every
cell through the twin (``sumo_validate.evaluate``, ``trace`` for the merge positions; each cell's seeds are
kept in ``<out>/sumo/<cell>/`` and a finished seed is not run again); the fast simulator runs ``envs`` roads
per cell in one compiled call (``zmerge_jax.calibration.simulate``), PRNG seed ``--fast-seed``, with the
config's ``surrogate`` (none by default; ``--surrogate configs/calibrated.yaml``: the calibrated one).

Per cell and goal (``GOALS``, docs/sim2sim.md section 6):
- ramp success within max(10 points, 2 standard errors of SUMO's seed mean); mean |gap| over cells <= 6;
- the share of resolved ramp vehicles that stopped on the acceleration lane within 10 points (a stop is a
  failure by the metric definitions, docs/metrics.md, so this is 100 - success less collision failures);
- the merge positions (10 m bins over the acceleration lane) at a total-variation distance <= 0.2;
- mean speed within max(1 m/s, one SUMO seed std), outflow within 5 %; queues reported beside the before run.
Beside the goals it prints ``zmerge calibrate``'s loss over the cells (``calibration_loss``), for the model and
for ``--before``: the grid as a held-out check of a calibration (``--surrogate``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config, replace

from sumo_validate.settings import SumoSettings

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
MAINLINE_FACTORS = (0.25, 0.5, 1.0, 1.25)
RAMP_FACTORS = (0.5, 1.0)
DURATION = 300.0
SUCCESS_TOLERANCE = 10.0       # points, or 2 standard errors of SUMO's mean, whichever is larger
MEAN_SUCCESS_GAP = 6.0         # points, mean |gap| over the cells
STOP_TOLERANCE = 10.0          # points
TV_TOLERANCE = 0.2
SPEED_TOLERANCE = 1.0          # m/s, or one SUMO seed std
OUTFLOW_TOLERANCE = 0.05       # relative
FLOWING_SPEED = 15.0           # m/s: a 300 s run at least this fast on average kept flowing (docs/sim2sim.md 6.4)
PER_ROAD = ("ramp_success_rate_pct", "average_speed_mps", "merge_x_mean_m", "lane_changes_per_veh", "outflow_veh_per_h",
            "merges", "merge_share")
METRICS = ("ramp_success_rate_pct", "stop_share_pct", "average_speed_mps", "outflow_veh_per_h",
           "queue_accel_lane_mean", "queue_premerge_mean", "queue_ramp_mean", "merge_x_mean_m",
           "lane_changes_per_veh")


def cells(mainline=MAINLINE_FACTORS, ramp=RAMP_FACTORS) -> list:
    return [(m, r) for m in mainline for r in ramp]


def cell_name(cell) -> str:
    return f"main_{cell[0]:g}_ramp_{cell[1]:g}"


def cell_overrides(cfg: Config, cell) -> tuple:
    """Overrides of one cell: both flows scaled, PR 0, every vehicle an HV."""
    t = cfg.traffic
    return (f"traffic.mainline_flow={t.mainline_flow * cell[0]}", f"traffic.ramp_flow={t.ramp_flow * cell[1]}",
            "traffic.penetration_rate=0.0", "env.method=hv")


def stop_share(summary: dict) -> float:
    """Share (%) of resolved ramp vehicles that failed (stopped on the acceleration lane, or collided)."""
    resolved = summary["ramp_resolved"]
    return 100.0 - summary["ramp_success_rate_pct"] if resolved > 0 else math.nan


def parse_seeds(text: str) -> list:
    """``"1001-1010"`` or ``"1,2,5"`` -> a list of ints."""
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    if not out or min(out) < 1:
        raise ValueError(f"--seeds {text!r}: give seeds >= 1 as 'A-B' or 'a,b,c'")
    return out


# --------------------------------------------------------------------------------------------------
def sumo_grid(config, seeds, out: Path, grid=None, workers: int = 2, settings: SumoSettings = SumoSettings(),
              show_progress: bool = True) -> dict:
    """{cell name: {"per_seed": [summary...], "merge_counts": pooled bin counts}} from SUMO; seeds whose
    ``seed_<n>.json`` is already there are read back, not run again (an interrupted grid resumes)."""
    from sumo_validate.evaluate import EvalSpec, run_seeds

    cfg = load_config(config)
    result = {}
    for cell in grid or cells():
        where = Path(out) / "sumo" / cell_name(cell)
        missing = [n for n in seeds if not (where / f"seed_{n}.json").is_file()]
        if missing:
            spec = EvalSpec(config=str(config), overrides=cell_overrides(cfg, cell), policy="keep", duration=DURATION,
                            settings=settings, trace=True)
            res = run_seeds(spec, missing, where, workers=workers, show_progress=show_progress)
            if res["failed"]:
                raise RuntimeError(f"SUMO seeds failed in cell {cell_name(cell)}: {res['failed']} (see {where})")
        summaries = [json.loads((where / f"seed_{n}.json").read_text()) for n in seeds]
        per_seed = [dict(s, stop_share_pct=stop_share(s)) for s in summaries]
        counts = sum(np.asarray(s["merge_share"], np.float64) * s["merges"] for s in per_seed if s["merges"] > 0)
        result[cell_name(cell)] = dict(per_seed=per_seed, merge_counts=np.asarray(counts).tolist())
    return result


def fast_grid(cfg: Config, envs: int, seed: int, grid=None) -> dict:
    """{cell name: traffic_summary (+ stop_share_pct, merge_counts)} of the fast simulator (with ``cfg``'s
    ``surrogate``), all cells in one call."""
    import jax

    from zmerge_jax.calibration import simulate, stack, traffic_summary
    from zmerge_jax.simulator import Simulator

    grid = grid or cells()
    base = replace(cfg, traffic=dict(penetration_rate=0.0))
    sim, params = Simulator.from_config(base)
    t = params.traffic
    groups = [params.replace(traffic=t.replace(mainline_flow=t.mainline_flow * m, ramp_flow=t.ramp_flow * r))
              for m, r in grid]
    steps = int(round(DURATION / base.sim.step_length))
    series = jax.device_get(simulate(sim, stack(groups), jax.random.PRNGKey(seed), envs, steps, per_road=True))
    dt = base.sim.step_length
    out = {}
    for g, cell in enumerate(grid):
        roads = {k: np.asarray(v[g], np.float64) for k, v in series.items()}  # (E, T...)
        s = traffic_summary({k: v.sum(axis=0) for k, v in roads.items()}, envs, steps, dt)
        s["stop_share_pct"] = stop_share(s)
        s["merge_counts"] = roads["merge_bins"].sum(axis=(0, 1)).tolist()
        per = [traffic_summary({k: v[e] for k, v in roads.items()}, 1, steps, dt) for e in range(envs)]
        s["per_road"] = {k: [p[k] for p in per] for k in PER_ROAD}
        out[cell_name(cell)] = s
    return out


def regimes(sumo: dict, fast: dict) -> list:
    """Per cell: SUMO's seeds and the fast model's roads (each a 300 s run) split by mean speed at
    ``FLOWING_SPEED``: the share that keeps flowing, and the ramp success and mean merge x of each part."""
    def split(speed, success, merge_x):
        speed, success, merge_x = (np.asarray(a, np.float64) for a in (speed, success, merge_x))
        flowing = speed >= FLOWING_SPEED
        part = lambda a, m: float(np.nanmean(a[m])) if m.any() else math.nan  # noqa: E731
        return dict(n=int(speed.size), flowing_share=float(flowing.mean()), success_flowing=part(success, flowing),
                    success_broken=part(success, ~flowing), merge_x_flowing=part(merge_x, flowing),
                    merge_x_broken=part(merge_x, ~flowing))
    rows = []
    for name, s in sumo.items():
        seeds = s["per_seed"]
        road = fast[name].get("per_road")
        row = dict(cell=name, sumo=split([p["average_speed_mps"] for p in seeds], [p["ramp_success_rate_pct"] for p in seeds],
                                         [p["merge_x_mean_m"] for p in seeds]))
        if road is not None:
            row["fast"] = split(road["average_speed_mps"], road["ramp_success_rate_pct"], road["merge_x_mean_m"])
        rows.append(row)
    return rows


def regimes_markdown(rows: list) -> str:
    head = ("| cell | SUMO seeds flowing | fast roads flowing | success flowing / broken, SUMO | fast "
            "| merge x flowing / broken, SUMO, m | fast |")
    lines = [head, "|---|---:|---:|---|---|---|---|"]
    f1 = lambda a, b: f"{a:.1f} / {b:.1f}"  # noqa: E731
    for r in rows:
        s, f = r["sumo"], r.get("fast")
        if f is None:
            continue
        lines.append(f"| {r['cell']} | {s['flowing_share'] * s['n']:.0f} of {s['n']} | {f['flowing_share'] * f['n']:.0f} "
                     f"of {f['n']} | {f1(s['success_flowing'], s['success_broken'])} | "
                     f"{f1(f['success_flowing'], f['success_broken'])} | {f1(s['merge_x_flowing'], s['merge_x_broken'])} | "
                     f"{f1(f['merge_x_flowing'], f['merge_x_broken'])} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------------
def tv_distance(a, b) -> float:
    """Total-variation distance of two histograms (counts)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.sum() <= 0 or b.sum() <= 0:
        return math.nan
    return float(0.5 * np.abs(a / a.sum() - b / b.sum()).sum())


def compare(sumo: dict, fast: dict) -> list:
    """One row per cell: SUMO mean/std/se, the fast value and each goal's verdict."""
    rows = []
    for name, s in sumo.items():
        f = fast[name]
        row = dict(cell=name, seeds=len(s["per_seed"]))
        for k in METRICS:
            vals = np.asarray([p[k] for p in s["per_seed"]], np.float64)
            vals = vals[np.isfinite(vals)]
            mean = float(vals.mean()) if vals.size else math.nan
            std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
            row[k] = dict(sumo=mean, std=std, se=std / math.sqrt(max(vals.size, 1)), fast=float(f[k]),
                          gap=float(f[k]) - mean)
        succ, spd, out = row["ramp_success_rate_pct"], row["average_speed_mps"], row["outflow_veh_per_h"]
        row["tv_merge_x"] = tv_distance(s["merge_counts"], f["merge_counts"])
        row["ok_success"] = abs(succ["gap"]) <= max(SUCCESS_TOLERANCE, 2 * succ["se"])
        row["ok_stop"] = abs(row["stop_share_pct"]["gap"]) <= STOP_TOLERANCE
        row["ok_tv"] = row["tv_merge_x"] <= TV_TOLERANCE
        row["ok_speed"] = abs(spd["gap"]) <= max(SPEED_TOLERANCE, spd["std"])
        row["ok_outflow"] = abs(out["gap"]) <= OUTFLOW_TOLERANCE * out["sumo"]
        rows.append(row)
    return rows


GOAL_KEYS = ("ok_success", "ok_stop", "ok_tv", "ok_speed", "ok_outflow")


def calibration_loss(sumo: dict, fast: dict, cfg: Config) -> float:
    """``zmerge calibrate``'s loss (``calibration.loss``: ``calibrate.metrics`` / ``tolerances`` of ``cfg``)
    over the grid's cells, each cell's SUMO target the mean over its seeds: the held-out check of a fit on the
    grid (docs/sim2sim.md section 4)."""
    from zmerge_jax.calibration import loss

    c = cfg.calibrate
    targets = {name: {m: float(np.nanmean([p[m] for p in s["per_seed"]])) for m in c.metrics}
               for name, s in sumo.items()}
    return loss(fast, targets, c.metrics, c.tolerances)


def summary_line(rows: list) -> str:
    mean_gap = float(np.mean([abs(r["ramp_success_rate_pct"]["gap"]) for r in rows]))
    met = ", ".join(f"{k[3:]} {sum(r[k] for r in rows)}/{len(rows)}" for k in GOAL_KEYS)
    return f"cells meeting each goal: {met}; mean |ramp success gap| {mean_gap:.1f} points (goal <= {MEAN_SUCCESS_GAP:g})"


def markdown(rows: list, before: list | None = None) -> str:
    """The grid as a table: SUMO mean +- std / fast (before -> after where ``before`` is given)."""
    prior = {r["cell"]: r for r in before or []}

    def cell_text(r, k, fmt):
        m = r[k]
        now = fmt.format(m["fast"])
        if r["cell"] in prior:
            now = f"{fmt.format(prior[r['cell']][k]['fast'])} -> {now}"
        return f"{fmt.format(m['sumo'])} +- {fmt.format(m['std'])} / {now}"

    cols = (("ramp_success_rate_pct", "ramp success, %", "{:.1f}"), ("stop_share_pct", "stopped, %", "{:.1f}"),
            ("average_speed_mps", "speed, m/s", "{:.2f}"), ("outflow_veh_per_h", "outflow, veh/h", "{:.0f}"),
            ("queue_accel_lane_mean", "queue accel. lane", "{:.2f}"), ("queue_premerge_mean", "queue pre-merge", "{:.2f}"),
            ("queue_ramp_mean", "queue ramp", "{:.2f}"))
    head = "| cell (mainline x, ramp x) | " + " | ".join(c[1] for c in cols) + " | TV merge x | goals met |"
    lines = [head, "|" + "---|" * (len(cols) + 3)]
    for r in rows:
        tv = f"{prior[r['cell']]['tv_merge_x']:.2f} -> {r['tv_merge_x']:.2f}" if r["cell"] in prior else f"{r['tv_merge_x']:.2f}"
        met = sum(r[k] for k in GOAL_KEYS)
        lines.append(f"| {r['cell']} | " + " | ".join(cell_text(r, k, f) for k, _, f in cols) + f" | {tv} | {met}/5 |")
    return "\n".join(lines) + "\n"


def plot(rows: list, sumo: dict, fast: dict, path: Path, before: dict | None = None) -> None:
    """Ramp success per cell (SUMO mean +- std, fast before and after) and the pooled merge positions."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["cell"] for r in rows]
    per_road = all("per_road" in fast[n] for n in names)
    fig, axes = plt.subplots(1, 3 if per_road else 2, figsize=(19 if per_road else 13, 4.5))
    x = np.arange(len(names))
    ax = axes[0]
    ax.errorbar(x, [r["ramp_success_rate_pct"]["sumo"] for r in rows],
                yerr=[r["ramp_success_rate_pct"]["std"] for r in rows], fmt="o", color="k", capsize=3, label="SUMO")
    if before:
        ax.plot(x, [before[n]["ramp_success_rate_pct"] for n in names], "s", color="tab:gray", label="fast, before")
    ax.plot(x, [fast[n]["ramp_success_rate_pct"] for n in names], "D", color="tab:blue", label="fast, now")
    ax.set_xticks(x, [n.replace("main_", "m").replace("_ramp_", "/r") for n in names], rotation=30)
    ax.set_ylabel("ramp success, %")
    ax.legend()
    ax = axes[1]
    bins = np.arange(len(next(iter(sumo.values()))["merge_counts"]))
    for label, hist, style in (("SUMO", sum(np.asarray(s["merge_counts"]) for s in sumo.values()), "k-"),
                               ("fast, now", sum(np.asarray(f["merge_counts"]) for f in fast.values()), "b-")) + (
            (("fast, before", sum(np.asarray(before[n]["merge_counts"]) for n in names), "--"),) if before else ()):
        ax.plot(200 + 10 * bins + 5, np.asarray(hist) / max(np.sum(hist), 1), style, label=label, marker="o")
    ax.set_xlabel("merge position x, m (10 m bins)")
    ax.set_ylabel("share of merges, all cells")
    ax.legend()
    if per_road:  # each 300 s run: SUMO seeds and fast roads of the cells at mainline >= 1x
        ax = axes[2]
        heavy = [n for n in names if float(n.split("_")[1]) >= 1.0]
        for i, n in enumerate(heavy):
            color = f"C{i}"
            ax.plot([p["average_speed_mps"] for p in sumo[n]["per_seed"]],
                    [p["ramp_success_rate_pct"] for p in sumo[n]["per_seed"]], "o", color=color, mfc="none", ms=8,
                    label=f"{n}: SUMO seeds (o), fast roads (.)")
            ax.plot(fast[n]["per_road"]["average_speed_mps"], fast[n]["per_road"]["ramp_success_rate_pct"], ".",
                    color=color)
        ax.axvline(FLOWING_SPEED, color="k", lw=0.5)
        ax.set_xlabel("mean speed of the run, m/s")
        ax.set_ylabel("ramp success of the run, %")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sumo_validate.merge_grid", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--seeds", default="101-110", help="SUMO seeds, 'A-B' or 'a,b,c' (docs/seeds.md)")
    parser.add_argument("--out", default="results/merge_grid")
    parser.add_argument("--envs", type=int, default=32, help="fast-simulator roads per cell")
    parser.add_argument("--fast-seed", type=int, default=7)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--mainline", type=float, nargs="+", default=list(MAINLINE_FACTORS),
                        help="mainline demand factors (cells run in this order)")
    parser.add_argument("--ramp", type=float, nargs="+", default=list(RAMP_FACTORS), help="ramp demand factors")
    parser.add_argument("--before", default=None, help="a fast.json of another run (the model before) to compare")
    parser.add_argument("--fast", default=None, help="reuse this fast.json (of the same config) instead of running")
    parser.add_argument("--sumo-only", action="store_true")
    parser.add_argument("--fast-only", action="store_true", help="only the fast simulator (writes fast.json)")
    parser.add_argument("--surrogate", default=None, metavar="YAML",
                        help="the fast simulator takes this config's surrogate (e.g. configs/calibrated.yaml)")
    parser.add_argument("--markdown", default=None, help="also write the table here")
    parser.add_argument("--figure", default=None, help="also draw the figure here (png)")
    args = parser.parse_args(argv)
    if args.envs < 1 or args.workers < 1:
        parser.error("--envs and --workers must be >= 1")
    seeds = parse_seeds(args.seeds)
    grid = [(m, r) for r in args.ramp for m in args.mainline]
    if any(f <= 0 for cell in grid for f in cell):
        parser.error("--mainline and --ramp factors must be > 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(args.config)
    fast = json.loads(Path(args.fast).read_text()) if args.fast else None
    if fast is None and not args.sumo_only:
        from zmerge_jax.calibration import calibrated_config

        fast = fast_grid(calibrated_config(args.surrogate, cfg) if args.surrogate else cfg, args.envs, args.fast_seed, grid)
        (out / "fast.json").write_text(json.dumps(fast, indent=2, default=float))
    if args.fast_only:
        return 0
    sumo = sumo_grid(args.config, seeds, out, grid, workers=args.workers)
    missing = [name for name in sumo if fast is not None and name not in fast]
    if missing:
        parser.error(f"--fast {args.fast} has no cells {missing}")
    if fast is None:
        return 0
    fast = {name: fast[name] for name in sumo}
    rows = compare(sumo, fast)
    before_fast = json.loads(Path(args.before).read_text()) if args.before else None
    before_rows = compare(sumo, before_fast) if before_fast else None
    split = regimes(sumo, fast)
    table = markdown(rows, before_rows)
    print(f"SUMO seeds {seeds[0]}-{seeds[-1]} ({len(seeds)}), fast {args.envs} roads per cell (seed {args.fast_seed})")
    print(table)
    losses = dict(now=calibration_loss(sumo, fast, cfg),
                  before=calibration_loss(sumo, before_fast, cfg) if before_fast else None)
    if before_rows:
        print("before: " + summary_line(before_rows) + f"; calibration loss {losses['before']:.3f}")
    print("now:    " + summary_line(rows) + f"; calibration loss {losses['now']:.3f}")
    (out / "grid.json").write_text(json.dumps(dict(seeds=seeds, envs=args.envs, fast_seed=args.fast_seed, rows=rows,
                                                   before=before_rows, regimes=split, calibration_loss=losses),
                                              indent=2, default=float))
    print(f"runs flowing (mean speed >= {FLOWING_SPEED:g} m/s):")
    print(regimes_markdown(split))
    if args.markdown:
        Path(args.markdown).write_text(table + "\n" + regimes_markdown(split))
    if args.figure:
        plot(rows, sumo, fast, Path(args.figure), before_fast)
    return 0


if __name__ == "__main__":
    sys.exit(main())
