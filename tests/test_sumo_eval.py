"""``zmerge sumo-eval`` end to end with real SUMO: results written, a dying seed reported, clear errors."""
from __future__ import annotations

import importlib.util
import json
import multiprocessing
import os
import signal
import threading
import time

import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG, ROOT  # noqa: E402
from zmerge_jax.cli import main  # noqa: E402
from sumo_validate.evaluate import WORKER_NAME, EvalSpec, run_seeds  # noqa: E402
from sumo_validate.settings import SumoSettings  # noqa: E402

SMALL = ["--set", "traffic.max_vehicles=64"]
TRAINER_CHECKPOINT = ROOT / "zmerge_jax" / "training" / "checkpoint.py"  # the trainer's load_policy (issue 4)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("sumo_cache"))


def test_sumo_eval_rule_policy_end_to_end(tmp_path, cache, capsys):
    out = tmp_path / "eval"
    rc = main(["sumo-eval", "--config", str(DEFAULT_CONFIG), "--policy", "rule", "--pr", "0.6", "--seeds", "2",
               "--duration", "6", "--out", str(out), "--cache-dir", cache, "--json", *SMALL])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    results = json.loads((out / "results.json").read_text())
    assert results["finished"] == [1, 2] and results["failed"] == {} and printed["finished"] == [1, 2]
    agg = results["aggregate"]
    for key in ("average_speed_mps", "av_collision_rate_pct", "ramp_success_rate_pct", "queue_accel_lane_mean",
                "outflow_veh_per_h", "backlog_final_mean", "decision_ms_p50", "decision_ms_p90", "step_ms_p50",
                "step_ms_p90", "reward_per_agent_step"):
        assert key in agg and agg[key]["n"] >= 1
    assert agg["decision_ms_p90"]["mean"] >= agg["decision_ms_p50"]["mean"] > 0
    assert agg["step_ms_p50"]["mean"] > agg["decision_ms_p50"]["mean"]  # the step includes the decision
    assert agg["vehicle_steps"]["mean"] > 0 and agg["agent_steps"]["mean"] > 0
    for seed in (1, 2):
        summary = json.loads((out / f"seed_{seed}.json").read_text())
        assert summary["seed"] == seed and summary["steps"] == 60 and summary["penetration_rate"] == 0.6
        lines = (out / f"seed_{seed}_series.csv").read_text().splitlines()
        header = lines[0].split(",")
        assert len(lines) == 61 and {"active", "speed_sum", "decision_ms", "step_ms", "reward_sum"} <= set(header)
    # two seeds of one scenario differ (SUMO's seed drives the Poisson demand)
    s1, s2 = (json.loads((out / f"seed_{s}.json").read_text()) for s in (1, 2))
    assert s1["vehicle_steps"] != s2["vehicle_steps"]


def test_a_seed_whose_process_dies_is_reported_and_the_others_are_kept(tmp_path, cache):
    spec = EvalSpec(config=str(DEFAULT_CONFIG), overrides=("traffic.max_vehicles=64",), policy="keep", duration=20.0,
                    settings=SumoSettings(cache_dir=cache))
    killed = []

    def kill_seed_2():  # SIGKILL the seed-2 process this test started, by its pid, while it starts up
        deadline = time.time() + 60
        while time.time() < deadline and not killed:
            for proc in multiprocessing.active_children():
                if proc.name == f"{WORKER_NAME}2" and proc.pid:
                    time.sleep(1.0)
                    os.kill(proc.pid, signal.SIGKILL)
                    killed.append(proc.pid)
                    break
            time.sleep(0.05)

    killer = threading.Thread(target=kill_seed_2)
    killer.start()
    results = run_seeds(spec, [1, 2], tmp_path, workers=2, show_progress=False)
    killer.join()
    assert killed
    assert results["finished"] == [1] and list(results["failed"]) == [2]
    assert "died" in results["failed"][2] and "-9" in results["failed"][2]
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["finished"] == [1] and on_disk["per_seed"][0]["seed"] == 1
    assert (tmp_path / "seed_1.json").is_file() and not (tmp_path / "seed_2.json").exists()


def test_checkpoint_errors_are_clear(tmp_path, cache, capsys):
    garbage = tmp_path / "not_a_checkpoint.msgpack"
    garbage.write_bytes(b"\x00 definitely not a checkpoint")
    rc = main(["sumo-eval", "--checkpoint", str(garbage), "--seeds", "1", "--duration", "1", "--cache-dir", cache,
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    if not TRAINER_CHECKPOINT.is_file():
        assert "needs zmerge_jax.training.checkpoint.load_policy" in err and "--policy" in err
    else:
        assert f"cannot use checkpoint {garbage}" in err
    rc = main(["sumo-eval", "--checkpoint", str(tmp_path / "missing"), "--seeds", "1", "--cache-dir", cache])
    err = capsys.readouterr().err
    assert rc == 2 and ("checkpoint not found" in err or "needs zmerge_jax.training.checkpoint" in err)


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_backend_without_ray_says_what_to_install(tmp_path, cache, capsys):
    rc = main(["sumo-eval", "--policy", "keep", "--config", str(DEFAULT_CONFIG), "--seeds", "1", "--duration", "1",
               "--backend", "ray", "--cache-dir", cache, "--out", str(tmp_path / "o"), *SMALL])
    assert rc == 2 and "pip install 'ray[default]'" in capsys.readouterr().err
