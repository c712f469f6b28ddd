"""Merge scenes: one ramp vehicle and a scripted lane-1 stream, the same in zmerge_jax and in SUMO.

    python -m sumo_validate.parity scenes [--json] [--only NAME ...] [--sweep | --queue] [--markdown F [--before JSON]]

Each scene is deterministic (no random arrivals, every vehicle placed by hand) and plays on the config's
road with one mainline lane (``road.mainline_lanes=1``) shifted ``SHIFT`` m downstream and a longer exit
stretch (``EXIT_EXTRA``), so that a long stream fits around the merging point (only positions relative to the merging point and the dead end
matter to either model). Both simulators get the same initial state and the same scripted speeds:

- the **stream**: ``count`` vehicles in lane 1 at the stream speed ``u`` with bumper-to-bumper gaps
  ``gap``; each drives exactly ``u`` (SUMO: speedMode 32 + setSpeed; zmerge: ``VehicleControl``) until it
  reaches ``RELEASE_BEFORE_MP`` m before the merging point (a time computed from its start, the same step
  in both), then the human-driver model drives it (it may brake for the merger). The stream's head stays
  scripted, so the stream keeps its speed ahead of the merge.
- the **merger**: either scripted at ``merger_speed`` on the on-ramp and released at the merging point, or
  standing at ``standing_x`` m into the acceleration lane from the first step (``merger_speed == 0``).
  The stream is placed so that, when the merger is released, ``ahead`` stream vehicles would be ahead of it
  and the next one ``phase`` x (gap + length) behind it (projected at speed ``u``).
- the **queue** (``queue`` > 0, a standing merger only): that many more vehicles standing on the acceleration
  lane behind the merger, bumper to bumper at ``driver.min_gap``, driven by the model from the first step: a
  queue at the dead end as HV traffic at ramp 1x builds one (docs/sim2sim.md 6.9).

Per scene and simulator (``outcome``): whether the merger merges, into which gap (the number of vehicles
ahead of it in lane 1 when it enters: the stream's, 0 = in front of the whole stream, and with a queue also
those of the queue that got in first), at what x (m after the merging point), whether and where it first
stops on the acceleration lane (v < ``metrics.stop_speed``), how many of the queue (the merger included)
reach lane 1 and when the last of them does, and the new follower's (the stream vehicle right behind it; not
measured with a queue) strongest deceleration and lowest speed from the merger's release until 5 s after its
merge. Two scenes agree (``compare``) when both merge or neither does, into the same gap, with the same
stop-or-not and as many of the queue in lane 1, and (where both merge) at merge positions within ``MERGE_X_TOLERANCE`` m.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config, replace

from sumo_validate.settings import SumoSettings

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
SHIFT = 1500.0              # m, the scene road is the config's road moved this far downstream
RELEASE_BEFORE_MP = 50.0    # m, stream vehicles are scripted until this far before the merging point
MERGER_LEAD_IN = 20.0       # m, a moving merger starts this far before the merging point ...
RELEASE_INTO_LANE = 0.05    # m, ... and is released this far into the acceleration lane (not on the edge
                            # boundary, where SUMO still has it on the ramp and zmerge already beside lane 1)
EXIT_EXTRA = 400.0          # m, the exit stretch is this much longer (room for the stream's head)
SCENE_DURATION = 60.0       # s
FOLLOWER_WINDOW = 5.0       # s after the merge over which the new follower's braking is measured
MERGE_X_TOLERANCE = 5.0     # m, the goal for merge positions where both merge
MAX_SLOTS = 16              # zmerge slots of a scene (merger + at most 15 stream vehicles)


@dataclass(frozen=True)
class Scene:
    """One scripted scene (module docstring)."""

    name: str
    stream_speed: float        # m/s
    gap: float                 # m, bumper to bumper
    merger_speed: float        # m/s at the merging point; 0: standing on the acceleration lane from the start
    phase: float = 0.5         # where the merger sits in its gap at release, 0 (next to a vehicle) to 1
    ahead: int = 2             # stream vehicles ahead of the merger at release
    count: int = 12            # stream vehicles
    standing_x: float = 95.0   # m after the merging point, for a standing merger
    queue: int = 0             # vehicles standing behind a standing merger

    def __post_init__(self):
        if not 0.0 <= self.phase < 1.0:
            raise ValueError(f"scene {self.name}: phase = {self.phase}; allowed: [0, 1)")
        if not 1 <= self.count < MAX_SLOTS:
            raise ValueError(f"scene {self.name}: count = {self.count}; allowed: 1 to {MAX_SLOTS - 1}")
        if not 0 <= self.queue < MAX_SLOTS - self.count:
            raise ValueError(f"scene {self.name}: queue = {self.queue}; allowed: 0 to {MAX_SLOTS - 1 - self.count} "
                             f"(MAX_SLOTS - 1 - count)")
        if self.queue and self.merger_speed != 0:
            raise ValueError(f"scene {self.name}: a queue (queue = {self.queue}) needs a standing merger "
                             f"(merger_speed = 0)")
        if not 0 <= self.ahead < self.count:
            raise ValueError(f"scene {self.name}: ahead = {self.ahead}; allowed: 0 to count - 1")
        if not (self.stream_speed > 0 and self.gap > 0 and self.merger_speed >= 0):
            raise ValueError(f"scene {self.name}: stream_speed and gap must be > 0, merger_speed >= 0")


# Mainline speeds 5 to 30 m/s; gaps from too small to merge (below 2 secure gaps + a length) to ample; the
# merger fast, slow or standing at the lane end. Insertion in SUMO needs gap - minGap >= u x tau.
SCENES = (
    Scene("free-fast-ample", 25.0, 90.0, 25.0),
    Scene("fast-tight", 25.0, 35.0, 25.0),
    Scene("fast-medium", 25.0, 60.0, 25.0, phase=0.3),
    Scene("fast-stream-slow-merger", 30.0, 60.0, 15.0),
    Scene("mid-tight", 15.0, 25.0, 15.0),
    Scene("mid-ample", 15.0, 60.0, 15.0),
    Scene("mid-slow-merger", 15.0, 30.0, 5.0),
    Scene("slow-fast-merger", 10.0, 20.0, 20.0),
    Scene("jam-tight", 5.0, 10.0, 5.0),
    Scene("jam-medium", 5.0, 20.0, 5.0, phase=0.2),
    Scene("standing-jam", 5.0, 10.0, 0.0),
    Scene("standing-mid", 15.0, 40.0, 0.0),
    Scene("standing-fast-ample", 25.0, 120.0, 0.0, count=8),
    Scene("standing-slow-ample", 10.0, 40.0, 0.0),
)


# A development family beside the 14 scenes (``--sweep``; docs/sim2sim.md 6.4 and 6.7): regular streams around the
# merging point's typical state in HV traffic (streams 25 to 30 m/s, gaps 38 to 75 m, the merger at 22 or 25 m/s,
# near the follower or near the leader of its gap), where a merger that meets an ample gap may still stop.
SWEEP = tuple(
    [Scene(f"sweep-u25-g{g:g}-m{m:g}-p{p:g}", 25.0, float(g), float(m), phase=p)
     for g in (38, 42, 46, 50, 55) for m in (22, 25) for p in (0.3, 0.6)]
    + [Scene(f"sweep-u{u:g}-g{g:g}-m25-p{p:g}", float(u), float(g), 25.0, phase=p)
       for u in (25, 28, 30) for g in (55, 65, 75) for p in (0.3, 0.6) if (u, g) != (25, 55)])


# A development family (``--queue``; docs/sim2sim.md 6.9): a queue of six standing at the dead end beside
# streams from 5 to 24 m/s, nine stream vehicles each (the slots the scenes have).
QUEUE = tuple(Scene(f"queue-u{u:g}-g{g:g}", float(u), float(g), 0.0, ahead=1, count=9, standing_x=99.9, queue=5)
              for u, g in ((24, 55), (24, 40), (15, 40), (10, 30), (5, 15)))


def scene_config(cfg: Config) -> Config:
    """The config's road with one mainline lane, moved ``SHIFT`` m downstream; no demand; PR 0."""
    r = cfg.road
    return replace(cfg, road=dict(mainline_lanes=1, length=r.length + SHIFT + EXIT_EXTRA, merge_start=r.merge_start + SHIFT,
                                  accel_lane_end=r.accel_lane_end + SHIFT),
                   traffic=dict(mainline_flow=0.0, ramp_flow=0.0, penetration_rate=0.0, max_vehicles=MAX_SLOTS))


