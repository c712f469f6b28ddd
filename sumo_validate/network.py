"""The merge segment of docs/scenario.md in SUMO, built from a zmerge ``Config`` with netconvert and cached by hash.

Edges (x = the zmerge mainline axis; a vehicle's x is its edge's offset + its lane position):

| edge | x range | SUMO lanes | zmerge lanes |
|---|---|---|---|
| ``main`` | 0 to merge_start | 0..M-1 | 1..M |
| ``ramp`` | ramp_start to merge_start | 0 | 0 |
| ``merge`` | merge_start to accel_lane_end | 0..M (lane 0 an acceleration lane, a dead end) | 0..M |
| ``out`` | accel_lane_end to length | 0..M-1 | 1..M |

M = ``road.mainline_lanes``. The ramp's length is set explicitly (its drawn shape is diagonal). netconvert
runs with ``--no-internal-links``, ``--junctions.limit-turn-speed -1`` (a curved junction would cap the
ramp's speed) and ``--offset.disable-normalization`` (docs/sumo_reference.md). After building, every lane length,
lane count and connection is checked against the config (``NetworkError`` otherwise).

Demand: one Poisson flow per lane (``period="exp(rate)"``, rate = flow / 3600 per second) with explicit
``departLane``, ``departSpeed`` and ``departPos``; its vehicles draw their type from a ``vTypeDistribution``
of ``av`` (probability = penetration rate) and ``hv``, both with the config's car-following model
(``driver.model``: IDM, or Krauss with ``sigma``), its driver values and ``speedDev="0"``; ``departSpeed`` is
``traffic.depart_speed`` (``max`` or ``desired``) unless ``SumoSettings.depart_speed`` names another. The files
go to ``<cache>/<hash>/`` where the hash covers everything they are made of.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from zmerge_jax.config import Config, to_dict
from zmerge_jax.types import av_accel, av_accel_cap

from sumo_validate.settings import SumoSettings, import_sumo, sumo_binary, sumo_version

BUILD_VERSION = 1  # bump when the generated files change for the same inputs
MAIN, RAMP, MERGE, OUT = "main", "ramp", "merge", "out"
AV_TYPE, HV_TYPE, MIXED_TYPE = "av", "hv", "mixed"
SECONDS_PER_HOUR = 3600.0


class NetworkError(RuntimeError):
    """The SUMO network cannot be built from this config, or was built with another geometry."""


@dataclass(frozen=True)
class Scenario:
    """A built scenario: its files and the map from SUMO lanes to the zmerge axis."""

    directory: Path
    net_file: Path
    route_file: Path
    config_file: Path            # the .sumocfg
    lane_map: dict               # SUMO lane id -> (zmerge lane, x offset of its edge in m)
    flow_lanes: dict             # flow id -> zmerge lane it enters on
    edge_lane_offset: dict       # edge id -> zmerge lane of its SUMO lane 0
    duration: float              # s, flows end here (the .sumocfg's end)

    def sumo_args(self, seed: int, binary: str = "sumo") -> list:
        """Command line of a run: the ``.sumocfg`` plus the seed."""
        return [sumo_binary(binary), "-c", str(self.config_file), "--seed", str(int(seed))]


def edge_geometry(cfg: Config) -> dict:
    """edge id -> (x start, x end, number of SUMO lanes, zmerge lane of SUMO lane 0)."""
    r = cfg.road
    m = r.mainline_lanes
    return {MAIN: (0.0, r.merge_start, m, 1), RAMP: (r.ramp_start, r.merge_start, 1, 0),
            MERGE: (r.merge_start, r.accel_lane_end, m + 1, 0), OUT: (r.accel_lane_end, r.length, m, 1)}


def scenario_key(cfg: Config, settings: SumoSettings, duration: float) -> str:
    """Hash of everything the files are made of (the sections SUMO reads, the settings, SUMO's version)."""
    inputs = dict(road=to_dict(cfg.road), traffic=to_dict(cfg.traffic), driver=to_dict(cfg.driver),
                  sim=to_dict(cfg.sim), av_accel=_av_vtype_accel(cfg), settings=settings.scenario_fields(),
                  duration=float(duration),
                  sumo=sumo_version(), build=BUILD_VERSION)
    return hashlib.sha1(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def build_scenario(cfg: Config, settings: SumoSettings = SumoSettings(), duration: float = 300.0) -> Scenario:
    """Build (or reuse from the cache) the network, routes and ``.sumocfg`` of ``cfg`` for ``duration`` s."""
    if not duration > 0:
        raise NetworkError(f"duration must be > 0 s, got {duration}")
    directory = settings.cache_path / scenario_key(cfg, settings, duration)
    scenario = _scenario(cfg, directory, duration)
    if not scenario.config_file.is_file():
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=directory.parent))
        try:
            _write_network(cfg, settings, tmp)
            _write_routes(cfg, settings, tmp, duration)
            _write_sumocfg(cfg, settings, _scenario(cfg, tmp, duration))
            check_network(cfg, tmp / scenario.net_file.name, settings.length_tolerance)
            try:
                os.replace(tmp, directory)  # atomic: parallel builders of one scenario all succeed
            except OSError:
                if not scenario.config_file.is_file():
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return scenario


