"""Config loading, overrides and the error messages users see."""
import subprocess
import sys

import pytest

from zmerge_jax.config import Config, ConfigError, load_config, replace, to_dict, from_dict
from tests.conftest import DEFAULT_CONFIG


def test_default_yaml_is_the_design_scenario(default_cfg):
    assert default_cfg == Config()  # the YAML and the dataclass defaults agree
    r, t, d = default_cfg.road, default_cfg.traffic, default_cfg.driver
    assert (r.length, r.warmup_end, r.merge_start, r.accel_lane_end, r.ramp_start) == (320, 50, 200, 300, 100)
    assert (t.mainline_flow, t.ramp_flow, t.penetration_rate) == (3600, 900, 0.6)
    assert (d.accel, d.decel, d.tau, d.min_gap, d.delta, d.length, d.emergency_decel) == (2.6, 4.5, 1.0, 2.5, 4, 5, 9)


def test_override_from_command_line_syntax():
    cfg = load_config(DEFAULT_CONFIG, ["traffic.penetration_rate=0.4", "driver.overtake_right=true"])
    assert cfg.traffic.penetration_rate == 0.4 and cfg.driver.overtake_right is True
    with pytest.raises(Exception):
        cfg.traffic.penetration_rate = 0.1  # frozen


@pytest.mark.parametrize("path", sorted(DEFAULT_CONFIG.parent.glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_config_loads_and_validates(path):
    assert isinstance(load_config(path), Config)


def test_long_yaml_is_fast_yaml_with_a_longer_budget():
    fast, long = (load_config(DEFAULT_CONFIG.parent / n) for n in ("fast.yaml", "long.yaml"))
    assert long.train.total_steps > fast.train.total_steps
    assert replace(long, train=dict(total_steps=fast.train.total_steps, epsilon_decay=fast.train.epsilon_decay)) == fast


def test_round_trip():
    cfg = replace(Config(), traffic=dict(mainline_flow=1200))
    assert from_dict(Config, to_dict(cfg)) == cfg


@pytest.mark.parametrize("override, message", [
    ("traffic.penetration_rate=1.5", "traffic.penetration_rate = 1.5 is out of range: allowed [0, 1]"),
    ("traffic.penetration_rate=-0.1", "traffic.penetration_rate = -0.1 is out of range"),
    ("traffic.mainline_flow=-100", "traffic.mainline_flow = -100.0 is out of range: allowed [0, 20000]"),
    ("traffic.ramp_flow=abc", "traffic.ramp_flow must be a number, got 'abc'"),
    ("traffic.max_vehicles=12.5", "traffic.max_vehicles must be an integer"),
    ("driver.overtake_right=3", "driver.overtake_right must be true or false"),
    ("driver.no_pass_right=sumo", "driver.no_pass_right = 'sumo'; allowed: follow, lc2013"),
    ("traffic.flow=1", "unknown key 'traffic.flow' in 'traffic'; allowed: depart_speed, mainline_flow"),
    ("trafic.mainline_flow=1", "unknown key 'trafic' at the top level"),
    ("road.accel_lane_end=330", "zones do not fit the road: road.accel_lane_end (330.0) must be < road.length"),
    ("road.ramp_length=250", "zones do not fit the road: road.ramp_length (250.0)"),
    ("road.warmup_end=210", "road.warmup_end (210.0) must be < road.merge_start"),
    ("driver.tau=0", "driver.tau = 0.0 is out of range: allowed (0, 10]"),
    ("train.num_envs=1000", "train.buffer_size (100000) must hold one step of every slot: at least "
                            "train.num_envs x traffic.max_vehicles = 128000"),
    ("train.eval_seed=0", "train.eval_seed must differ from seed (0)"),
    ("train.epsilon_end=1.5", "train.epsilon_end = 1.5 is out of range: allowed [0, 1]"),
    ("train.batch_size=200000", "train.batch_size (200000) must be <= train.buffer_size (100000)"),
    ("agent.shield=1", "agent.shield must be true or false"),
    ("reward.collision_penalty=-1", "reward.collision_penalty = -1.0 is out of range"),
    ("sim.view_slots=3", "sim.view_slots (3) must be 0 (off) or more than the 3 lanes"),
    ("sim.small_view_slots=60", "sim.small_view_slots (60) must be 0 (off) or more than the 3 lanes and less than "
                                "sim.view_slots (48)"),
    ("sim.view_large_share=0", "sim.view_large_share = 0.0 is out of range: allowed (0, 1]"),
])
def test_bad_values_name_the_key_and_the_allowed_range(override, message):
    with pytest.raises(ConfigError) as err:
        load_config(DEFAULT_CONFIG, [override])
    assert message in str(err.value)


def test_malformed_override_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="must look like section.key=value"):
        load_config(DEFAULT_CONFIG, ["traffic.penetration_rate"])
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("traffic: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must hold a mapping"):
        load_config(bad)


def test_a_retired_setting_loads_from_an_old_file_and_is_refused_as_an_override(tmp_path):
    old = tmp_path / "old.yaml"
    old.write_text("driver:\n  speed_gain_lookahead: 1.0\n  lc_speed_gain: 1.5\n")
    assert load_config(old).driver.lc_speed_gain == 1.5     # e.g. a shipped policy's config.yaml
    with pytest.raises(ConfigError, match="no longer a setting"):
        load_config(DEFAULT_CONFIG, ["driver.speed_gain_lookahead=2"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(DEFAULT_CONFIG, ["driver.speed_gain_horizon=2"])


def test_cli_reports_config_errors_cleanly():
    out = subprocess.run([sys.executable, "-m", "zmerge_jax.cli", "simulate", "--config", str(DEFAULT_CONFIG),
                          "--set", "traffic.penetration_rate=2", "--steps", "1"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "config error: traffic.penetration_rate = 2.0 is out of range: allowed [0, 1]" in out.stderr
    assert "Traceback" not in out.stderr
