"""Calibration of the fast simulator to SUMO: the shared merge statistics, the loss, the surrogate scales,
the batched runner and the whole ``zmerge calibrate`` on tiny settings against real SUMO."""
import json
import math
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zmerge_jax.calibration import FastRunner, loss, scale_bounds, scaled_params, search, simulate, stack
from zmerge_jax.config import ConfigError, load_config
from zmerge_jax.metrics import merge_stats, traffic_summary
from zmerge_jax.types import StepEvents, make_params
from tests.conftest import DEFAULT_CONFIG, ROOT

TINY = ["calibrate.envs=2", "calibrate.duration=20", "calibrate.population=4", "calibrate.elites=2",
        "calibrate.iterations=1", "calibrate.fit_demands=[1.0]", "calibrate.validate_demands=[0.5]",
        "calibrate.fit_seeds=[1]", "calibrate.validate_seeds=[2]", "traffic.max_vehicles=64"]


def test_merge_stats_bins_and_sum(small, quiet_params):
    sim, _, _ = small
    # three vehicles on lane 1 at x = 205, 250 and 299.9; the first and last merged in this step
    state = sim.state_from_arrays(quiet_params, np.array([205.0, 250.0, 299.9]), np.array([10.0, 10.0, 10.0]),
                                  np.array([1, 1, 1]))
    merged = jnp.zeros(sim.num_slots, bool).at[0].set(True).at[2].set(True)
    z = jnp.zeros(sim.num_slots, bool)
    events = StepEvents(exited=z, collided=z, merged=merged, merge_success=merged, lane_change=merged.astype(jnp.int32),
                        inserted=z, arrivals=jnp.zeros(sim.num_lanes, jnp.int32))
    out = merge_stats(quiet_params, state, events, num_bins=10)  # 10 m bins over [200, 300]
    np.testing.assert_array_equal(out["merge_bins"], [1, 0, 0, 0, 0, 0, 0, 0, 0, 1])
    assert float(out["merge_x_sum"]) == pytest.approx(505.0 - 0.1, abs=1e-3)


def test_traffic_summary_merge_figures():
    t = 4
    series = {k: np.zeros(t) for k in ("active", "speed_sum", "av_speed_sum", "av_active", "queue_accel",
                                       "queue_premerge", "queue_ramp", "backlog", "abs_accel_sum", "above_comfort",
                                       "above_acceptable", "jerk_sum", "jerk_count")}
    series.update({f"count_{k}": np.zeros(t) for k in ("ramp_success", "ramp_failed", "collided", "av_collided",
                                                        "av_inserted", "ramp_inserted", "exited", "inserted",
                                                        "lane_changes")})
    series["merge_bins"] = np.array([[1, 0], [0, 0], [1, 2], [0, 0]])
    series["merge_x_sum"] = np.array([210.0, 0.0, 690.0, 0.0])
    out = traffic_summary(series, 1, t, 0.1)
    assert out["merges"] == 4 and out["merge_x_mean_m"] == pytest.approx(225.0)
    assert out["merge_share"] == [0.5, 0.5]
    series["merge_bins"] = np.zeros((t, 2))
    assert math.isnan(traffic_summary(series, 1, t, 0.1)["merge_x_mean_m"])


def test_loss_by_hand():
    sumo = {1.0: dict(a=10.0, b=1.0), 0.5: dict(a=20.0, b=math.nan)}
    fast = {1.0: dict(a=11.0, b=3.0), 0.5: dict(a=18.0, b=5.0)}
    # (1/1)^2, (2/2)^2, (2/1)^2; b at 0.5 is skipped (SUMO undefined)
    assert loss(fast, sumo, ("a", "b"), (1.0, 2.0)) == pytest.approx((1 + 1 + 4) / 3)
    fast[1.0]["b"] = math.nan  # only the fast simulator undefined: 100
    assert loss(fast, sumo, ("a", "b"), (1.0, 2.0)) == pytest.approx((1 + 100 + 4) / 3)