def _scenario(cfg: Config, directory: Path, duration: float) -> Scenario:
    lane_map, offsets = {}, {}
    for edge, (x0, _, lanes, first) in edge_geometry(cfg).items():
        offsets[edge] = first
        for i in range(lanes):
            lane_map[f"{edge}_{i}"] = (first + i, x0)
    flow_lanes = {f"{MAIN}_{i}": i + 1 for i in range(cfg.road.mainline_lanes)}
    flow_lanes[RAMP] = 0
    return Scenario(directory=directory, net_file=directory / "merge.net.xml", route_file=directory / "merge.rou.xml",
                    config_file=directory / "merge.sumocfg", lane_map=lane_map, flow_lanes=flow_lanes,
                    edge_lane_offset=offsets, duration=float(duration))


def _write_network(cfg: Config, settings: SumoSettings, out: Path) -> None:
    r = cfg.road
    m = r.mainline_lanes
    speed = r.speed_limit
    (out / "merge.nod.xml").write_text(
        "<nodes>\n"
        f'  <node id="start" x="0" y="0"/>\n'
        f'  <node id="ramp_start" x="{r.ramp_start}" y="{-settings.lane_width * m}"/>\n'
        f'  <node id="merge_point" x="{r.merge_start}" y="0"/>\n'
        f'  <node id="accel_end" x="{r.accel_lane_end}" y="0"/>\n'
        f'  <node id="exit" x="{r.length}" y="0"/>\n'
        "</nodes>\n")
    (out / "merge.edg.xml").write_text(
        "<edges>\n"
        f'  <edge id="{MAIN}" from="start" to="merge_point" numLanes="{m}" speed="{speed}" spreadType="right"/>\n'
        f'  <edge id="{RAMP}" from="ramp_start" to="merge_point" numLanes="1" speed="{speed}" spreadType="right" '
        f'length="{r.ramp_length}"/>\n'
        f'  <edge id="{MERGE}" from="merge_point" to="accel_end" numLanes="{m + 1}" speed="{speed}" spreadType="right">\n'
        '    <lane index="0" acceleration="true"/>\n'
        "  </edge>\n"
        f'  <edge id="{OUT}" from="accel_end" to="exit" numLanes="{m}" speed="{speed}" spreadType="right"/>\n'
        "</edges>\n")
    connections = [(MAIN, i, MERGE, i + 1) for i in range(m)] + [(RAMP, 0, MERGE, 0)]
    connections += [(MERGE, i + 1, OUT, i) for i in range(m)]  # merge lane 0 has none: the dead end
    (out / "merge.con.xml").write_text(
        "<connections>\n" + "".join(
            f'  <connection from="{a}" to="{b}" fromLane="{i}" toLane="{j}"/>\n' for a, i, b, j in connections)
        + "</connections>\n")
    cmd = [sumo_binary("netconvert"), "-n", "merge.nod.xml", "-e", "merge.edg.xml", "-x", "merge.con.xml",
           "--no-internal-links", "--junctions.limit-turn-speed", "-1", "--offset.disable-normalization",
           "--no-turnarounds", "-o", "merge.net.xml"]
    done = subprocess.run(cmd, cwd=out, capture_output=True, text=True)
    if done.returncode != 0:
        raise NetworkError(f"netconvert could not build the network of this config (exit {done.returncode}): "
                           f"{(done.stderr or done.stdout).strip()[-2000:]}")


CAR_FOLLOW_MODELS = {"idm": "IDM", "krauss": "Krauss"}  # driver.model -> SUMO carFollowModel


def _av_vtype_accel(cfg: Config) -> float:
    return float(av_accel(cfg.driver.accel, av_accel_cap(cfg), xp=np))


def vtype_attributes(cfg: Config, av: bool = False) -> str:
    """The car-following / LC2013 attributes of a vType, from ``cfg.driver`` (speedDev 0: no random speed
    factors): IDM with its ``delta``, or Krauss with its dawdling ``sigma``. The AV vType (``av``) takes
    ``accel`` = ``types.av_accel`` (min(driver.accel, agent.accel_max) with agent.cap_idm_accel), the HV vType
    ``driver.accel``."""
    d = cfg.driver
    model = (f'carFollowModel="Krauss" sigma="{d.sigma}"' if d.model == "krauss"
             else f'carFollowModel="IDM" delta="{d.delta}"')
    accel = _av_vtype_accel(cfg) if av else d.accel
    return (f'{model} accel="{accel}" decel="{d.decel}" emergencyDecel="{d.emergency_decel}" '
            f'tau="{d.tau}" minGap="{d.min_gap}" length="{d.length}" maxSpeed="{d.max_speed}" '
            f'speedFactor="{d.speed_factor}" speedDev="0" laneChangeModel="LC2013" lcAssertive="{d.lc_assertive}" '
            f'lcSpeedGain="{d.lc_speed_gain}" lcKeepRight="{d.lc_keep_right}" lcCooperative="{d.lc_cooperative}" '
            f'lcStrategic="{d.lc_strategic}" lcLookaheadLeft="{d.lc_lookahead_left}"'
            + (f' lcCooperativeSpeed="{d.lc_cooperative_speed}"' if d.lc_cooperative_speed >= 0 else ""))


