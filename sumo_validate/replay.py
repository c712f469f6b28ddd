"""Fast roads replayed in SUMO: the same arrivals, SUMO's dynamics (docs/sim2sim.md 6.11).

    python -m sumo_validate.replay roads [--mainline 1.25 --ramp 1] [--envs 32] [--fast-seed 11] [--roads 0,4] \\
        [--duration 300] [--json F]
    python -m sumo_validate.replay onestep --road 15 [--mainline 1.25 --ramp 1] [--every 10] [--top 4]
    python -m sumo_validate.replay speedgain --road 15 [--mainline 1.25 --ramp 1]

Where ``merge_events`` compares SUMO's own runs with the fast model's in distribution, this takes the fast model's
roads (``merge_events.fast_runs``: the roads of ``merge_grid.fast_grid``, recorded) and plays each again in SUMO
from an empty road with *the same arrivals*: every vehicle enters SUMO at the step, lane, x and speed at which the
fast model inserted it (added at speed 0 and given its speed with ``setPreviousSpeed``, so that SUMO's insertion
checks do not delay it; one SUMO cannot place at once is added as soon as it can). What differs then is the
dynamics alone, not the arrival process.

``roads``: per road, both simulators' queues, seconds *stuck* (``merge_events.queue_record``) and mean speed.
``onestep``: one-step parity in real traffic states: every ``--every`` steps of the SUMO replay, SUMO's state
(x, v, lane, acceleration) is put into the fast model, with LC2013's look-ahead speed rebuilt from the vehicle's
SUMO speeds; the fast model's lane changer computes its speed advice on that state (as SUMO's does after its
movement) and one fast step then gives every vehicle's next speed, compared with SUMO's, by zone, with the
largest differences and SUMO's lane-change state (``getLaneChangeStatePretty``) of those vehicles. The
speed-gain and keep-right sums start from zero (they decide lane changes, not speeds).
``speedgain``: the fast lane changer on every step of SUMO's replay, its sums carried along SUMO's trajectory:
the lane changes both make on the same states, and LC2013's speed-gain sum at its threshold in both
(``speed_gain_trace``).
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config, replace

from sumo_validate import merge_events as me
from sumo_validate import merge_grid as mg
from sumo_validate.settings import SumoSettings

ONE_STEP_TOLERANCE = 0.02   # m/s, a next speed this far from SUMO's is listed as a difference (onestep)


def arrivals(traj) -> dict:
    """{step: [(vehicle id, x, v, lane), ...]}: each vehicle of a recorded run at its first record."""
    x, v, lane, active = (np.asarray(getattr(traj, k)) for k in ("x", "v", "lane", "active"))
    out = {}
    for slot, t0, _ in me.vehicle_spans(active.astype(bool), x):
        out.setdefault(t0, []).append((f"v{slot}_{t0}", float(x[t0, slot]), float(v[t0, slot]), int(lane[t0, slot])))
    return out


def quiet(cfg: Config) -> Config:
    """``cfg`` without demand (arrivals come from the record) and without AVs."""
    return replace(cfg, traffic={"mainline_flow": 0.0, "ramp_flow": 0.0, "penetration_rate": 0.0})


def sumo_replay(cfg: Config, traj, steps: int | None = None, probe=None, settings: SumoSettings | None = None):
    """The run ``traj`` (a fast ``Trajectory``) played in SUMO with its arrivals; returns ``(Trajectory, ids, late)``:
    SUMO's record (columns in ``ids`` order), and the vehicle-steps by which arrivals were delayed.

    ``probe(ts, t, present, where)``, if given, is called after every step (``where(vid)``: ``(zmerge lane, x)``)."""
    from zmerge_jax.rollout import Trajectory

    from sumo_validate.network import HV_TYPE, MAIN, RAMP, build_scenario
    from sumo_validate.settings import import_sumo

    ts, _ = import_sumo()
    r = cfg.road
    steps = len(np.asarray(traj.x)) if steps is None else steps
    by_step = arrivals(traj)
    ids = [a[0] for k in sorted(by_step) if k < steps for a in by_step[k]]
    col = {vid: i for i, vid in enumerate(ids)}
    x = np.zeros((steps, len(ids)), np.float32)
    v, lane, active = np.zeros_like(x), np.zeros(x.shape, np.int32), np.zeros(x.shape, bool)
    scenario = build_scenario(quiet(cfg), settings or SumoSettings(), duration=steps * cfg.sim.step_length + 2.0)

    def where(vid):
        zl, off = scenario.lane_map[ts.vehicle.getLaneID(vid)]
        return zl, off + ts.vehicle.getLanePosition(vid)

    ts.start(scenario.sumo_args(seed=0))
    late, pending = 0, []
    try:
        for t in range(steps):
            # a vehicle first recorded after step t enters during step t
            for vid, xa, va, la in by_step.get(t, []):
                route, pos, sumo_lane = (f"r_{RAMP}", xa - r.ramp_start, 0) if la == 0 else (f"r_{MAIN}", xa, la - 1)
                ts.vehicle.add(vid, route, typeID=HV_TYPE, departLane=str(sumo_lane), departPos=f"{max(pos, 0.0):.6f}",
                               departSpeed="0")
                pending.append((vid, va))
            ts.simulationStep()
            present = ts.vehicle.getIDList()
            inserted = set(present)
            for vid, va in pending:
                if vid in inserted:
                    ts.vehicle.setPreviousSpeed(vid, va)
            pending = [p for p in pending if p[0] not in inserted]
            late += len(pending)
            for vid in present:
                j = col[vid]
                lane[t, j], x[t, j] = where(vid)
                v[t, j], active[t, j] = ts.vehicle.getSpeed(vid), True
            if probe is not None:
                probe(ts, t, present, where)
    finally:
        ts.close()
    return Trajectory(x, v, lane, active), ids, late


def road_rows(cfg: Config, runs: list, roads, steps: int | None = None) -> list:
    """Per road of ``runs``: the fast record's and the SUMO replay's queues, stuck seconds and mean speed."""
    geo = me.Geometry.from_config(cfg)
    rows = []
    for rd in roads:
        fast = runs[rd] if steps is None else type(runs[rd])(*(np.asarray(a)[:steps] for a in runs[rd]))
        sumo, _, late = sumo_replay(cfg, fast)
        row = {"road": rd, "late_vehicle_steps": late}
        for side, traj in (("fast", fast), ("sumo", sumo)):
            rec = me.run_record(traj, geo)
            row[side] = {"stuck_s": rec["queues"]["stuck_s"], "queue_accel": rec["queues"]["accel"],
                             "queue_ramp": rec["queues"]["ramp"], "mean_speed": rec["mean_speed"]}
        rows.append(row)
        print(f"road {rd:2d}: fast stuck {row['fast']['stuck_s']:6.1f} s, queues {row['fast']['queue_accel']:.2f} / "
              f"{row['fast']['queue_ramp']:.2f}, speed {row['fast']['mean_speed']:.2f} | SUMO replay stuck "
              f"{row['sumo']['stuck_s']:6.1f} s, queues {row['sumo']['queue_accel']:.2f} / {row['sumo']['queue_ramp']:.2f}, "
              f"speed {row['sumo']['mean_speed']:.2f} (arrivals delayed {late} vehicle-steps)", flush=True)
    return rows


def summary(rows: list) -> dict:
    def mean(side, k):
        return float(np.mean([r[side][k] for r in rows]))
    return {side: {"roads_stuck": int(sum(r[side]["stuck_s"] > 0 for r in rows)), "stuck_s": mean(side, "stuck_s"),
                       "queue_accel": mean(side, "queue_accel"), "queue_ramp": mean(side, "queue_ramp"),
                       "mean_speed": mean(side, "mean_speed")} for side in ("fast", "sumo")}


# --------------------------------------------------------------------------------------------------
def lookahead_history(cfg: Config, traj) -> np.ndarray:
    """(T, K) LC2013's look-ahead speed of every column of ``traj`` after each step (``strategic.update_lookahead``:
    0 on the on-ramp, reset to 0 by a lane change, as ``lane_change.lane_changes`` keeps it), rebuilt from its
    recorded speeds."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.dynamics.strategic import on_ramp, update_lookahead

    v, lane, x, active = (np.asarray(getattr(traj, k)) for k in ("v", "lane", "x", "active"))
    dt = cfg.sim.step_length

    def step(la, rec):
        v_t, changed, active_t, ramp_t = rec
        la = update_lookahead(jnp.where(active_t & ~changed, la, 0.0), v_t, dt, ramp_t)
        return la, jnp.where(active_t, la, 0.0)

    changed = np.zeros(lane.shape, bool)
    changed[1:] = active[:-1] & (lane[1:] != lane[:-1])
    _, out = jax.lax.scan(step, jnp.zeros(v.shape[1], jnp.float32),
                          (jnp.asarray(v, jnp.float32), jnp.asarray(changed), jnp.asarray(active, bool),
                           jnp.asarray(on_ramp(cfg.road, lane, x))))
    return np.asarray(out)