def test_surrogate_scales_reach_the_fast_simulator_only(default_cfg):
    from sumo_validate.network import vtype_attributes

    cfg = load_config(DEFAULT_CONFIG, ["surrogate.params=[lc_assertive,lc_speed_gain]", "surrogate.scales=[0.5,2]"])
    d = make_params(cfg).driver
    assert float(d.lc_assertive) == pytest.approx(0.5) and float(d.lc_speed_gain) == pytest.approx(2.0)
    assert float(d.tau) == pytest.approx(default_cfg.driver.tau)
    assert vtype_attributes(cfg) == vtype_attributes(default_cfg)  # SUMO's drivers are the same
    lo, hi = scale_bounds(cfg)
    names = list(cfg.calibrate.params)
    assert hi[names.index("lc_cooperative")] == pytest.approx(1.0)  # lc_cooperative <= 1
    assert hi[names.index("lc_assertive")] == pytest.approx(cfg.calibrate.scale_max)


@pytest.mark.parametrize("overrides, message", [
    (["surrogate.params=[lc_assertive]", "surrogate.scales=[]"], "needs one factor per entry"),
    (["surrogate.params=[lc_assertive]", "surrogate.scales=[-1]"], "must be a number > 0"),
    (["surrogate.params=[wheels]", "surrogate.scales=[1]"], "'wheels' is not a driver parameter"),
    (["surrogate.params=[lc_cooperative]", "surrogate.scales=[3]"], "lc_cooperative = 3.0 is out of range"),
    (["calibrate.elites=40"], "calibrate.elites (40) must be <= calibrate.population"),
    (["calibrate.tolerances=[1]"], "calibrate.tolerances needs one entry per metric"),
    (["calibrate.validate_seeds=[1]"], "must differ from calibrate.fit_seeds"),
    (["calibrate.fit_demands=[0]"], "calibrate.fit_demands[0] = 0 must be a number > 0"),
])
def test_config_errors(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        load_config(DEFAULT_CONFIG, overrides)


def test_simulate_groups_share_roads_and_trace_once(small):
    sim, params, _ = small
    run = jax.jit(chex.assert_max_traces(lambda p, k: simulate.__wrapped__(sim, p, k, 2, 30), n=1))
    other = scaled_params(params, ("lc_assertive",), jnp.array([0.3]))
    out = run(stack([params, other, params]), jax.random.PRNGKey(3))
    for k, v in out.items():
        np.testing.assert_array_equal(v[0], v[2], err_msg=k)  # same params, same roads: the same traffic
    assert out["active"].shape == (3, 30) and out["merge_bins"].shape[:2] == (3, 30)
    run(stack([other, other, params]), jax.random.PRNGKey(4))  # new values, same shapes: no retrace


def test_search_brings_displaced_scales_back(default_cfg):
    """Targets made by the fast simulator itself with ``tau`` scaled by 2 on the search's own roads: the search
    starts at the identity (loss far from 0) and must find a scale near 2 and cut the loss by at least 4x."""
    cfg = load_config(DEFAULT_CONFIG, TINY + ["calibrate.params=[tau]", "calibrate.population=8",
                                              "calibrate.elites=3", "calibrate.iterations=2"])
    c = cfg.calibrate
    true_scale = 2.0
    targets = FastRunner(cfg, c.fit_demands, c.envs, c.duration, c.seed).run([np.array([true_scale])])[0]
    result = search(cfg, targets, progress=False)
    assert result["identity_loss"] > 1.0  # displaced: the uncalibrated simulator misses the targets
    assert result["best_loss"] < 0.25 * result["identity_loss"], result
    assert abs(math.log(result["best_scales"][0] / true_scale)) < 0.5 * math.log(true_scale), result["best_scales"]
    assert len(result["history"]) == c.iterations


def test_zmerge_calibrate_end_to_end(tmp_path):
    """The whole command on tiny settings, against real SUMO."""
    out = tmp_path / "cal"
    written = tmp_path / "calibrated.yaml"
    args = [sys.executable, "-m", "zmerge_jax.cli", "calibrate", "--out", str(out), "--write-config", str(written),
            "--no-progress", "--workers", "1"] + [a for o in TINY for a in ("--set", o)]
    proc = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "fitted surrogate scales" in proc.stdout and "check loss, new demands" in proc.stdout
    report = json.loads((out / "calibration.json").read_text())
    # the search lowered the fit loss below the uncalibrated one (round 0's identity) against SUMO's targets
    assert report["search"]["best_loss"] < report["search"]["identity_loss"], report["search"]
    # the check scores the fitted scales on SUMO seeds and fast roads the fit never used: "after" is the calibrated
    # simulator's own loss there, not a copy of "before" (whether it is lower is the data's, not the code's: on the
    # lc2013 model of 2026-12-20 the full-size fit does not hold at the fitting levels, docs/sim2sim.md section 4). On
    # these tiny roads (2 roads x 20 s) the fitted scales can leave one level's runs unchanged (6.13's model: "after"
    # equal to "before" to the digit at the new demand), so a copy is told apart by the levels together
    losses = report["check"]["losses"]
    for level, check in losses.items():
        assert math.isfinite(check["before"]) and math.isfinite(check["after"]), (level, check)
    assert any(check["after"] != check["before"] for check in losses.values()), losses
    assert report["check"]["demands"] == [1.0, 0.5] and report["check"]["seeds"] == [2]
    assert {r["demand"] for r in report["check"]["rows"]} == {1.0, 0.5}
    assert set(report["check"]["losses"]) == {"fit demands", "new demands"}
    seed_dir = out / "sumo_check" / "demand_1_pr_0"
    assert (seed_dir / "seed_2_trajectory.npz").is_file()
    header = (seed_dir / "seed_2_series.csv").read_text().splitlines()[0]
    assert "merge_bin_0" in header and "merge_x_sum" in header
    from zmerge_jax.calibration import calibrated_config
    fitted = calibrated_config(written)
    assert fitted.surrogate.params == tuple(report["search"]["params"])
    assert list(fitted.surrogate.scales) == pytest.approx(report["search"]["best_scales"], rel=1e-3)
    bad = subprocess.run([sys.executable, "-m", "zmerge_jax.cli", "calibrate", "--set", "calibrate.elites=99"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and "calibrate.elites (99)" in bad.stderr


def test_transfer_scores_are_kept_and_reused_only_for_the_same_policy_and_code(tmp_path):
    import hashlib

    from zmerge_jax.apps.score_cache import source_sha256
    from zmerge_jax.apps.transfer import transfer_scores

    run = tmp_path / "run"
    run.mkdir()
    (run / "policy.msgpack").write_bytes(b"policy bytes")
    out = tmp_path / "scores"
    out.mkdir()
    base = dict(policy_sha256=hashlib.sha256(b"policy bytes").hexdigest(), code_sha256=source_sha256(), duration=10.0)
    kept = {"fast:fast": dict(basis=dict(base, overrides=[], episodes=2), score={"ramp_success_rate_pct": 50.0}),
            "sumo": dict(basis=dict(base, seeds=[1], overrides=[]), score=dict(mean={"x": 1.0}, std={"x": 0.0}))}
    (out / "transfer.json").write_text(json.dumps(kept))
    got = transfer_scores(run, {"fast": ()}, [1], 10.0, out, 2)
    assert got["fast"] == {"fast": {"ramp_success_rate_pct": 50.0}} and got["sumo"]["mean"] == {"x": 1.0}
    # scored by other code (a model changed since): scored again (and this is no checkpoint, so that raises)
    stale = {k: dict(v, basis=dict(v["basis"], code_sha256="0" * 64)) for k, v in kept.items()}
    (out / "transfer.json").write_text(json.dumps(stale))
    with pytest.raises(Exception):
        transfer_scores(run, {"fast": ()}, [1], 10.0, out, 2)
    (out / "transfer.json").write_text(json.dumps(kept))
    (run / "policy.msgpack").write_bytes(b"another policy")  # retrained: scored again
    with pytest.raises(Exception):
        transfer_scores(run, {"fast": ()}, [1], 10.0, out, 2)


def test_the_source_hash_follows_the_code(tmp_path):
    from zmerge_jax.apps.score_cache import source_sha256

    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    first = source_sha256(tmp_path, ("pkg",))
    assert source_sha256(tmp_path, ("pkg",)) == first
    (tmp_path / "pkg" / "a.py").write_text("x = 2\n")
    assert source_sha256(tmp_path, ("pkg",)) != first
