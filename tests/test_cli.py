"""The command line end to end on a tiny budget."""
import json

from zmerge_jax.cli import main
from tests.conftest import DEFAULT_CONFIG


def test_simulate_json_and_plots(tmp_path, capsys):
    rc = main(["simulate", "--config", str(DEFAULT_CONFIG), "--envs", "2", "--steps", "60", "--chunk", "30",
               "--set", "traffic.max_vehicles=32", "--json", "--plot", str(tmp_path / "plots")])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["envs"] == 2 and summary["steps"] == 60
    assert summary["vehicle_steps"] > 0 and summary["inflow_veh_per_h"] > 0
    for key in ("average_speed_mps", "ramp_success_rate_pct", "queue_accel_lane_mean", "queue_premerge_mean",
                "outflow_veh_per_h", "backlog_final_mean", "mean_abs_accel_mps2", "av_collision_rate_pct"):
        assert key in summary
    for name in ("space_time.png", "speed.png"):
        png = tmp_path / "plots" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_simulate_table_and_bad_arguments(capsys):
    rc = main(["simulate", "--config", str(DEFAULT_CONFIG), "--envs", "1", "--steps", "20", "--no-progress",
               "--set", "traffic.max_vehicles=32"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "average speed" in out and "ramp success rate" in out
    import pytest
    with pytest.raises(SystemExit):
        main(["simulate", "--envs", "0"])
    assert "--envs must be a positive integer" in capsys.readouterr().err


def test_simulate_with_a_reference_policy(capsys):
    rc = main(["simulate", "--config", str(DEFAULT_CONFIG), "--envs", "2", "--steps", "40", "--chunk", "20",
               "--set", "traffic.max_vehicles=32", "--policy", "random", "--method", "baseline1", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["policy"] == "random" and summary["method"] == "baseline1"
    assert summary["agent_steps"] > 0
    assert set(summary["reward_terms_per_agent_step"]) == {"efficiency", "safety", "comfort", "queue", "deadlock",
                                                           "lane_change"}
    assert summary["invalid_action_share_pct"] >= 0.0
