"""Ramp vehicles one by one, AVs and HVs apart: where a policy's ramp success differs between the simulators.

    python -m sumo_validate.ramp_fates --checkpoint policies/baseline3 --seeds 301-306 [--duration 300]
        [--envs 16] [--fast-seed 7] [--set section.key=value ...] [--markdown F] [--json F]

A policy's ramp success sums two populations at a PR between 0 and 1: the AVs it drives and the human drivers
around them. This runs the checkpoint greedy from an empty road in the fast simulator (``--envs`` roads of PRNG
seed ``--fast-seed``) and in SUMO (one twin run per seed), records every slot after each step (x, v, lane,
active, AV or not, entered on the ramp, stopped), and follows each ramp vehicle (a slot's stretch of active
steps that starts on lane 0, ``merge_events.vehicle_spans``): whether it reached lane 1, whether it stopped on
the acceleration lane before that (below ``metrics.stop_speed``: the ramp-success definition of
docs/metrics.md), whether it left the road on lane 0 before the run's end (removed by a collision), or was still
on the ramp or acceleration lane at the end without having stopped (unresolved: the metrics count a stop as
resolved, a failure); where it merged; its speed
at the merging point. Per simulator and population (``fate_summary``): ramp success over the resolved vehicles
(the definition of ``ramp_success_rate_pct``), the stop share, the removed share, the median merge x and the
mean speed at the merging point; per run (``run_summary``): its ramp success and its first stopper.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sumo_validate.merge_events import vehicle_spans

FIELDS = ("active", "is_av", "from_ramp", "lane", "x", "v", "stopped")  # VehicleState fields recorded per step
GROUPS = ("AV", "HV")


def vehicle_fates(rec: dict, merge_start: float) -> list[dict]:
    """Per ramp vehicle of one run's record (``FIELDS`` -> (T, N) arrays after each step), in slot order: ``av``,
    ``merged``, ``stopped`` (before merging), ``removed`` (left the road on lane 0 before the record's end),
    ``open`` (on lane 0 at the end, never stopped: unresolved), ``merge_x``, ``speed_at_mp`` (m/s at its first
    step at or past ``merge_start``; nan if it never got there) and ``stop_step`` (its first stop's step, -1: none)."""
    steps = rec["active"].shape[0]
    fates = []
    for slot, start, end in vehicle_spans(rec["active"], rec["x"]):
        if not (rec["from_ramp"][start, slot] and rec["lane"][start, slot] == 0):
            continue
        lane, x, v = rec["lane"][start:end, slot], rec["x"][start:end, slot], rec["v"][start:end, slot]
        merged_at = np.flatnonzero(lane >= 1)
        stops = np.flatnonzero(rec["stopped"][start:end, slot])
        merged = merged_at.size > 0
        at_mp = np.flatnonzero(x >= merge_start)
        fates.append(dict(
            av=bool(rec["is_av"][start, slot]), merged=merged,
            stopped=bool(stops.size and (not merged or stops[0] <= merged_at[0])),
            removed=not merged and end < steps,
            open=not merged and not stops.size and end == steps,
            merge_x=float(x[merged_at[0]]) if merged else float("nan"),
            speed_at_mp=float(v[at_mp[0]]) if at_mp.size else float("nan"),
            stop_step=int(start + stops[0]) if stops.size else -1))
    return fates


def success_pct(fates: list[dict]) -> tuple[float, int]:
    """(ramp success over the resolved vehicles of ``fates``, %, and how many were resolved)."""
    resolved = [f for f in fates if not f["open"]]
    success = sum(f["merged"] and not f["stopped"] and not f["removed"] for f in resolved)
    return (100.0 * success / len(resolved) if resolved else float("nan")), len(resolved)


def fate_summary(fates: list[dict]) -> dict:
    """``{"AV"|"HV": {...}}`` over the vehicles of that population (module docstring); a population with no ramp
    vehicle is left out."""
    out = {}
    for group in GROUPS:
        g = [f for f in fates if f["av"] == (group == "AV")]
        if not g:
            continue
        pct, resolved = success_pct(g)
        col = lambda key: np.array([f[key] for f in g], float)  # noqa: E731
        out[group] = dict(vehicles=len(g), resolved=resolved, success_pct=pct,
                          stopped_pct=100.0 * col("stopped").mean(), removed_pct=100.0 * col("removed").mean(),
                          open_pct=100.0 * col("open").mean(),
                          merge_x_median=float(np.nanmedian(col("merge_x"))) if col("merged").any() else float("nan"),
                          speed_at_mp_mean=float(np.nanmean(col("speed_at_mp")))
                          if np.isfinite(col("speed_at_mp")).any() else float("nan"))
    return out


def run_summary(fates: list[dict], step_length: float) -> dict:
    """One run: ramp success over its resolved ramp vehicles (both populations) and its first stopper."""
    pct, resolved = success_pct(fates)
    stoppers = [f for f in fates if f["stop_step"] >= 0]
    first = min(stoppers, key=lambda f: f["stop_step"]) if stoppers else None
    return dict(success_pct=pct, resolved=resolved,
                first_stop_s=first["stop_step"] * step_length if first else None,
                first_stopper=("AV" if first["av"] else "HV") if first else None)


def fast_records(cfg, policy, num_envs: int, num_steps: int, seed: int) -> list[dict]:
    """Per fast road, the record of ``FIELDS`` after each step of ``policy`` from an empty road."""
    import jax

    from zmerge_jax.env import MergeEnv
    from zmerge_jax.rollout import env_scan_body

    env, params = MergeEnv.from_config(cfg)
    body = env_scan_body(env, policy, params, lambda s, a, i, nxt: tuple(getattr(nxt.sim.vehicles, f) for f in FIELDS))

    def one(key):
        k_reset, k_run = jax.random.split(key)
        return jax.lax.scan(body, env.reset(k_reset, params), jax.random.split(k_run, num_steps))[1][1]

    out = [np.asarray(a) for a in jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(seed), num_envs))]
    return [dict(zip(FIELDS, (a[e] for a in out))) for e in range(num_envs)]


