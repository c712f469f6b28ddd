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
    """The table (labels from the config's thresholds), the slot-starvation warning at 8 slots, bad arguments."""
    rc = main(["simulate", "--config", str(DEFAULT_CONFIG), "--envs", "1", "--steps", "200", "--no-progress",
               "--set", "traffic.max_vehicles=8", "--set", "metrics.comfort_accel=1.3"])
    assert rc == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "average speed" in out and "ramp success rate" in out
    assert "|a| mean; > 1.3; > 2.12" in out and "1.47" not in out
    starved = int(next(line for line in out.splitlines() if line.startswith("slot-starved insertions")).split()[2])
    assert starved > 0  # 8 slots cannot hold 8100 veh/h on a 320 m road
    assert f"warning: {starved} insertions found every vehicle slot taken (traffic.max_vehicles = 8)" in captured.err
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
    # random lane changes under baseline1: some find no lane on that side or an occupied spot, not all
    assert 0.0 < summary["invalid_action_share_pct"] < 100.0
    assert summary["slot_starved"] == 0


def test_help_keeps_the_usage_lines(capsys):
    import pytest
    with pytest.raises(SystemExit):
        main(["--help"])
    lines = capsys.readouterr().out.splitlines()
    for command in ("simulate", "train", "eval", "sumo-eval", "calibrate"):
        assert any(line.strip().startswith(f"zmerge {command} ") for line in lines), command