def _write_routes(cfg: Config, settings: SumoSettings, out: Path, duration: float) -> None:
    t = cfg.traffic
    pr = t.penetration_rate
    depart_speed = settings.depart_speed or t.depart_speed
    lines = ["<routes>", f'  <vTypeDistribution id="{MIXED_TYPE}">',
             f'    <vType id="{AV_TYPE}" probability="{pr}" color="0,0.6,1" {vtype_attributes(cfg, av=True)}/>',
             f'    <vType id="{HV_TYPE}" probability="{1.0 - pr}" color="1,1,0" {vtype_attributes(cfg)}/>',
             "  </vTypeDistribution>",
             f'  <route id="r_{MAIN}" edges="{MAIN} {MERGE} {OUT}"/>',
             f'  <route id="r_{RAMP}" edges="{RAMP} {MERGE} {OUT}"/>']
    flows = [(f"{MAIN}_{i}", MAIN, i, t.mainline_flow) for i in range(cfg.road.mainline_lanes)]
    flows.append((RAMP, RAMP, 0, t.ramp_flow))
    for flow_id, edge, lane, per_hour in flows:
        if per_hour <= 0:
            continue
        lines.append(f'  <flow id="{flow_id}" type="{MIXED_TYPE}" route="r_{edge}" begin="0" end="{duration}" '
                     f'period="exp({per_hour / SECONDS_PER_HOUR!r})" departLane="{lane}" '
                     f'departSpeed={quoteattr(depart_speed)} departPos={quoteattr(settings.depart_pos)}/>')
    lines.append("</routes>\n")
    (out / "merge.rou.xml").write_text("\n".join(lines))


def _write_sumocfg(cfg: Config, settings: SumoSettings, scenario: Scenario) -> None:
    options = {
        "net-file": scenario.net_file.name, "route-files": scenario.route_file.name,
        "step-length": cfg.sim.step_length, "end": scenario.duration,
        "collision.action": settings.collision_action,
        "collision.mingap-factor": cfg.sim.collision_min_gap_factor,
        "time-to-teleport": settings.time_to_teleport,
        "lanechange.overtake-right": str(cfg.driver.overtake_right).lower(),
        "no-step-log": "true", "no-warnings": "true",
    }
    body = "".join(f'  <{k} value="{v}"/>\n' for k, v in options.items())
    scenario.config_file.write_text(f"<configuration>\n{body}</configuration>\n")


def check_network(cfg: Config, net_file: Path, tolerance: float) -> None:
    """Lane counts, lane lengths, connections and the dead end of the built network; ``NetworkError`` if off."""
    _, sumolib = import_sumo()
    net = sumolib.net.readNet(str(net_file))
    problems = []
    geometry = edge_geometry(cfg)
    for edge_id, (x0, x1, lanes, _) in geometry.items():
        if not net.hasEdge(edge_id):
            problems.append(f"edge {edge_id!r} is missing")
            continue
        edge = net.getEdge(edge_id)
        if edge.getLaneNumber() != lanes:
            problems.append(f"edge {edge_id!r} has {edge.getLaneNumber()} lanes, the config needs {lanes}")
        for lane in edge.getLanes():
            if abs(lane.getLength() - (x1 - x0)) > tolerance:
                problems.append(f"lane {lane.getID()} is {lane.getLength():.3f} m long, the config needs {x1 - x0:.3f} m")
    if not problems:
        expected = {(MERGE, i + 1): (OUT, i) for i in range(cfg.road.mainline_lanes)}
        expected.update({(MAIN, i): (MERGE, i + 1) for i in range(cfg.road.mainline_lanes)})
        expected[(RAMP, 0)] = (MERGE, 0)
        for (edge_id, index), (to_edge, to_index) in expected.items():
            outgoing = [(c.getToLane().getEdge().getID(), c.getToLane().getIndex())
                        for c in net.getEdge(edge_id).getLanes()[index].getOutgoing()]
            if outgoing != [(to_edge, to_index)]:
                problems.append(f"lane {edge_id}_{index} leads to {outgoing}, expected [{(to_edge, to_index)}]")
        accel_lane = net.getEdge(MERGE).getLanes()[0]
        if accel_lane.getOutgoing():
            problems.append(f"the acceleration lane {MERGE}_0 is not a dead end: it leads to "
                            f"{[c.getToLane().getID() for c in accel_lane.getOutgoing()]}")
    if problems:
        raise NetworkError("the built SUMO network does not match the config: " + "; ".join(problems))