def scene_setup(scene: Scene, cfg: Config):
    """Initial state and script of a scene on ``scene_config(cfg)``.

    Returns ``(x0 (K,), v0 (K,), lane0 (K,), speed (T, K), mask (T, K))``; vehicle 0 is the merger, 1..count
    the stream (head first), then the queue behind the merger; ``speed[t]``/``mask[t]`` script step t (mask
    False: the model drives).
    """
    dt = cfg.sim.step_length
    steps = int(round(SCENE_DURATION / dt))
    r, length = cfg.road, cfg.driver.length
    mp = r.merge_start
    if scene.merger_speed > 0:
        xm0, release_t = mp - MERGER_LEAD_IN + RELEASE_INTO_LANE, MERGER_LEAD_IN / scene.merger_speed
        xm_release, lane_m = mp + RELEASE_INTO_LANE, 0
    else:
        xm0, release_t, xm_release, lane_m = mp + scene.standing_x, 0.0, mp + scene.standing_x, 0
    spacing = scene.gap + length
    # at release, vehicle `ahead` + 1 (1-based) has its front `phase` x spacing behind the merger's front
    k = np.arange(scene.count)
    x_at_release = xm_release - (k - scene.ahead + 1 - scene.phase) * spacing
    xs0 = x_at_release - scene.stream_speed * release_t
    x0 = np.concatenate([[xm0], xs0])
    v0 = np.concatenate([[scene.merger_speed], np.full(scene.count, scene.stream_speed)])
    lane0 = np.concatenate([[lane_m], np.ones(scene.count, np.int64)])
    release_x = mp - RELEASE_BEFORE_MP
    release_step = np.ceil(np.maximum(release_x - xs0, 0.0) / scene.stream_speed / dt - 1e-9).astype(np.int64)
    release_step[0] = steps  # the head stays scripted
    merger_release = int(round(release_t / dt))
    t = np.arange(steps)[:, None]
    mask = np.concatenate([t < merger_release, t < release_step[None, :]], axis=1)
    if scene.queue:
        xq = xm0 - (length + cfg.driver.min_gap) * np.arange(1, scene.queue + 1)
        x0, v0 = np.concatenate([x0, xq]), np.concatenate([v0, np.zeros(scene.queue)])
        lane0 = np.concatenate([lane0, np.zeros(scene.queue, np.int64)])
        mask = np.concatenate([mask, np.zeros((steps, scene.queue), bool)], axis=1)
    speed = np.where(mask, v0[None, :], 0.0)
    if xs0.max() >= r.length:
        raise ValueError(f"scene {scene.name}: the stream's head starts past the exit; lower `ahead`")
    if xs0.min() < 0.0:
        raise ValueError(f"scene {scene.name}: the stream starts {-xs0.min():.0f} m before the road; raise SHIFT")
    return x0, v0, lane0, speed, mask