def zone(cfg: Config, lane: int, x: float) -> str:
    r = cfg.road
    if lane == 0:
        return "ramp" if x < r.merge_start else "acceleration lane"
    part = "before MP" if x < r.merge_start else ("merging zone" if x < r.accel_lane_end else "after")
    return f"lane {lane} {part}"


def advised(sim, params, state, control):
    """``state`` (a post-movement state, e.g. SUMO's put into the fast model) with LC2013's advice for the next step
    computed on it, as SUMO's lane changer does after its movement: what a fast step from it then applies."""
    from zmerge_jax.dynamics.lane_change import lane_changes
    from zmerge_jax.dynamics.neighbours import sort_keys

    veh = state.vehicles
    lc = lane_changes(params, sim.layout, veh, sort_keys(sim.layout, veh.active, veh.lane, veh.x), control,
                      sim.driver_model, sim.accel_slots, sim.no_pass_right)
    return state.replace(vehicles=veh.replace(lc_advice=lc.lc_advice, lookahead_speed=lc.lookahead_speed,
                                              merge_blocked=lc.merge_blocked, coop_blocked=lc.coop_blocked))


def onestep(cfg: Config, traj, every: int = 10, steps: int | None = None, top: int = 4, sim=None, params=None) -> dict:
    """One-step parity from SUMO's states along the replay of ``traj`` (module docstring): by zone, the median and
    p90 of |fast - SUMO| next speed, how many differ by more than ``ONE_STEP_TOLERANCE`` (and in how many the fast
    model is the faster), and the ``top`` largest with SUMO's lane-change state."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.simulator import Simulator
    from zmerge_jax.types import VehicleControl

    snaps = {}

    def probe(ts, t, present, where):
        if t % every in (0, 1):
            snaps[t] = {vid: (*where(vid), ts.vehicle.getSpeed(vid), ts.vehicle.getAcceleration(vid), vid,
                              ts.vehicle.getLaneChangeStatePretty(vid, 1)[1] + ts.vehicle.getLaneChangeStatePretty(vid, -1)[1])
                        for vid in present}

    sumo, ids, _ = sumo_replay(cfg, traj, steps, probe)
    col = {vid: i for i, vid in enumerate(ids)}
    first_lane = {a[0]: a[3] for k, arr in arrivals(traj).items() for a in arr}
    la_hist = lookahead_history(cfg, sumo)
    if sim is None:
        sim, params = Simulator.from_config(quiet(cfg))
    n = sim.num_slots

    def state(snap, vids, t_la):
        s = sim.state_from_arrays(params, [snap[u][1] for u in vids], [snap[u][2] for u in vids],
                                  [snap[u][0] for u in vids], from_ramp=[first_lane[u] == 0 for u in vids],
                                  accel=[snap[u][3] for u in vids])
        la = jnp.asarray([la_hist[t_la, col[u]] for u in vids], jnp.float32)
        return s.replace(vehicles=s.vehicles.replace(lookahead_speed=s.vehicles.lookahead_speed.at[:len(vids)].set(la)))

    now, cases = [], []
    for t in sorted(snaps):
        if t % every or t + 1 not in snaps:
            continue
        a, b = snaps[t], snaps[t + 1]
        vids = [u for u in a if u in b and a[u][0] == b[u][0]]
        if not vids or len(vids) > n:
            continue
        now.append(state(a, vids, t - 1))
        cases.append((t, vids, a, b))
    if not cases:
        return {}
    ctrl = VehicleControl.none(n)

    step = jax.jit(jax.vmap(lambda s: sim.step(jax.random.PRNGKey(0), advised(sim, params, s, ctrl), params, ctrl)[0]))
    st = jax.tree_util.tree_map(lambda *z: jnp.stack(z), *now)
    v_fast = np.asarray(step(st).vehicles.v)
    by_zone = collections.defaultdict(list)
    for i, (t, vids, a, b) in enumerate(cases):
        for j, u in enumerate(vids):
            by_zone[zone(cfg, a[u][0], a[u][1])].append({
                "t": (t + 1) * cfg.sim.step_length, "vehicle": u, "x": a[u][1], "v": a[u][2], "sumo_next": b[u][2],
                "fast_next": float(v_fast[i, j]), "diff": float(v_fast[i, j]) - b[u][2], "sumo_state": list(a[u][5])})
    out = {}
    for name, rows in sorted(by_zone.items()):
        d = np.abs([r["diff"] for r in rows])
        big = sorted((r for r in rows if abs(r["diff"]) > ONE_STEP_TOLERANCE), key=lambda r: -abs(r["diff"]))
        out[name] = {"n": len(rows), "p50": float(np.median(d)), "p90": float(np.percentile(d, 90)), "max": float(d.max()),
                         "differ": len(big), "fast_faster": sum(r["diff"] > 0 for r in big), "largest": big[:top]}
    return out


def speed_gain_trace(cfg: Config, traj, steps: int | None = None, sim=None, params=None) -> dict:
    """The fast lane changer on SUMO's own states, every step of the replay of ``traj`` (docs/sim2sim.md 6.13).

    SUMO records each step's state and, for mainline vehicles, LC2013's speed-gain sum over its threshold
    (``getParameter("laneChangeModel.speedGainLP")``: SUMO 1.28 keeps the sums as fixed-point integers and prints
    their integer quotient, so ``>= 1`` reads "at the threshold"). The fast ``lane_changes`` then runs on every
    post-movement, pre-change SUMO state (x, v and acceleration of step t, the lane of step t - 1: SUMO changes lanes
    after its movement and inserts after that) with its own speed-gain and keep-right sums carried along SUMO's
    trajectory (reset where SUMO changed lanes or inserted). Returns, by zone: the lane changes SUMO made, those
    the fast model makes on the same states, both; and on lane 1 the vehicle-steps where the fast sum is at its
    threshold, SUMO's is, and where they agree."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.dynamics.lane_change import lane_changes, speed_gain_threshold
    from zmerge_jax.dynamics.neighbours import sort_keys
    from zmerge_jax.simulator import Simulator
    from zmerge_jax.types import VehicleControl

    rec = []

    def probe(ts, t, present, where):
        row = {}
        for vid in present:
            zl, x = where(vid)
            lp = int(ts.vehicle.getParameter(vid, "laneChangeModel.speedGainLP")) if zl >= 1 else 0
            row[vid] = (zl, x, ts.vehicle.getSpeed(vid), ts.vehicle.getAcceleration(vid), lp)
        rec.append(row)

    sumo_replay(cfg, traj, steps, probe)
    first_lane = {a[0]: a[3] for arr in arrivals(traj).values() for a in arr}
    if sim is None:
        sim, params = Simulator.from_config(quiet(cfg))
    n, big_t = sim.num_slots, len(rec)
    x, v, acc = (np.zeros((big_t, n), np.float32) for _ in range(3))
    lane, lane_pre, lp = (np.zeros((big_t, n), np.int32) for _ in range(3))
    run, ramp, new = (np.zeros((big_t, n), bool) for _ in range(3))
    slot_of, free, prev = {}, list(range(n))[::-1], {}
    for t, row in enumerate(rec):
        for vid in [u for u in slot_of if u not in row]:
            free.append(slot_of.pop(vid))
        for vid, (zl, xv, vv, av, lpv) in row.items():
            if vid not in slot_of:
                if not free:
                    raise ValueError(f"step {t}: SUMO holds more than the {n} slots of the fast simulator")
                slot_of[vid] = free.pop()
            j = slot_of[vid]
            x[t, j], v[t, j], acc[t, j], lane[t, j], lp[t, j] = xv, vv, av, zl, lpv
            ramp[t, j], new[t, j], run[t, j] = first_lane[vid] == 0, vid not in prev, vid in prev
            lane_pre[t, j] = prev[vid][0] if vid in prev else zl
        prev = row
    ctrl = VehicleControl.none(n)
    hold = ctrl.replace(lane_change_mask=jnp.ones((n,), bool))  # no change of its own: the sums as they stand
    base = sim.reset(jax.random.PRNGKey(0), params).vehicles
    layout = sim.layout

    def one(carry, inp):
        sgl, sgr, kr, la = carry
        xt, vt, at, lane_t, run_t, ramp_t, lane_after, new_t = inp
        veh = base.replace(active=run_t, x=xt, v=vt, accel=at, lane=lane_t, from_ramp=ramp_t,
                           vehicle_id=jnp.where(run_t, jnp.arange(n), -1), speed_gain_left=sgl, speed_gain_right=sgr,
                           keep_right=kr, lookahead_speed=la)
        keys = sort_keys(layout, veh.active, veh.lane, veh.x)
        lc = lane_changes(params, layout, veh, keys, ctrl, sim.driver_model, sim.accel_slots, sim.no_pass_right)
        held = lane_changes(params, layout, veh, keys, hold, sim.driver_model, sim.accel_slots, sim.no_pass_right)
        reset = (run_t & (lane_after != lane_t)) | new_t | ~run_t
        z = jnp.zeros_like(sgl)
        carry = tuple(jnp.where(reset, z, a) for a in (held.speed_gain_left, held.speed_gain_right, held.keep_right,
                                                       held.lookahead_speed))
        return carry, (lc.direction, held.speed_gain_left)

    z = jnp.zeros((n,), jnp.float32)
    _, (fast_dir, fast_sum) = jax.lax.scan(one, (z, z, z, z), tuple(jnp.asarray(a) for a in (
        x, v, acc, lane_pre, run, ramp, lane, new)))
    fast_dir, fast_sum = np.asarray(fast_dir), np.asarray(fast_sum)
    sumo_dir = np.where(run, lane - lane_pre, 0)
    changes = collections.defaultdict(lambda: {"sumo": 0, "fast": 0, "both": 0})
    for t, j in zip(*np.nonzero(run & ((sumo_dir != 0) | (fast_dir != 0)))):
        key = f"{zone(cfg, int(lane_pre[t, j]), float(x[t, j]))} {'left' if (sumo_dir[t, j] or fast_dir[t, j]) > 0 else 'right'}"
        changes[key]["sumo"] += int(sumo_dir[t, j] != 0)
        changes[key]["fast"] += int(fast_dir[t, j] != 0)
        changes[key]["both"] += int(sumo_dir[t, j] != 0 and sumo_dir[t, j] == fast_dir[t, j])
    at_fast = fast_sum >= float(speed_gain_threshold(params.driver))
    sums = {}
    for t, j in zip(*np.nonzero(run & (lane_pre == 1) & (lane == 1))):
        z_ = sums.setdefault(zone(cfg, 1, float(x[t, j])), {"n": 0, "sumo": 0, "fast": 0, "agree": 0})
        z_["n"] += 1
        z_["sumo"] += int(lp[t, j] >= 1)
        z_["fast"] += int(at_fast[t, j])
        z_["agree"] += int((lp[t, j] >= 1) == at_fast[t, j])
    return {"changes": dict(sorted(changes.items())), "sums": dict(sorted(sums.items())), "steps": big_t}


