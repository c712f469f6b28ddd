"""SUMO beside the fast simulator on the same scenario, in one run: vehicle-steps per second and ratios.

The scenario is the config's (default: the paper's demand), human-driven (PR 0), from an empty road for
``--duration`` simulated seconds, built by ``sumo_validate.network`` from the same config. A vehicle-step is
one vehicle on the road advanced by one step (SUMO: the ``running`` count of its summary output, or the
length of ``vehicle.getIDList()``; zmerge: active slots). Measured, each the best of ``--repeat``:

- ``sumo`` binary: the whole run as one process (``--summary-output`` for the vehicle count), wall time
  including loading the network;
- libsumo, bare: ``simulationStep()`` and ``getIDList()`` per step;
- libsumo, reading: plus lane, position and speed of every vehicle with one getter each (what the twin reads
  each step), and the same from one context subscription on the MP junction covering the network;
- zmerge_jax: ``zmerge_jax.rollout.rollout`` of ``--envs`` environments (compiled first, then timed);
- the closed-loop SUMO step with a reference policy (default rule, PR 0.6): ``sumo_validate.evaluate.run_seed``,
  its per-step wall times (policy, profiler, libsumo control, SUMO step, reading back, reward, observation),
  in a fresh process per run (as ``zmerge sumo-eval`` runs a seed), and the same run again timed with the
  process's CPU clock (``time.process_time``: what the step costs, less exposed to other load on the machine).
  ``--compare-with DIR`` times another checkout's closed loop (e.g. an older commit, ``git worktree add``)
  the same way, alternating with this one, in the same run.

    python benchmarks/sumo_throughput.py [--duration 300] [--envs 1 1024] [--repeat 2] [--json]
    python benchmarks/sumo_throughput.py --closed-loop-only --compare-with /tmp/zmerge-before --repeat 3
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _devices  # noqa: E402,F401  (--host-devices, before JAX starts)

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.rollout import rollout  # noqa: E402
from zmerge_jax.simulator import Simulator  # noqa: E402
from sumo_validate.network import build_scenario  # noqa: E402
from sumo_validate.settings import SumoSettings, import_sumo  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SEED = 1
CONTEXT_JUNCTION, CONTEXT_RANGE_M = "merge_point", 1e6  # a context subscription covering the whole network


def best_of(repeat, fn):
    """(best wall seconds, result of the best run)."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        wall = time.perf_counter() - t0
        if wall < best:
            best, out = wall, result
    return best, out


def sumo_binary(scenario, repeat):
    with tempfile.TemporaryDirectory() as tmp:
        summary = Path(tmp) / "summary.xml"
        cmd = scenario.sumo_args(SEED) + ["--summary-output", str(summary)]

        def run():
            subprocess.run(cmd, check=True, capture_output=True)
            steps = ET.parse(summary).getroot().findall("step")
            return len(steps), sum(int(s.get("running")) for s in steps)

        wall, (steps, vehicle_steps) = best_of(repeat, run)
    return dict(wall_s=wall, steps=steps, vehicle_steps=vehicle_steps)


def libsumo_loop(scenario, num_steps, repeat, read):
    """``read``: None, "getters" (the twin's reads) or "subscription" (one context subscription)."""
    ts, _ = import_sumo()
    lane_map = scenario.lane_map
    ts.start(scenario.sumo_args(SEED))  # warm-up: the first start in a process loads SUMO's data
    ts.close()
    c = ts.constants
    variables = (c.VAR_LANE_ID, c.VAR_LANEPOSITION, c.VAR_SPEED)

    def run():
        ts.start(scenario.sumo_args(SEED))
        if read == "subscription":
            ts.junction.subscribeContext(CONTEXT_JUNCTION, c.CMD_GET_VEHICLE_VARIABLE, CONTEXT_RANGE_M, variables)
        vehicle_steps = 0
        try:
            for _ in range(num_steps):
                ts.simulationStep()
                if read == "subscription":
                    values = list(ts.junction.getContextSubscriptionResults(CONTEXT_JUNCTION).values())
                    vehicle_steps += len(values)
                    [lane_map[v[variables[0]]] for v in values]
                    [v[variables[1]] for v in values]
                    [v[variables[2]] for v in values]
                    continue
                ids = ts.vehicle.getIDList()
                vehicle_steps += len(ids)
                if read == "getters":
                    for vid in ids:
                        lane_map[ts.vehicle.getLaneID(vid)]
                        ts.vehicle.getLanePosition(vid)
                        ts.vehicle.getSpeed(vid)
        finally:
            ts.close()
        return vehicle_steps

    wall, vehicle_steps = best_of(repeat, run)
    return dict(wall_s=wall, steps=num_steps, vehicle_steps=vehicle_steps)


