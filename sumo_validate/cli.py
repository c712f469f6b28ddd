"""``zmerge sumo-eval``: score a policy in SUMO over seeds (``sumo_validate.evaluate``).

    zmerge sumo-eval --policy rule --pr 0.6 --seeds 5 --duration 300 --out results/sumo_eval
    zmerge sumo-eval --checkpoint runs/NAME --seeds 5 --json

Prints mean and std over the finished seeds of every metric; writes ``results.json``, ``seed_<n>.json`` and
``seed_<n>_series.csv`` into ``--out``. Exit code 0 when every seed finished, 1 when some failed (the
others are still written), 2 when the run cannot start (config, checkpoint, SUMO missing).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

DEFAULT_CONFIG = "configs/default.yaml"
DEFAULT_OUT = "results/sumo_eval"
TABLE_ROWS = (  # (summary key, label, format)
    ("average_speed_mps", "average speed, m/s", "{:.2f}"),
    ("av_average_speed_mps", "AV average speed, m/s", "{:.2f}"),
    ("av_collision_rate_pct", "AV collision rate, %", "{:.2f}"),
    ("collisions", "vehicles removed by collisions", "{:.1f}"),
    ("ramp_success_rate_pct", "ramp success rate, %", "{:.1f}"),
    ("ramp_resolved", "ramp vehicles resolved", "{:.1f}"),
    ("ramp_served_veh_per_h", "ramp vehicles served (merged), veh/h", "{:.0f}"),
    ("ramp_waiting_share_pct", "ramp arrivals still waiting at the end, %", "{:.1f}"),
    ("ramp_success_of_arrivals_pct", "successful merges per ramp arrival, %", "{:.1f}"),
    ("queue_accel_lane_mean", "queue, acceleration lane, veh", "{:.2f}"),
    ("queue_premerge_mean", "queue, pre-merging mainline, veh", "{:.2f}"),
    ("queue_ramp_mean", "queue, on-ramp, veh", "{:.2f}"),
    ("inflow_veh_per_h", "inflow, veh/h", "{:.0f}"),
    ("outflow_veh_per_h", "outflow, veh/h", "{:.0f}"),
    ("backlog_final_mean", "insertion backlog at the end, veh", "{:.1f}"),
    ("mean_abs_accel_mps2", "|a| mean, m/s^2", "{:.2f}"),
    ("share_above_comfort_pct", "|a| > 1.47 m/s^2, % of vehicle-steps", "{:.1f}"),
    ("share_above_acceptable_pct", "|a| > 2.12 m/s^2, % of vehicle-steps", "{:.1f}"),
    ("mean_abs_jerk_mps3", "|jerk| mean, m/s^3", "{:.2f}"),
    ("av_past_warmup_share_above_comfort_pct", "AVs past warm-up: |a| > 1.47 m/s^2, %", "{:.1f}"),
    ("av_past_warmup_share_above_acceptable_pct", "AVs past warm-up: |a| > 2.12 m/s^2, %", "{:.1f}"),
    ("av_past_warmup_mean_abs_jerk_mps3", "AVs past warm-up: |jerk| mean, m/s^3", "{:.2f}"),
    ("lane_changes_per_veh", "lane changes per vehicle", "{:.3f}"),
    ("reward_per_agent_step", "reward per agent-step", "{:.4f}"),
    ("invalid_action_share_pct", "actions replaced by the profiler, %", "{:.2f}"),
    ("decision_ms_p50", "decision latency p50, ms (all agents)", "{:.3f}"),
    ("decision_ms_p90", "decision latency p90, ms (all agents)", "{:.3f}"),
    ("step_ms_p50", "closed-loop step p50, ms", "{:.3f}"),
    ("step_ms_p90", "closed-loop step p90, ms", "{:.3f}"),
)


def _positive(kind, name):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a positive number, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {value}")
        return value
    return parse


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``sumo-eval`` to ``zmerge``'s subcommands; the parsed namespace carries ``func=main``."""
    p = subparsers.add_parser("sumo-eval", help="score a policy in SUMO (the twin) over seeds",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--checkpoint", default=None, metavar="PATH",
                       help="a trained policy (runs/NAME); its config is the scenario")
    which.add_argument("--policy", choices=("keep", "rule", "random"), default=None,
                       help="a reference policy (default: rule when no --checkpoint)")
    p.add_argument("--config", default=None,
                   help=f"YAML config for a reference policy (default: {DEFAULT_CONFIG}); not with --checkpoint")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (repeatable)")
    p.add_argument("--pr", type=float, default=None, help="penetration rate (default: the config's)")
    p.add_argument("--seeds", type=_positive(int, "--seeds"), default=5, help="number of seeds (1..N)")
    p.add_argument("--first-seed", type=int, default=1, help="first SUMO seed (default: %(default)s)")
    p.add_argument("--duration", type=_positive(float, "--duration"), default=300.0, help="simulated seconds per seed")
    p.add_argument("--workers", type=_positive(int, "--workers"), default=None,
                   help="parallel processes (default: min(seeds, CPU cores))")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local processes, or Ray tasks (needs ray; uses RAY_ADDRESS when set)")
    p.add_argument("--no-pin-cpu", action="store_true",
                   help="do not run each local worker on a core of its own (SumoSettings.pin_cpu; for a busy machine)")
    p.add_argument("--cache-dir", default=None, help="where built SUMO scenarios are kept "
                                                     "(default: $ZMERGE_SUMO_CACHE or ~/.cache/zmerge/sumo)")
    p.add_argument("--out", type=Path, default=Path(DEFAULT_OUT), help="output directory (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print results.json's aggregate as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)
    return p


def format_table(results: dict) -> str:
    agg = results["aggregate"]
    n = len(results["finished"])
    lines = [f"{'metric':<40}  {'mean':>10}  {'std':>10}   ({n} of {len(results['seeds'])} seeds)"]
    for key, label, fmt in TABLE_ROWS:
        if key in agg:
            lines.append(f"{label:<40}  {fmt.format(agg[key]['mean']):>10}  {fmt.format(agg[key]['std']):>10}")
    for seed, error in sorted(results["failed"].items()):
        lines.append(f"seed {seed} FAILED: {error}")
    return "\n".join(lines)


def main(args) -> int:
    from zmerge_jax.config import ConfigError

    from sumo_validate.evaluate import EvalError, EvalSpec, run_seeds
    from sumo_validate.network import NetworkError
    from sumo_validate.settings import SettingsError, SumoNotAvailable, SumoSettings, import_sumo

    try:
        import_sumo()
        if args.checkpoint and args.config:
            raise EvalError("--config is for reference policies; a checkpoint carries its own config "
                            "(change settings with --set)")
        overrides = tuple(args.overrides) + ((f"traffic.penetration_rate={args.pr}",) if args.pr is not None else ())
        settings = SumoSettings(cache_dir=args.cache_dir or "", pin_cpu=not args.no_pin_cpu)
        spec = EvalSpec(config=None if args.checkpoint else (args.config or DEFAULT_CONFIG), overrides=overrides,
                        policy=None if args.checkpoint else (args.policy or "rule"), checkpoint=args.checkpoint,
                        duration=args.duration, settings=settings)
        seeds = list(range(args.first_seed, args.first_seed + args.seeds))
        workers = args.workers or min(len(seeds), os.cpu_count() or 1)
        results = run_seeds(spec, seeds, args.out, workers=workers, backend=args.backend,
                            show_progress=not (args.no_progress or args.json))
    except (ConfigError, EvalError, NetworkError, SettingsError, SumoNotAvailable) as err:
        print(f"zmerge sumo-eval: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(dict(aggregate=results["aggregate"], finished=results["finished"],
                              failed=results["failed"], out=str(args.out)), indent=2, default=float))
    else:
        print(format_table(results))
        print(f"results: {args.out / 'results.json'}")
    return 1 if results["failed"] else 0