# --------------------------------------------------------------------------------------------------
def run_zmerge(scenes, cfg: Config):
    """{scene name: (x, v, lane, active), each (T, K)} from the fast simulator, all scenes in one vmapped scan."""
    import jax
    import jax.numpy as jnp

    from zmerge_jax.simulator import Simulator
    from zmerge_jax.types import VehicleControl

    sim, params = Simulator.from_config(cfg)
    n = sim.num_slots
    setups = [scene_setup(s, cfg) for s in scenes]
    states, speeds, masks = [], [], []
    for x0, v0, lane0, speed, mask in setups:
        kk = x0.shape[0]
        states.append(sim.state_from_arrays(params, x0, v0, lane0, from_ramp=lane0 == 0))
        speeds.append(np.pad(speed, ((0, 0), (0, n - kk))))
        masks.append(np.pad(mask, ((0, 0), (0, n - kk))))
    state = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)
    speed = jnp.asarray(np.stack(speeds, axis=1), jnp.float32)   # (T, S, N)
    mask = jnp.asarray(np.stack(masks, axis=1))

    def one(s, sp, m):
        control = VehicleControl.none(n).replace(speed=sp, speed_mask=m)
        s, _ = sim.step(jax.random.PRNGKey(0), s, params, control)
        veh = s.vehicles
        return s, (veh.x, veh.v, veh.lane, veh.active)

    def body(s, inputs):
        return jax.vmap(one)(s, *inputs)

    _, (x, v, lane, active) = jax.jit(lambda s, sp, m: jax.lax.scan(body, s, (sp, m)))(state, speed, mask)
    out = {}
    for i, (scene, setup) in enumerate(zip(scenes, setups)):
        kk = setup[0].shape[0]
        out[scene.name] = tuple(np.asarray(a[:, i, :kk]) for a in (x, v, lane, active))
    return out