def zmerge_rollout(cfg, num_envs, num_steps, repeat):
    sim, params = Simulator.from_config(cfg)
    key = jax.random.PRNGKey(SEED)
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(sim, key, params, num_envs, num_steps))  # compile + one run
    compile_and_first = time.perf_counter() - t0
    wall, (_, metrics) = best_of(repeat, lambda: jax.block_until_ready(rollout(sim, key, params, num_envs, num_steps)))
    return dict(wall_s=wall, steps=num_steps * num_envs, envs=num_envs, vehicle_steps=float(np.asarray(metrics["active"]).sum()),
                compile_and_first_run_s=compile_and_first)


CLOSED_LOOP_CHILD = r"""
import json, sys, time, types
root, a = sys.argv[1], json.loads(sys.argv[2])
sys.path.insert(0, root)
import sumo_validate.evaluate as ev
from sumo_validate.settings import SumoSettings
if a["clock"] == "cpu":  # run_seed's own timings, read from the process's CPU clock
    ev.time = types.SimpleNamespace(perf_counter=time.process_time)
spec = ev.EvalSpec(config=a["config"], overrides=tuple(a["overrides"]), policy=a["policy"], duration=a["duration"],
                   settings=SumoSettings(cache_dir=a["cache_dir"]))
r = ev.run_seed(spec, a["seed"], **({"core": 0} if hasattr(ev, "pin_to_core") else {}))  # as a sumo-eval worker
s, series = r["summary"], r["series"]
print(json.dumps(dict(loop_s=float(series["step_ms"][1:].sum()) / 1e3, steps=len(series["step_ms"]) - 1,
                      vehicle_steps=float(series["active"][1:].sum()), agent_steps=float(series["agent_steps"][1:].sum()),
                      **{k: s[k] for k in ("step_ms_p50", "step_ms_p90", "decision_ms_p50", "decision_ms_p90")})))
"""


