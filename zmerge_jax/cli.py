"""Command line.

    zmerge simulate --config configs/default.yaml --envs E --steps N [--policy keep|random|rule] [--json] [--plot DIR]
    zmerge train --config configs/fast.yaml --method zmerge --out runs/NAME [--resume] [--max-minutes M]
    zmerge eval --checkpoint runs/NAME [--pr 0.6] [--episodes N] [--json]
    zmerge sumo-eval [--checkpoint runs/NAME | --policy keep|rule] [--pr 0.6] [--seeds 5] [--json]   (SUMO twin)
    zmerge calibrate [--config configs/default.yaml] [--out results/calibration] [--write-config PATH]
    zmerge render [--checkpoint runs/NAME | --policy rule] [--sumo] [--from S --to S] [--out merge.gif|.mp4|.html]
    zmerge reproduce --out results/reproduce [--quick] [--backend local|ray]   (every method x PR in SUMO)
    zmerge ship runs/NAME --name NAME [--sumo DIR]   (a trained policy into policies/NAME with its card)
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from zmerge_jax.config import ConfigError, load_config
from zmerge_jax.methods import METHODS

DEFAULT_CONFIG = "configs/default.yaml"


def _positive_int(name):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {value}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="zmerge", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run the fast simulator and print a metrics summary")
    _config_args(sim)
    sim.add_argument("--envs", type=_positive_int("--envs"), default=64, help="parallel environments")
    sim.add_argument("--steps", type=_positive_int("--steps"), default=3000, help="steps of dt per environment")
    sim.add_argument("--seed", type=int, default=None, help="PRNG seed (default: config seed)")
    sim.add_argument("--chunk", type=_positive_int("--chunk"), default=250, help="steps per compiled chunk")
    sim.add_argument("--json", action="store_true", help="print the summary as JSON")
    sim.add_argument("--plot", type=Path, default=None, metavar="DIR",
                     help="write space_time.png and speed.png into DIR")
    sim.add_argument("--no-progress", action="store_true", help="no progress bar")
    sim.add_argument("--policy", choices=("keep", "random", "rule"), default=None,
                     help="drive the AVs with a reference policy in the multi-agent environment "
                          "(default: no policy, AVs drive as HVs in the bare simulator)")
    sim.add_argument("--method", choices=METHOD_CHOICES, default=None,
                     help="method whose action and observation masks apply (default: the config's env.method)")
    tr = sub.add_parser("train", help="train a method with multi-agent Double P-DQN")
    _config_args(tr)
    tr.add_argument("--method", choices=METHOD_CHOICES, default=None, help="method to train (default: the config's env.method)")
    tr.add_argument("--out", type=Path, required=True, help="run folder (logs, checkpoints, learning curve)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    tr.add_argument("--max-minutes", type=float, default=None, help="stop (with a checkpoint) after this wall-clock time")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.add_argument("--json", action="store_true", help="print the summary as JSON")

    ev = sub.add_parser("eval", help="score a trained policy in the fast simulator beside the keep and rule policies")
    ev.add_argument("--checkpoint", type=Path, required=True, help="run folder or checkpoint file")
    ev.add_argument("--pr", type=float, default=None, help="penetration rate (default: the run's train.eval_penetration_rate)")
    ev.add_argument("--episodes", type=_positive_int("--episodes"), default=None,
                    help="evaluation roads, one episode each (default: the run's train.eval_envs)")
    ev.add_argument("--steps", type=_positive_int("--steps"), default=None,
                    help="steps per episode (default: the run's train.eval_steps)")
    ev.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's train.eval_seed)")
    ev.add_argument("--json", action="store_true", help="print the results as JSON")
    from sumo_validate.cli import add_calibrate_parser, add_parser as add_sumo_eval  # SUMO is imported when it runs
    add_sumo_eval(sub)
    add_calibrate_parser(sub)
    from zmerge_jax.apps.render import add_parser as add_render
    add_render(sub)
    from zmerge_jax.apps.reproduce import add_parser as add_reproduce
    add_reproduce(sub)
    from zmerge_jax.apps.ship import add_parser as add_ship
    add_ship(sub)
    return parser


METHOD_CHOICES = tuple(METHODS)


def _config_args(p):
    p.add_argument("--config", default=DEFAULT_CONFIG, help="YAML config (default: %(default)s)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set traffic.penetration_rate=0.4 (repeatable)")


def cmd_train(args) -> int:
    from zmerge_jax.training.loop import run_training

    overrides = list(args.overrides) + ([f"env.method={args.method}"] if args.method else [])
    cfg = load_config(args.config, overrides)
    if cfg.env.method == "hv":
        trainable = ", ".join(name for name, spec in METHODS.items() if spec.has_agents)
        raise ConfigError(f"env.method = 'hv' has no agents to train; choose one of {trainable}")
    max_s = None if args.max_minutes is None else 60.0 * args.max_minutes
    summary = run_training(cfg, args.out, resume=args.resume, progress=not (args.no_progress or args.json),
                           max_seconds=max_s)
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
    else:
        print(format_comparison({"learned": summary["final_eval"], **summary["references"]},
                                f"{summary['method']} after {summary['step']} steps ({summary['wall_s'] / 60:.1f} min, "
                                f"stopped by {summary['stopped_by']}); beats rule: {summary['beats_rule']}",
                                (cfg.metrics.comfort_accel, cfg.metrics.acceptable_accel)))
        print(f"run folder: {summary['run']} (learning_curve.png, train.csv, eval.csv, tb/)")
        b = summary["best_eval"]
        if b["step"] is not None:
            print(f"best evaluation: step {b['step']} ({b['metric']} {b['score']:.4f}): {b['file']}")
    _warn_slot_starved(summary["slot_starved"], cfg.traffic.max_vehicles, "in training and its evaluations")
    return 0


def _warn_slot_starved(count: float, max_vehicles: int, where: str = "") -> None:
    """Print ``metrics.slot_starved_warning`` to stderr when any insertion found every slot taken."""
    from zmerge_jax.metrics import slot_starved_warning
    msg = slot_starved_warning(count, max_vehicles, where)
    if msg:
        print(f"zmerge: {msg}", file=sys.stderr)


def cmd_eval(args) -> int:
    from zmerge_jax.training.loop import score_checkpoint

    out = score_checkpoint(args.checkpoint, episodes=args.episodes, steps=args.steps, seed=args.seed, pr=args.pr)
    results = out["results"]
    if args.json:
        print(json.dumps(out, indent=2, default=float))
    else:
        print(format_comparison(results, f"{out['method']} from {args.checkpoint} at PR {out['penetration_rate']}, "
                                         f"{out['episodes']} episodes x {out['steps']} steps, seed {out['seed']}; "
                                         f"beats rule: {out['beats_rule']}", out["accel_thresholds"]))
    starved = sum(r.get("slot_starved", 0.0) for r in results.values())
    _warn_slot_starved(starved, out["max_vehicles"], "in the evaluation")
    return 0


COMPARISON_ROWS = (
    ("ramp success rate, %", "ramp_success_rate_pct", "{:.1f}"),
    ("ramp served (merged), veh/h per env", "ramp_served_veh_per_h", "{:.0f}"),
    ("ramp arrivals waiting at the end, %", "ramp_waiting_share_pct", "{:.1f}"),
    ("average speed, m/s", "average_speed_mps", "{:.2f}"),
    ("AV average speed, m/s", "av_average_speed_mps", "{:.2f}"),
    ("AV collision rate, %", "av_collision_rate_pct", "{:.2f}"),
    ("collisions (vehicles)", "collisions", "{:.0f}"),
    ("queue, acceleration lane", "queue_accel_lane_mean", "{:.2f}"),
    ("queue, pre-merging", "queue_premerge_mean", "{:.2f}"),
    ("outflow, veh/h per env", "outflow_veh_per_h", "{:.0f}"),
    ("|a| > {comfort} m/s^2, %", "share_above_comfort_pct", "{:.1f}"),
    ("|a| > {acceptable} m/s^2, %", "share_above_acceptable_pct", "{:.1f}"),
    ("|jerk|, m/s^3", "mean_abs_jerk_mps3", "{:.2f}"),
    ("AVs past warm-up: |a| > {comfort} m/s^2, %", "av_past_warmup_share_above_comfort_pct", "{:.1f}"),
    ("AVs past warm-up: |a| > {acceptable} m/s^2, %", "av_past_warmup_share_above_acceptable_pct", "{:.1f}"),
    ("AVs past warm-up: |jerk|, m/s^3", "av_past_warmup_mean_abs_jerk_mps3", "{:.2f}"),
    ("reward per agent-step", "reward_per_agent_step", "{:.4f}"),
    ("invalid actions, %", "invalid_action_share_pct", "{:.2f}"),
)


def format_comparison(results: dict, title: str, thresholds: tuple[float, float]) -> str:
    """A table of the metrics of docs/metrics.md, one column per policy; ``thresholds`` are the run's
    (``metrics.comfort_accel``, ``metrics.acceptable_accel``), m/s^2."""
    from zmerge_jax.metrics import accel_labels

    names = list(results)
    rows = [(label.format(**accel_labels(thresholds)), key, fmt) for label, key, fmt in COMPARISON_ROWS]
    width = max(len(r[0]) for r in rows)
    lines = [title, f"{'':<{width}}  " + "  ".join(f"{n:>10}" for n in names)]
    for label, key, fmt in rows:
        cells = [fmt.format(results[n].get(key, float("nan"))) for n in names]
        lines.append(f"{label:<{width}}  " + "  ".join(f"{c:>10}" for c in cells))
    return "\n".join(lines)


def cmd_simulate(args) -> int:
    import jax
    import numpy as np
    from tqdm import tqdm

    from zmerge_jax.metrics import accel_thresholds, summarize, summarize_agents
    from zmerge_jax.rollout import ChunkedRollout
    from zmerge_jax.simulator import Simulator

    overrides = list(args.overrides) + ([f"env.method={args.method}"] if args.method else [])
    cfg = load_config(args.config, overrides)
    seed = cfg.seed if args.seed is None else args.seed
    chunk = min(args.chunk, args.steps)
    num_chunks = math.ceil(args.steps / chunk)
    if args.policy is None:
        sim, params = Simulator.from_config(cfg)
        runner = ChunkedRollout(sim, params, args.envs, chunk, record_env0=args.plot is not None)
    else:
        from zmerge_jax.agents.reference import POLICIES
        from zmerge_jax.env import MergeEnv
        env, params = MergeEnv.from_config(cfg)
        sim = env.sim
        runner = ChunkedRollout(sim, params, args.envs, chunk, record_env0=args.plot is not None, env=env,
                                policy=POLICIES[args.policy](env))
    key = jax.random.PRNGKey(seed)
    key, key_reset = jax.random.split(key)
    states = runner.reset(key_reset)
    sums, trajs = [], []
    t0 = time.perf_counter()
    bar = tqdm(total=num_chunks * chunk, unit="step", disable=args.no_progress or args.json, file=sys.stderr,
               desc=f"simulate {args.envs} envs")
    for _ in range(num_chunks):
        key, k = jax.random.split(key)
        states, s, traj = runner.run_chunk(states, k)
        sums.append(jax.device_get(s))
        if traj is not None:
            trajs.append(jax.device_get(traj))
        bar.update(chunk)
    bar.close()
    wall = time.perf_counter() - t0
    steps = num_chunks * chunk
    series = {k: np.concatenate([s[k] for s in sums]) for k in sums[0]}
    summary = summarize(series, args.envs, steps, cfg.sim.step_length)
    summary["wall_s"] = wall
    summary["vehicle_steps_per_s"] = summary["vehicle_steps"] / wall
    summary["config"] = str(args.config)
    summary["overrides"] = overrides
    summary["policy"] = args.policy
    summary["accel_thresholds"] = accel_thresholds(cfg.metrics)
    summary["method"] = cfg.env.method if args.policy else None
    if args.policy is not None:
        summary.update(summarize_agents(series))
    if args.plot is not None:
        from zmerge_jax.rollout import Trajectory
        from zmerge_jax.viz import space_time_diagram, speed_over_time
        args.plot.mkdir(parents=True, exist_ok=True)
        traj = Trajectory(*(np.concatenate([getattr(t, f) for t in trajs]) for f in ("x", "v", "lane", "active")))
        series["num_envs"] = args.envs
        summary["plots"] = [str(space_time_diagram(traj, cfg.sim.step_length, cfg.road.speed_limit,
                                                   cfg.road.num_lanes, args.plot / "space_time.png")),
                            str(speed_over_time(series, cfg.sim.step_length, args.plot / "speed.png"))]
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
    else:
        print(format_summary(summary))
    _warn_slot_starved(summary["slot_starved"], cfg.traffic.max_vehicles)
    return 0


def format_summary(summary: dict) -> str:
    from zmerge_jax.metrics import accel_labels

    rows = [
        ("environments x steps", f"{summary['envs']} x {summary['steps']} ({summary['simulated_hours']:.1f} h simulated)"),
        ("vehicles on the segment", f"{summary['mean_vehicles_on_road']:.1f} (mean per env)"),
        ("average speed", f"{summary['average_speed_mps']:.2f} m/s"),
        ("AV average speed", f"{summary['av_average_speed_mps']:.2f} m/s"),
        ("collisions", f"{summary['collisions']:.0f} vehicles; AV collision rate {summary['av_collision_rate_pct']:.2f} %"),
        ("ramp success rate", f"{summary['ramp_success_rate_pct']:.1f} % of {summary['ramp_resolved']:.0f} resolved"),
        ("ramp served; still waiting", f"{summary['ramp_served_veh_per_h']:.0f} veh/h per env merged; "
                                       f"{summary['ramp_waiting_share_pct']:.1f} % of {summary['ramp_arrivals']:.0f} "
                                       "arrivals at the end"),
        ("queue, acceleration lane", f"{summary['queue_accel_lane_mean']:.2f} vehicles"),
        ("queue, pre-merging mainline", f"{summary['queue_premerge_mean']:.2f} vehicles"),
        ("queue, on-ramp", f"{summary['queue_ramp_mean']:.2f} vehicles"),
        ("inflow / outflow", f"{summary['inflow_veh_per_h']:.0f} / {summary['outflow_veh_per_h']:.0f} veh/h per env"),
        ("insertion backlog (end)", f"{summary['backlog_final_mean']:.1f} vehicles per env"),
        ("slot-starved insertions", f"{summary['slot_starved']:.0f} (every vehicle slot taken; 0 expected)"),
        ("|a| mean; > {comfort}; > {acceptable}".format(**accel_labels(summary["accel_thresholds"])),
         f"{summary['mean_abs_accel_mps2']:.2f} m/s^2; {summary['share_above_comfort_pct']:.1f} %; "
                                     f"{summary['share_above_acceptable_pct']:.1f} %"),
        ("|jerk| mean", f"{summary['mean_abs_jerk_mps3']:.2f} m/s^3"),
        ("AVs past warm-up: > {comfort}; > {acceptable}; |jerk|".format(**accel_labels(summary["accel_thresholds"])),
         f"{summary['av_past_warmup_share_above_comfort_pct']:.1f} %; "
         f"{summary['av_past_warmup_share_above_acceptable_pct']:.1f} %; {summary['av_past_warmup_mean_abs_jerk_mps3']:.2f} m/s^3"),
        ("lane changes per vehicle", f"{summary['lane_changes_per_veh']:.3f}"),
        ("throughput", f"{summary['vehicle_steps_per_s'] / 1e6:.2f} M vehicle-steps/s ({summary['wall_s']:.1f} s wall, incl. compile)"),
    ]
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    if summary.get("policy"):
        lines.insert(0, f"{'policy / method':<{width}}  {summary['policy']} / {summary['method']}")
        lines.append(f"{'reward per agent-step':<{width}}  {summary['reward_per_agent_step']:.4f} "
                     f"({summary['agent_steps']:.0f} agent-steps)")
        terms = ", ".join(f"{k} {v:.3f}" for k, v in summary["reward_terms_per_agent_step"].items())
        lines.append(f"{'  raw terms per agent-step':<{width}}  {terms}")
        lines.append(f"{'invalid actions (profiler)':<{width}}  {summary['invalid_action_share_pct']:.2f} % of agent-steps")
    if "plots" in summary:
        lines.append(f"{'plots':<{width}}  {', '.join(summary['plots'])}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "simulate":
            return cmd_simulate(args)
        if args.command == "train":
            return cmd_train(args)
        if args.command == "eval":
            return cmd_eval(args)
        if hasattr(args, "func"):
            return args.func(args)
    except ConfigError as err:
        print(f"zmerge: config error: {err}", file=sys.stderr)
        return 2
    except Exception as err:
        from zmerge_jax.policy import CheckpointError
        if isinstance(err, CheckpointError):
            print(f"zmerge: checkpoint error: {err}", file=sys.stderr)
            return 2
        raise
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