def run_sumo(scene: Scene, cfg: Config, settings: SumoSettings = SumoSettings()):
    """(x, v, lane, active), each (T, K), of one scene in SUMO on the network built from ``cfg``."""
    from sumo_validate.network import HV_TYPE, MAIN, MERGE, OUT, RAMP, build_scenario
    from sumo_validate.settings import import_sumo

    ts, _ = import_sumo()
    x0, v0, lane0, speed, mask = scene_setup(scene, cfg)
    r = cfg.road
    scenario = build_scenario(cfg, settings, duration=SCENE_DURATION + 1.0)
    ids = ["merger"] + [f"s{i}" for i in range(len(x0) - 1)]
    ts.start(scenario.sumo_args(seed=0))
    try:
        ts.route.add("r_scene_merge", [MERGE, OUT])
        ts.route.add("r_scene_out", [OUT])
        for vid, x, v, lane in zip(ids, x0, v0, lane0):
            if x >= r.accel_lane_end:
                route, pos, sumo_lane = "r_scene_out", x - r.accel_lane_end, int(lane) - 1
            elif x >= r.merge_start:   # on the merge edge: SUMO lane = zmerge lane
                route, pos, sumo_lane = "r_scene_merge", x - r.merge_start, int(lane)
            elif lane == 0:
                route, pos, sumo_lane = f"r_{RAMP}", x - r.ramp_start, 0
            else:
                route, pos, sumo_lane = f"r_{MAIN}", x, int(lane) - 1
            ts.vehicle.add(vid, route, typeID=HV_TYPE, departLane=str(sumo_lane), departPos=f"{pos:.6f}",
                           departSpeed=f"{v:.6f}")
        ts.simulationStep()  # insertion: nobody moves
        missing = set(ids) - set(ts.vehicle.getIDList())
        if missing:
            raise RuntimeError(f"scene {scene.name}: SUMO did not insert {sorted(missing)} (unsafe start state)")
        for vid in ids:
            ts.vehicle.setSpeedMode(vid, settings.av_speed_mode)
        steps, k = speed.shape
        x = np.zeros((steps, k))
        v = np.zeros((steps, k))
        lane = np.zeros((steps, k), np.int64)
        active = np.zeros((steps, k), bool)
        released = np.zeros(k, bool)
        for t in range(steps):
            present = set(ts.vehicle.getIDList())
            for j, vid in enumerate(ids):
                if vid not in present:
                    continue
                if mask[t, j]:
                    ts.vehicle.setSpeed(vid, float(speed[t, j]))
                elif not released[j]:
                    ts.vehicle.setSpeed(vid, -1.0)
                    ts.vehicle.setSpeedMode(vid, 31)
                    released[j] = True
            ts.simulationStep()
            present = set(ts.vehicle.getIDList())
            for j, vid in enumerate(ids):
                if vid in present:
                    zl, off = scenario.lane_map[ts.vehicle.getLaneID(vid)]
                    x[t, j], v[t, j], lane[t, j], active[t, j] = off + ts.vehicle.getLanePosition(vid), \
                        ts.vehicle.getSpeed(vid), zl, True
    finally:
        ts.close()
    return x, v, lane, active


