"""``zmerge sumo-eval`` end to end with real SUMO: results written, a dying seed reported, clear errors."""
from __future__ import annotations

import importlib.util
import json
import multiprocessing
import os
import signal

import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG, ROOT  # noqa: E402
from zmerge_jax.cli import main  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from sumo_validate.evaluate import WORKER_NAME, EvalSpec, run_seeds  # noqa: E402
from sumo_validate.settings import SumoSettings  # noqa: E402

SMALL = ["--set", "traffic.max_vehicles=64"]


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


def test_a_seed_whose_process_dies_or_raises_mid_run_is_reported_and_the_others_are_kept(tmp_path, cache):
    """Seed 2's worker is SIGKILLed once it has reported 100 of its 1,000 steps (in the middle of its run, not at
    start: the rest takes longer than the parent's poll, ``POLL_S``, at about 1 ms a step); a worker whose road
    overflows its 8 slots raises the twin's error some steps into its run. Each failure is reported with its
    cause, and the other seeds' results are kept."""
    from sumo_validate.evaluate import PROGRESS_EVERY
    spec = EvalSpec(config=str(DEFAULT_CONFIG), overrides=("traffic.max_vehicles=64",), policy="keep", duration=100.0,
                    settings=SumoSettings(cache_dir=cache))
    killed, reported = [], {}

    def kill_seed_2_mid_run(seed, steps):  # SIGKILL the seed-2 process this test started, by its pid
        reported[seed] = reported.get(seed, 0) + steps
        if seed == 2 and not killed:
            (proc,) = [p for p in multiprocessing.active_children() if p.name == f"{WORKER_NAME}2"]
            os.kill(proc.pid, signal.SIGKILL)
            killed.append(reported[2])

    results = run_seeds(spec, [1, 2], tmp_path / "killed", workers=2, show_progress=False,
                        on_progress=kill_seed_2_mid_run)
    assert killed == [PROGRESS_EVERY] and PROGRESS_EVERY < 1000  # killed early in its 1,000 steps
    assert results["finished"] == [1] and list(results["failed"]) == [2]
    assert "died" in results["failed"][2] and "-9" in results["failed"][2]
    on_disk = json.loads((tmp_path / "killed" / "results.json").read_text())
    assert on_disk["finished"] == [1] and on_disk["per_seed"][0]["seed"] == 1
    assert (tmp_path / "killed" / "seed_1.json").is_file() and not (tmp_path / "killed" / "seed_2.json").exists()

    crowded = EvalSpec(config=str(DEFAULT_CONFIG), overrides=("traffic.max_vehicles=8",), policy="keep", duration=20.0,
                       settings=SumoSettings(cache_dir=cache))
    results = run_seeds(crowded, [3], tmp_path / "raised", workers=1, show_progress=False)
    assert results["finished"] == [] and list(results["failed"]) == [3]
    error = results["failed"][3]
    assert "TwinError: more vehicles on the road than traffic.max_vehicles = 8 at step" in error, error
    assert int(error.split(" at step ")[1].split()[0]) > 10  # raised in the middle of the run, not at its start
    assert (tmp_path / "raised" / "seed_3.error.txt").is_file()


@pytest.fixture(scope="module")
def smoke_checkpoint(tmp_path_factory):
    """A checkpoint written by the trainer's own ``save`` of a freshly initialised smoke learner (untrained: the
    loading and scoring path is under test here, not the policy's quality)."""
    import jax
    from zmerge_jax.training import checkpoint
    from zmerge_jax.training.train import Trainer
    cfg = load_config(ROOT / "configs" / "smoke.yaml", ["train.num_envs=1", "train.eval_envs=1",
                                                         "train.buffer_size=1000", "train.batch_size=8"])
    out = tmp_path_factory.mktemp("runs") / "smoke"
    checkpoint.save(out, cfg, Trainer(cfg).init(jax.random.PRNGKey(0)))
    return out