def closed_loop_run(root, args, settings, clock):
    """``run_seed`` of the checkout at ``root`` in a fresh process; ``clock``: "wall" or "cpu"."""
    child = dict(config=str(Path(root) / "configs" / "default.yaml"), overrides=[f"traffic.penetration_rate={args.pr}"],
                 policy=args.policy, duration=args.duration, cache_dir=settings.cache_dir, seed=SEED, clock=clock)
    out = subprocess.run([sys.executable, "-c", CLOSED_LOOP_CHILD, str(root), json.dumps(child)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def closed_loop(roots, args, settings):
    """Each checkout's closed loop, ``--repeat`` times, the checkouts alternating; per checkout the run with the
    lowest wall p50 and, from the CPU-clock runs, the lowest CPU p50."""
    runs = {root: {"wall": [], "cpu": []} for root in roots}
    for _ in range(args.repeat):
        for root in roots:
            for clock in ("wall", "cpu"):
                runs[root][clock].append(closed_loop_run(root, args, settings, clock))
    rows = {}
    for root in roots:
        best = min(runs[root]["wall"], key=lambda r: r["step_ms_p50"])
        cpu = min(runs[root]["cpu"], key=lambda r: r["step_ms_p50"])
        rows[root] = dict(wall_s=best["loop_s"], steps=best["steps"], vehicle_steps=best["vehicle_steps"],
                          agent_steps=best["agent_steps"], policy=args.policy, penetration_rate=args.pr,
                          step_ms_p50=best["step_ms_p50"], step_ms_p90=best["step_ms_p90"],
                          decision_ms_p50=best["decision_ms_p50"], decision_ms_p90=best["decision_ms_p90"],
                          cpu_step_ms_p50=cpu["step_ms_p50"], cpu_step_ms_p90=cpu["step_ms_p90"],
                          cpu_decision_ms_p50=cpu["decision_ms_p50"],
                          all_wall_p50=[r["step_ms_p50"] for r in runs[root]["wall"]],
                          all_cpu_p50=[r["step_ms_p50"] for r in runs[root]["cpu"]])
    return rows


def rates(row):
    row["steps_per_s"] = row["steps"] / row["wall_s"]
    row["vehicle_steps_per_s"] = row["vehicle_steps"] / row["wall_s"]
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs" / "default.yaml"))
    parser.add_argument("--duration", type=float, default=300.0, help="simulated seconds (default: %(default)s)")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 1024], help="zmerge environment counts")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--policy", default="rule", help="policy of the closed-loop step")
    parser.add_argument("--pr", type=float, default=0.6, help="penetration rate of the closed-loop step")
    parser.add_argument("--host-devices", type=int, default=1, help="XLA CPU devices (read before JAX starts)")
    parser.add_argument("--closed-loop-only", action="store_true", help="only the closed-loop rows")
    parser.add_argument("--compare-with", default=None, metavar="DIR",
                        help="another checkout whose closed loop is timed too (alternating with this one)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    cfg = load_config(args.config, ["traffic.penetration_rate=0.0"])
    settings = SumoSettings(cache_dir=tempfile.mkdtemp(prefix="zmerge_bench_sumo_"))
    scenario = build_scenario(cfg, settings, args.duration)
    num_steps = int(round(args.duration / cfg.sim.step_length))
    rows = {"sumo binary": rates(sumo_binary(scenario, args.repeat))}
    if not args.closed_loop_only:
        rows["libsumo, bare"] = rates(libsumo_loop(scenario, num_steps, args.repeat, read=None))
        rows["libsumo, reading lane/pos/speed"] = rates(libsumo_loop(scenario, num_steps, args.repeat, read="getters"))
        rows["libsumo, the same by subscription"] = rates(libsumo_loop(scenario, num_steps, args.repeat,
                                                                       read="subscription"))
        for n in args.envs:
            rows[f"zmerge_jax, {n} envs"] = rates(zmerge_rollout(cfg, n, num_steps, args.repeat))
    roots = [ROOT] + ([Path(args.compare_with).resolve()] if args.compare_with else [])
    loops = closed_loop(roots, args, settings)
    names = {ROOT: f"SUMO closed loop, {args.policy} policy, PR {args.pr}"}
    if args.compare_with:
        names[roots[1]] = f"SUMO closed loop ({roots[1].name}), {args.policy} policy, PR {args.pr}"
    for root in roots:
        rows[names[root]] = rates(loops[root])
    reference = rows["sumo binary"]["vehicle_steps_per_s"]
    for row in rows.values():
        row["ratio_to_sumo_binary"] = row["vehicle_steps_per_s"] / reference
    meta = dict(date=time.strftime("%Y-%m-%d"), machine=f"{platform.machine()}, {os.cpu_count()} cores",
                python=platform.python_version(), jax=jax.__version__, duration_s=args.duration,
                sumo=import_sumo()[0].getVersion()[1], load_average=os.getloadavg())
    if args.json:
        print(json.dumps(dict(meta=meta, rows=rows), indent=2, default=float))
        return 0
    print(f"{meta}")
    print(f"{'run':<44} {'steps/s':>10} {'vehicle-steps/s':>16} {'ratio to sumo':>14}")
    for name, row in rows.items():
        print(f"{name:<44} {row['steps_per_s']:>10,.0f} {row['vehicle_steps_per_s']:>16,.0f} "
              f"{row['ratio_to_sumo_binary']:>14.2f}")
    for root in roots:
        cl = rows[names[root]]
        print(f"{names[root]}: step p50 {cl['step_ms_p50']:.2f} ms, p90 {cl['step_ms_p90']:.2f} ms (CPU clock: p50 "
              f"{cl['cpu_step_ms_p50']:.2f} ms, p90 {cl['cpu_step_ms_p90']:.2f} ms); decision p50 "
              f"{cl['decision_ms_p50']:.3f} ms, p90 {cl['decision_ms_p90']:.3f} ms; wall p50 of each run "
              f"{cl['all_wall_p50']}, CPU p50 of each run {cl['all_cpu_p50']}")
    if args.compare_with:
        new, old = rows[names[ROOT]], rows[names[roots[1]]]
        print(f"this checkout / {roots[1].name}: step p50 {new['step_ms_p50'] / old['step_ms_p50']:.2f} (wall), "
              f"{new['cpu_step_ms_p50'] / old['cpu_step_ms_p50']:.2f} (CPU clock)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
