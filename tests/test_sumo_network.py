"""The SUMO scenario built from the config (real netconvert and SUMO): geometry, cache, demand, clear errors."""
from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG, ROOT  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from sumo_validate.network import MERGE, NetworkError, build_scenario, scenario_key  # noqa: E402
from sumo_validate.settings import SettingsError, SumoSettings  # noqa: E402


SUMO_POSITION_EPS = 0.1  # m, SUMO's POSITION_EPS


@pytest.fixture(scope="module")
def settings(tmp_path_factory):
    return SumoSettings(cache_dir=str(tmp_path_factory.mktemp("sumo_cache")))


@pytest.mark.parametrize("overrides", [[], ["road.mainline_lanes=3", "road.ramp_length=150", "road.length=400"]])
def test_network_has_the_configured_lanes_lengths_and_dead_end(settings, overrides):
    import sumolib
    cfg = load_config(DEFAULT_CONFIG, overrides)
    r = cfg.road
    net = sumolib.net.readNet(str(build_scenario(cfg, settings, duration=10.0).net_file))
    expected = {"main": (r.mainline_lanes, r.merge_start), "ramp": (1, r.ramp_length),
                "merge": (r.mainline_lanes + 1, r.accel_lane_end - r.merge_start),
                "out": (r.mainline_lanes, r.length - r.accel_lane_end)}
    for edge_id, (lanes, length) in expected.items():
        edge = net.getEdge(edge_id)
        assert edge.getLaneNumber() == lanes
        for lane in edge.getLanes():
            assert lane.getLength() == pytest.approx(length, abs=0.01)
            assert lane.getSpeed() == pytest.approx(r.speed_limit)
    accel_lane = net.getEdge(MERGE).getLanes()[0]
    assert accel_lane.getOutgoing() == []  # the dead end
    assert [c.getToLane().getID() for c in net.getEdge("ramp").getLanes()[0].getOutgoing()] == ["merge_0"]
    for i in range(r.mainline_lanes):  # mainline lane i (zmerge lane i + 1) continues as merge_{i+1}, out_i
        assert [c.getToLane().getID() for c in net.getEdge("main").getLanes()[i].getOutgoing()] == [f"merge_{i + 1}"]
        assert [c.getToLane().getID() for c in net.getEdge("merge").getLanes()[i + 1].getOutgoing()] == [f"out_{i}"]


def test_routes_carry_the_config_demand_and_driver(settings):
    cfg = load_config(DEFAULT_CONFIG, ["traffic.penetration_rate=0.25", "driver.tau=1.4", "traffic.ramp_flow=0"])
    scenario = build_scenario(cfg, settings, duration=12.0)
    root = ET.parse(scenario.route_file).getroot()
    types = {t.get("id"): t for t in root.iter("vType")}
    assert float(types["av"].get("probability")) == 0.25 and float(types["hv"].get("probability")) == 0.75
    for t in types.values():
        assert t.get("carFollowModel") == "IDM" and t.get("speedDev") == "0" and float(t.get("tau")) == 1.4
    flows = {f.get("id"): f for f in root.iter("flow")}
    assert set(flows) == {"main_0", "main_1"}  # no ramp flow at 0 veh/h
    assert flows["main_0"].get("period") == "exp(1.0)" and flows["main_1"].get("departLane") == "1"
    assert all(f.get("departSpeed") == "max" and f.get("departPos") == "base" and f.get("end") == "12.0"
               for f in flows.values())


def test_scenario_is_cached_by_hash(settings):
    cfg = load_config(DEFAULT_CONFIG)
    first = build_scenario(cfg, settings, duration=10.0)
    stamp = first.net_file.stat().st_mtime_ns
    again = build_scenario(cfg, settings, duration=10.0)
    assert again.directory == first.directory and again.net_file.stat().st_mtime_ns == stamp
    other = load_config(DEFAULT_CONFIG, ["traffic.penetration_rate=0.3"])
    assert scenario_key(other, settings, 10.0) != scenario_key(cfg, settings, 10.0)
    assert scenario_key(cfg, SumoSettings(cache_dir="/elsewhere"), 10.0) == scenario_key(cfg, settings, 10.0)


def test_config_the_network_cannot_be_built_from(settings):
    # zmerge accepts a 0.5 m exit stretch; netconvert makes that edge 4.2 m long, and the check says so.
    cfg = load_config(DEFAULT_CONFIG, ["road.length=300.5"])
    with pytest.raises(NetworkError, match=r"lane out_0 is [0-9.]+ m long, the config needs 0.500 m"):
        build_scenario(cfg, settings, duration=10.0)


def test_bad_settings_are_refused():
    with pytest.raises(SettingsError, match="collision_action"):
        SumoSettings(collision_action="explode")
    with pytest.raises(SettingsError, match="time_to_teleport"):
        SumoSettings(time_to_teleport=0.0)


def test_missing_sumo_names_the_extra():
    # Block the SUMO modules in a fresh interpreter: the twin must say which extra to install.
    code = ("import sys; sys.modules['libsumo'] = None; sys.modules['sumolib'] = None\n"
            "from zmerge_jax.cli import main\n"
            "sys.exit(main(['sumo-eval', '--policy', 'rule', '--seeds', '1', '--duration', '1']))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "pip install -e '.[sumo]'" in done.stderr


@pytest.mark.parametrize("pr,expected", [(1.0, {"av"}), (0.0, {"hv"})])
def test_sumo_draws_the_types_and_inserts_at_the_lane_start(settings, pr, expected):
    """SUMO facts the twin relies on: the vTypeDistribution gives AVs with probability PR (0 and 1 included);
    departPos "base" puts a flow vehicle's front at one length + SUMO's POSITION_EPS (0.1 m) from the lane
    start (zmerge inserts it at one length: a 0.1 m difference, docs/sumo_twin.md), where it stands after its
    insertion step."""
    import libsumo
    cfg = load_config(DEFAULT_CONFIG, [f"traffic.penetration_rate={pr}"])
    scenario = build_scenario(cfg, settings, duration=10.0)
    libsumo.start(scenario.sumo_args(seed=4))
    types, first_positions = set(), []
    try:
        for _ in range(60):
            libsumo.simulationStep()
            for vid in libsumo.simulation.getDepartedIDList():
                types.add(libsumo.vehicle.getTypeID(vid))
                first_positions.append(libsumo.vehicle.getLanePosition(vid))
    finally:
        libsumo.close()
    assert types == expected and len(first_positions) > 5
    assert first_positions == pytest.approx([cfg.driver.length + SUMO_POSITION_EPS] * len(first_positions))
