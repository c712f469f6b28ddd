"""Where a compiled stage spends its time, by source line: every XLA:CPU thunk (a fusion, a gather, a sort) of
one jitted, vmapped stage timed by ``jax.profiler`` and charged to the line of the stage's top function that
its root operation comes from (the compiled HLO's stack frames), with the function called on that line.

    python benchmarks/thunk_profile.py [--stage step|lane_changes] [--envs 1024] [--slots N] [--calls 10] [--top 25]

On warmed-up default-demand roads (HV, PR 0); ``--slots N`` times the stage on a compacted view of the roads'
first N slots (``batching.view_of``, as ``step_versions.py`` does; a batch steps its emptier roads so). The thunk
times are per call, summed over XLA's two worker threads, so they add up to more than the wall time of a call;
compare shares, and compare versions with ``step_versions.py`` (one process, interleaved). A fusion holds many operations: it is charged to its root
(the value it computes), so a line's figure is what XLA computes for that value, inputs it fuses included.
This is how the session-17 entry of BENCHMARKS.md found the argmax, the binary searches and the float power.
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sim_throughput import require_positive, warmed_roads  # noqa: E402

from zmerge_jax import compaction  # noqa: E402
from zmerge_jax.batching import view_of  # noqa: E402
from zmerge_jax.dynamics import lane_change  # noqa: E402
from zmerge_jax.types import VehicleControl  # noqa: E402

TOP_FUNCTION = {"step": "Simulator.step", "lane_changes": "lane_changes"}
RUNTIME_EVENTS = ("::", "Pjit", "$", "Handle", "Wait", "Allocate", "Parse")  # not thunks


def stack_frames(hlo: str):
    """{instruction: [(file, function, line), ...] outermost first} for the entry computation's instructions,
    from the FileNames / FunctionNames / FileLocations / StackFrames tables of the compiled HLO text."""
    if "\nStackFrames\n" not in hlo:
        sys.exit(f"thunk_profile.py: the compiled HLO text of jax {jax.__version__} has no stack frame tables "
                 "(written for jaxlib 0.10's layout)")

    def table(name, nxt):
        return hlo.split(name, 1)[1].split(nxt, 1)[0]
    files = dict(re.findall(r'^(\d+) "(.*)"$', table("FileNames", "FunctionNames"), re.M))
    funcs = dict(re.findall(r'^(\d+) "(.*)"$', table("FunctionNames", "FileLocations"), re.M))
    locs = {m[0]: (Path(files[m[1]]).name, funcs[m[2]], int(m[3])) for m in re.findall(
        r"^(\d+) \{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)", hlo, re.M)}
    frames = {m[0]: (m[1], m[2]) for m in re.findall(r"^(\d+) \{file_location_id=(\d+)(?: parent_frame_id=(\d+))?",
                                                     hlo, re.M)}

    def chain(fid):
        out = []
        while fid:  # the text prints a parent as its id + 1; 1 (or none) is the root
            loc, parent = frames[fid]
            out.append(locs[loc])
            fid = str(int(parent) - 1) if parent and int(parent) > 1 else None
        return out[::-1]

    entry = hlo.split("\nENTRY ", 1)[1]
    return {m[0]: chain(m[1]) for m in re.findall(r"^\s*%?([\w.\-]+) = .*?stack_frame_id=(\d+)", entry, re.M)}


def thunk_times(trace_dir: str, calls: int) -> dict:
    """{thunk name: microseconds per call} from the perfetto trace ``jax.profiler`` wrote."""
    path = glob.glob(f"{trace_dir}/**/*.json.gz", recursive=True)[-1]
    total = collections.Counter()
    for e in json.load(gzip.open(path))["traceEvents"]:
        if e.get("ph") == "X" and "dur" in e and not e["name"].startswith("end:"):
            total[e["name"]] += e["dur"] / calls
    return total


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs" / "default.yaml"))
    parser.add_argument("--stage", choices=sorted(TOP_FUNCTION), default="step")
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--warmup", type=int, default=300, help="steps to fill the roads first")
    parser.add_argument("--slots", type=int, default=0, help="time on a view of this many slots (0: all slots)")
    parser.add_argument("--calls", type=int, default=10, help="calls traced")
    parser.add_argument("--top", type=int, default=25, help="lines and thunks listed")
    args = parser.parse_args(argv)
    require_positive(parser, args, "envs", "warmup", "calls", "top")
    sim, params, states = warmed_roads(args.config, args.envs, args.warmup)
    if args.slots:
        if not 0 < args.slots <= sim.num_slots:
            parser.error(f"--slots must be in 1..{sim.num_slots} (traffic.max_vehicles), got {args.slots}")
        sim = view_of(sim, args.slots)
        states = jax.vmap(lambda s: compaction.state_view(s, args.slots))(states)
    keys = jax.random.split(jax.random.PRNGKey(3), args.envs)
    control = VehicleControl.none(sim.num_slots)
    if args.stage == "step":
        fn = jax.jit(jax.vmap(lambda k, s: sim.step(k, s, params)))
    else:
        fn = jax.jit(jax.vmap(lambda k, s: lane_change.lane_changes(
            params, sim.layout, s.vehicles, s.sorted_keys, control, sim.driver_model, sim.accel_slots,
            sim.no_pass_right)))
    for _ in range(3):
        jax.block_until_ready(fn(keys, states))
    frames = stack_frames(fn.lower(keys, states).compile().as_text())
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            for _ in range(args.calls):
                jax.block_until_ready(fn(keys, states))
        times = thunk_times(trace_dir, args.calls)

    top_fn = TOP_FUNCTION[args.stage]
    wall = times.get("ThunkExecutor::Execute (wait for completion)", 0.0)
    thunks = {k: v for k, v in times.items() if not any(s in k for s in RUNTIME_EVENTS)}
    by_line, rows = collections.Counter(), []
    for name, us in thunks.items():
        chain = frames.get(name, [])
        at = [i for i, f in enumerate(chain) if f[1] == top_fn]
        if at:
            i = at[-1]
            callee = chain[i + 1][1] if i + 1 < len(chain) else "(own)"
            line = f"{chain[i][0]}:{chain[i][2]} {callee}"
        else:
            line = "(not from a line of " + top_fn + ")"
        by_line[line] += us
        rows.append((us, name, " / ".join(f"{f[1]}:{f[2]}" for f in chain[-3:])))
    total = sum(thunks.values())
    print(f"{args.stage}, {args.envs} envs x {sim.num_slots} slots: {wall:.0f} us per call "
          f"({wall / args.envs:.2f} us per env-step), thunks {total:.0f} us per call over {len(thunks)} thunks (both threads)")
    print(f"\nby line of {top_fn} (function called there):")
    for line, us in by_line.most_common(args.top):
        print(f"  {us:8.1f} us {100 * us / total:5.1f} %  {line}")
    print("\nlargest thunks (innermost frames of the root operation):")
    for us, name, where in sorted(rows, reverse=True)[:args.top]:
        print(f"  {us:8.1f} us  {name:28s} {where}")


if __name__ == "__main__":
    main()