# --------------------------------------------------------------------------------------------------
def outcome(scene: Scene, cfg: Config, x, v, lane, active) -> dict:
    """What the merger and its new follower did in one simulator's trajectories (module docstring)."""
    dt = cfg.sim.step_length
    r = cfg.road
    steps = x.shape[0]
    release = 0 if scene.merger_speed == 0 else int(round(MERGER_LEAD_IN / scene.merger_speed / dt))
    in_main = active[:, 0] & (lane[:, 0] >= 1)
    merged = bool(in_main.any())
    t_m = int(np.argmax(in_main)) if merged else steps - 1
    on_accel = active[:, 0] & (lane[:, 0] == 0) & (x[:, 0] >= r.merge_start)
    stops = on_accel & (v[:, 0] < cfg.metrics.stop_speed)
    stops[:release] = False
    stopped = bool(stops[:t_m + 1].any()) if merged else bool(stops.any())
    t_s = int(np.argmax(stops)) if stopped else None
    queue = [0] + list(range(1 + scene.count, 1 + scene.count + scene.queue))
    entries = [np.flatnonzero(active[:, j] & (lane[:, j] >= 1)) for j in queue]
    result = dict(merged=merged, gap=None, merge_x=None, merge_t=None, stopped=stopped,
                  queue_in=sum(e.size > 0 for e in entries),
                  queue_last_t=round(max(e[0] for e in entries if e.size) * dt, 1) if any(e.size for e in entries)
                  else None,
                  stop_x=float(x[t_s, 0] - r.merge_start) if stopped else None,
                  follower_min_accel=None, follower_min_speed=None)
    if merged:
        # vehicles ahead of the merger when it enters lane 1 (gone ones have exited ahead): the stream's, and with a
        # queue also those of the queue that got in before it
        ahead = (~active[t_m, 1:]) | (x[t_m, 1:] > x[t_m, 0])
        gap = int(ahead.sum())
        result.update(gap=gap, merge_x=float(x[t_m, 0] - r.merge_start), merge_t=round(t_m * dt, 1))
        if gap < x.shape[1] - 1 and not scene.queue:  # the new follower is a stream vehicle (queue: not measured)
            f = 1 + gap
            end = min(steps, t_m + int(round(FOLLOWER_WINDOW / dt)) + 1)
            vf = v[release:end, f][active[release:end, f]]
            if vf.size > 1:
                result.update(follower_min_accel=float(np.diff(vf).min() / dt), follower_min_speed=float(vf.min()))
    return result


def compare(a: dict, b: dict) -> dict:
    """Do two outcomes agree (same merge-or-not, gap, stop-or-not, as many of the queue in lane 1; merge x within
    tolerance)? Without a queue the queue count is the merge-or-not."""
    same_gap = a["merged"] == b["merged"] and a["gap"] == b["gap"] and a["queue_in"] == b["queue_in"]
    same_stop = a["stopped"] == b["stopped"]
    dx = abs(a["merge_x"] - b["merge_x"]) if a["merged"] and b["merged"] else None
    return dict(same_gap=same_gap, same_stop=same_stop, merge_dx=dx,
                agree=same_gap and same_stop and (dx is None or dx <= MERGE_X_TOLERANCE))


def run(config: str | Path = DEFAULT_CONFIG, overrides: tuple = (), names=None,
        settings: SumoSettings = SumoSettings(), family: tuple = SCENES) -> dict:
    """All scenes of ``family`` (or those named) in both simulators: per scene both outcomes and their comparison."""
    cfg = scene_config(load_config(config, list(overrides)))
    scenes = [s for s in family if not names or s.name in names]
    if not scenes:
        raise ValueError(f"no scene named {names}; scenes: {', '.join(s.name for s in family)}")
    fast = run_zmerge(scenes, cfg)
    rows = []
    for scene in scenes:
        z = outcome(scene, cfg, *fast[scene.name])
        s = outcome(scene, cfg, *run_sumo(scene, cfg, settings))
        rows.append(dict(scene=asdict(scene), sumo=s, zmerge=z, **compare(s, z)))
    return dict(scenes=rows, agree=sum(r["agree"] for r in rows), same_gap_and_stop=sum(
        r["same_gap"] and r["same_stop"] for r in rows), total=len(rows))