def sumo_record(checkpoint: str, overrides: tuple, duration: float, seed: int) -> dict:
    """One twin run's record of ``FIELDS`` after each step (``evaluate.run_seed``'s observer)."""
    from sumo_validate.evaluate import EvalSpec, run_seed

    rows = []
    run_seed(EvalSpec(checkpoint=checkpoint, overrides=tuple(overrides), duration=duration), seed,
             observer=lambda before, action, info: rows.append(
                 [np.asarray(getattr(info["sim_state"].vehicles, f)) for f in FIELDS]))
    return dict(zip(FIELDS, (np.stack(a) for a in zip(*rows))))


def markdown(result: dict) -> str:
    lines = ["| simulator | drivers | ramp vehicles | resolved | ramp success, % | stopped, % | removed, % | "
             "median merge x, m | speed at the merging point, m/s |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for sim in ("fast", "sumo"):
        for group, s in result[sim]["groups"].items():
            lines.append(f"| {sim} | {group} | {s['vehicles']} | {s['resolved']} | {s['success_pct']:.1f} | "
                         f"{s['stopped_pct']:.1f} | {s['removed_pct']:.1f} | {s['merge_x_median']:.1f} | "
                         f"{s['speed_at_mp_mean']:.2f} |")
    lines += ["", "| simulator | run | ramp success, % | first stop, s | first stopper |", "|---|---|---:|---:|---|"]
    for sim in ("fast", "sumo"):
        for run, r in result[sim]["runs"].items():
            first = "-" if r["first_stop_s"] is None else f"{r['first_stop_s']:.0f}"
            lines.append(f"| {sim} | {run} | {r['success_pct']:.1f} | {first} | {r['first_stopper'] or '-'} |")
        succ = [r["success_pct"] for r in result[sim]["runs"].values()]
        lines.append(f"| {sim} | mean +- s.e. over {len(succ)} | {np.mean(succ):.1f} +- "
                     f"{np.std(succ, ddof=1) / np.sqrt(len(succ)) if len(succ) > 1 else float('nan'):.1f} | | |")
    return "\n".join(lines) + "\n"


def study(checkpoint: str, seeds, duration: float, num_envs: int, fast_seed: int, overrides: tuple = ()) -> dict:
    """Both simulators' fates of one checkpoint: ``{"fast"|"sumo": {"groups": fate_summary, "runs": {run:
    run_summary}}}``."""
    from sumo_validate.evaluate import EvalSpec, resolve

    cfg, policy = resolve(EvalSpec(checkpoint=checkpoint, overrides=tuple(overrides)))
    dt, merge_start = cfg.sim.step_length, cfg.road.merge_start
    runs = dict(fast={f"road {e}": vehicle_fates(r, merge_start) for e, r in enumerate(
                    fast_records(cfg, policy, num_envs, int(round(duration / dt)), fast_seed))},
                sumo={f"seed {s}": vehicle_fates(sumo_record(checkpoint, overrides, duration, s), merge_start)
                      for s in seeds})
    return {sim: dict(groups=fate_summary([f for fs in per.values() for f in fs]),
                      runs={name: run_summary(fs, dt) for name, fs in per.items()}) for sim, per in runs.items()}


def main(argv=None) -> int:
    from sumo_validate.merge_grid import parse_seeds

    ap = argparse.ArgumentParser(prog="python -m sumo_validate.ramp_fates", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="a trainer's run folder or policy file (e.g. policies/zmerge)")
    ap.add_argument("--seeds", default="301-306", help="SUMO seeds, 'A-B' or 'a,b,c' (default %(default)s)")
    ap.add_argument("--duration", type=float, default=300.0, help="s per run from an empty road (default %(default)s)")
    ap.add_argument("--envs", type=int, default=16, help="fast roads (default %(default)s)")
    ap.add_argument("--fast-seed", type=int, default=7)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides for both simulators")
    ap.add_argument("--markdown", help="also write the tables here")
    ap.add_argument("--json", help="also write the statistics here")
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        ap.error(str(e))
    if args.envs < 1:
        ap.error(f"--envs {args.envs}: give at least 1 road")
    if args.duration <= 0:
        ap.error(f"--duration {args.duration}: give a positive number of seconds")
    result = study(args.checkpoint, seeds, args.duration, args.envs, args.fast_seed, tuple(args.set))
    text = markdown(result)
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