def test_sumo_eval_of_a_smoke_checkpoint_end_to_end(smoke_checkpoint, tmp_path, cache, capsys):
    out = tmp_path / "eval"
    rc = main(["sumo-eval", "--checkpoint", str(smoke_checkpoint), "--seeds", "1", "--duration", "4",
               "--out", str(out), "--cache-dir", cache, "--json"])
    assert rc == 0, capsys.readouterr().err
    results = json.loads((out / "results.json").read_text())
    assert results["finished"] == [1] and results["spec"]["checkpoint"] == str(smoke_checkpoint)
    summary = json.loads((out / "seed_1.json").read_text())
    assert summary["method"] == "zmerge" and summary["agent_steps"] > 0 and summary["steps"] == 40
    assert summary["decision_ms_p50"] > 0 and (out / "seed_1_series.csv").is_file()
    # the twin's rows carry the AV comfort past the warm-up zone (metrics.comfort_counts), as the fast simulator's
    header = (out / "seed_1_series.csv").read_text().splitlines()[0].split(",")
    assert {"av_past_warmup_active", "av_past_warmup_above_acceptable", "av_past_warmup_jerk_sum"} <= set(header)
    assert "av_past_warmup_share_above_acceptable_pct" in summary and "av_past_warmup_mean_abs_jerk_mps3" in summary


def test_checkpoint_errors_are_clear(smoke_checkpoint, tmp_path, cache, capsys):
    from flax import serialization
    garbage = tmp_path / "not_a_checkpoint.msgpack"
    garbage.write_bytes(b"\x00 definitely not a checkpoint")
    common = ["--seeds", "1", "--duration", "1", "--cache-dir", cache, "--out", str(tmp_path / "o")]
    assert main(["sumo-eval", "--checkpoint", str(garbage), *common]) == 2
    assert f"cannot use checkpoint {garbage}" in capsys.readouterr().err
    assert main(["sumo-eval", "--checkpoint", str(tmp_path / "missing"), *common]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    # another observation layout: the trainer's check, reported by sumo-eval
    payload = serialization.msgpack_restore((smoke_checkpoint / "policy.msgpack").read_bytes())
    meta = json.loads(payload["meta"])
    meta["obs_layout"], meta["obs_dim"] = "an-older-layout-40", 40
    payload["meta"] = json.dumps(meta)
    other = tmp_path / "other_layout.msgpack"
    other.write_bytes(serialization.msgpack_serialize(payload))
    assert main(["sumo-eval", "--checkpoint", str(other), *common]) == 2
    assert "observation layout 'an-older-layout-40'" in capsys.readouterr().err
    # another method: a checkpoint is scored as what it was trained for
    assert main(["sumo-eval", "--checkpoint", str(smoke_checkpoint), "--set", "env.method=baseline1", *common]) == 2
    assert "holds a 'zmerge' policy" in capsys.readouterr().err
    assert main(["sumo-eval", "--checkpoint", str(smoke_checkpoint), "--config", str(DEFAULT_CONFIG), *common]) == 2
    assert "a checkpoint carries its own config" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_backend_without_ray_says_what_to_install(tmp_path, cache, capsys):
    rc = main(["sumo-eval", "--policy", "keep", "--config", str(DEFAULT_CONFIG), "--seeds", "1", "--duration", "1",
               "--backend", "ray", "--cache-dir", cache, "--out", str(tmp_path / "o"), *SMALL])
    assert rc == 2 and "pip install -e '.[ray]'" in capsys.readouterr().err


PIN_CHILD = """
import os, sys
import sumo_validate.evaluate as ev
core = ev.pin_to_core(int(sys.argv[1]))
print(core, sorted(os.sched_getaffinity(0)))
import jax
jax.numpy.ones(1).block_until_ready()
os.sched_setaffinity(0, set(range(os.cpu_count())))
print(ev.pin_to_core(0))
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_a_seed_process_is_pinned_to_one_core_only_before_jax_starts():
    import subprocess
    import sys

    allowed = sorted(os.sched_getaffinity(0))
    out = subprocess.run([sys.executable, "-c", PIN_CHILD, "1"], cwd=ROOT, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}).stdout.split("\n")
    core = allowed[1 % len(allowed)]
    assert out[0] == f"{core} [{core}]"   # the second core it may use, and only that one
    assert out[1] == "None"               # JAX's threads exist: nothing is pinned


def test_concurrent_workers_get_cores_of_their_own_also_across_run_seeds_calls():
    from sumo_validate.evaluate import _give_core, _take_core

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    taken = [_take_core() for _ in range(cores + 1)]  # e.g. zmerge reproduce's unit threads, one worker each
    try:
        assert sorted(taken[:cores]) == list(range(cores)) and taken[cores] == 0  # then shared, lowest first
    finally:
        for core in taken:
            _give_core(core)
    assert _take_core() == 0
    _give_core(0)