def add_calibrate_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``calibrate`` (``sumo_validate.calibrate.calibrate``) to ``zmerge``'s subcommands."""
    from sumo_validate import calibrate

    p = subparsers.add_parser("calibrate", help="fit the fast simulator's lane-change model to SUMO",
                              description=calibrate.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=DEFAULT_CONFIG, help="YAML config (its calibrate section; default: %(default)s)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. calibrate.iterations=2 (repeatable)")
    p.add_argument("--out", type=Path, default=Path("results/calibration"), help="output directory (default: %(default)s)")
    p.add_argument("--write-config", type=Path, default=None, metavar="PATH",
                   help="also write the calibrated config there (e.g. configs/calibrated.yaml)")
    p.add_argument("--workers", type=_positive(int, "--workers"), default=None,
                   help="parallel SUMO processes (default: CPU cores)")
    p.add_argument("--cache-dir", default=None, help="where built SUMO scenarios are kept")
    p.add_argument("--json", action="store_true", help="print the report's check section as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=calibrate_main)
    return p


def calibrate_main(args) -> int:
    from zmerge_jax.config import ConfigError

    from sumo_validate.calibrate import calibrate
    from sumo_validate.evaluate import EvalError
    from sumo_validate.network import NetworkError
    from sumo_validate.settings import SettingsError, SumoNotAvailable, SumoSettings, import_sumo

    try:
        import_sumo()
        settings = SumoSettings(cache_dir=args.cache_dir) if args.cache_dir else SumoSettings()
        report = calibrate(args.config, tuple(args.overrides), args.out, args.workers or os.cpu_count() or 1,
                                   args.write_config, settings, show_progress=not (args.no_progress or args.json))
    except (ConfigError, EvalError, NetworkError, SettingsError, SumoNotAvailable) as err:
        print(f"zmerge calibrate: {err}", file=sys.stderr)
        return 2
    check = report["check"]
    if args.json:
        print(json.dumps(dict(search=report["search"], losses=check["losses"], mean_abs_gap=check["mean_abs_gap"]),
                         indent=2, default=float))
        return 0
    s = report["search"]
    print("fitted surrogate scales: " + ", ".join(f"{p} x{v:.3g}" for p, v in zip(s["params"], s["best_scales"])))
    print(f"fit loss {s['best_loss']:.3f} (uncalibrated {s['identity_loss']:.3f}) on SUMO seeds "
          f"{report['calibrate']['fit_seeds']} at demands {report['calibrate']['fit_demands']}")
    for split, by_variant in check["losses"].items():
        print(f"check loss, {split}, SUMO seeds {check['seeds']}: before {by_variant['before']:.3f}, "
              f"after {by_variant['after']:.3f}")
    print((args.out / "gaps.md").read_text())
    print(f"report: {args.out / 'calibration.json'}; config: {args.write_config or args.out / 'calibrated.yaml'}")
    return 0