def speed_gain_text(result: dict) -> str:
    lines = [f"lane changes on SUMO's states ({result['steps']} steps): SUMO / fast / both"]
    for name, c in result["changes"].items():
        lines.append(f"  {name:30s} {c['sumo']:5d} / {c['fast']:5d} / {c['both']:5d}")
    lines.append("lane 1, speed-gain sum at its threshold (vehicle-steps): SUMO / fast / agree of n")
    for name, c in result["sums"].items():
        lines.append(f"  {name:30s} {c['sumo']:6d} / {c['fast']:6d} / {c['agree']:6d} of {c['n']:6d} "
                     f"({100.0 * c['agree'] / max(c['n'], 1):.1f} %)")
    return "\n".join(lines)


def onestep_text(result: dict) -> str:
    lines = []
    for name, z in result.items():
        lines.append(f"{name:24s} n {z['n']:5d}: |fast - SUMO| next speed p50 {z['p50']:.4f}, p90 {z['p90']:.4f}, "
                     f"max {z['max']:.3f} m/s; > {ONE_STEP_TOLERANCE} m/s: {z['differ']} (fast faster in {z['fast_faster']})")
        for r in z["largest"]:
            lines.append(f"    t={r['t']:.1f} s {r['vehicle']} x {r['x']:.1f} v {r['v']:.2f} -> SUMO {r['sumo_next']:.3f}, "
                         f"fast {r['fast_next']:.3f}; SUMO: {', '.join(r['sumo_state']) or '-'}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sumo_validate.replay", description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=("roads", "onestep", "speedgain"))
    ap.add_argument("--config", default=str(mg.DEFAULT_CONFIG))
    ap.add_argument("--mainline", type=float, default=1.25, help="mainline demand factor of the cell")
    ap.add_argument("--ramp", type=float, default=1.0, help="ramp demand factor of the cell")
    ap.add_argument("--envs", type=int, default=32, help="fast roads recorded (default %(default)s)")
    ap.add_argument("--fast-seed", type=int, default=11)
    ap.add_argument("--roads", default=None, help="roads to replay, 'a,b,c' (roads: default all)")
    ap.add_argument("--road", type=int, default=15, help="the road of onestep (default %(default)s)")
    ap.add_argument("--duration", type=float, default=None, help="s replayed (default the whole record, 300)")
    ap.add_argument("--every", type=int, default=10, help="onestep: steps between compared states")
    ap.add_argument("--top", type=int, default=4)
    ap.add_argument("--json", help="also write the result here")
    args = ap.parse_args(argv)
    if args.envs < 1:
        ap.error(f"--envs {args.envs}: give at least 1 road")
    if args.every < 2:
        ap.error(f"--every {args.every}: give at least 2 steps")
    cfg = load_config(args.config)
    steps = None if args.duration is None else round(args.duration / cfg.sim.step_length)
    if steps is not None and not 0 < steps <= round(mg.DURATION / cfg.sim.step_length):
        ap.error(f"--duration {args.duration}: allowed (0, {mg.DURATION:g}] s")
    roads = list(range(args.envs)) if args.roads is None else [int(a) for a in args.roads.split(",")]
    bad = [rd for rd in roads + ([args.road] if args.mode == "onestep" else []) if not 0 <= rd < args.envs]
    if bad:
        ap.error(f"road(s) {bad}: allowed 0 to {args.envs - 1} (--envs {args.envs})")
    cell = (args.mainline, args.ramp)
    runs = me.fast_runs(cfg, args.envs, args.fast_seed, [cell])[mg.cell_name(cell)]
    if args.mode == "roads":
        rows = road_rows(cfg, runs, roads, steps)
        s = summary(rows)
        print(f"cell {mg.cell_name(cell)}, {len(rows)} roads (fast PRNG seed {args.fast_seed}): roads ever stuck fast "
              f"{s['fast']['roads_stuck']}, SUMO replay {s['sumo']['roads_stuck']}; stuck s per road {s['fast']['stuck_s']:.1f}"
              f" / {s['sumo']['stuck_s']:.1f}; queues {s['fast']['queue_accel']:.2f} / {s['sumo']['queue_accel']:.2f} "
              f"(acceleration lane), {s['fast']['queue_ramp']:.2f} / {s['sumo']['queue_ramp']:.2f} (ramp); mean speed "
              f"{s['fast']['mean_speed']:.2f} / {s['sumo']['mean_speed']:.2f} m/s")
        result = {"rows": rows, "summary": s}
    elif args.mode == "speedgain":
        result = speed_gain_trace(cfg, runs[args.road], steps)
        print(speed_gain_text(result))
    else:
        result = onestep(cfg, runs[args.road], args.every, steps, args.top)
        print(onestep_text(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