def _fmt(o: dict) -> str:
    if not o["merged"]:
        text = "no merge"
    else:
        text = f"gap {o['gap']:>2} at {o['merge_x']:5.1f} m, {o['merge_t']:4.1f} s"
    text += f"; stop {o['stop_x']:5.1f} m" if o["stopped"] else "; no stop   "
    if o["follower_min_accel"] is not None:
        text += f"; foll {o['follower_min_accel']:5.2f} m/s2 {o['follower_min_speed']:4.1f} m/s"
    if o.get("queue_in") is not None and (o["queue_in"] > 1 or o.get("queue_last_t") != o.get("merge_t")):
        text += f"; queue {o['queue_in']} in, last {o['queue_last_t']} s"
    return text


def report(result: dict) -> str:
    lines = [f"merge scenes: {result['agree']}/{result['total']} agree (same gap, same stop-or-not, merge x within "
             f"{MERGE_X_TOLERANCE:.0f} m); same gap and stop-or-not: {result['same_gap_and_stop']}/{result['total']}"]
    for row in result["scenes"]:
        sc = row["scene"]
        lines.append(f"{'OK ' if row['agree'] else '-- '}{sc['name']:<24} u {sc['stream_speed']:4.1f} gap "
                     f"{sc['gap']:5.1f} merger {sc['merger_speed']:4.1f}")
        lines.append(f"      SUMO   {_fmt(row['sumo'])}")
        lines.append(f"      zmerge {_fmt(row['zmerge'])}")
    return "\n".join(lines)


def _compact(o: dict) -> str:
    return " ".join(_fmt(o).split())


def markdown(result: dict, before: dict | None = None) -> str:
    """The scenes as a table: SUMO's outcome, the fast model's (``before`` -> now where given), agreement."""
    prior = {r["scene"]["name"]: r for r in (before or {}).get("scenes", [])}
    head = "| scene | u, m/s | gap, m | merger, m/s | SUMO | " + ("fast before | " if prior else "") + \
        "fast | agree |"
    lines = [head, "|---|---:|---:|---:|---|" + ("---|" if prior else "") + "---|---|"]
    for r in result["scenes"]:
        sc = r["scene"]
        cells = [sc["name"], f"{sc['stream_speed']:g}", f"{sc['gap']:g}", f"{sc['merger_speed']:g}", _compact(r["sumo"])]
        if prior:
            p = prior.get(sc["name"])
            cells.append(_compact(p["zmerge"]) + (" (agrees)" if p["agree"] else "") if p else "-")
        cells += [_compact(r["zmerge"]), "yes" if r["agree"] else "no"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sumo_validate.scenes", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG))
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--markdown", default=None, help="also write the table here")
    parser.add_argument("--before", default=None, help="a --json output of another model, shown beside")
    parser.add_argument("--only", nargs="*", default=None, help="scene names (default: all)")
    family = parser.add_mutually_exclusive_group()
    family.add_argument("--sweep", action="store_true", help="the development family SWEEP instead of the 14 scenes")
    family.add_argument("--queue", action="store_true", help="the development family QUEUE (a queue at the dead end)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="key=value config override")
    args = parser.parse_args(argv)
    result = run(args.config, tuple(args.overrides), args.only,
                 family=SWEEP if args.sweep else QUEUE if args.queue else SCENES)
    print(json.dumps(result, indent=2, default=float) if args.json else report(result))
    if args.markdown:
        before = json.loads(Path(args.before).read_text()) if args.before else None
        Path(args.markdown).write_text(markdown(result, before))
    return 0


if __name__ == "__main__":
    sys.exit(main())
