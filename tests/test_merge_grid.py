"""The demand grid's own helpers (sumo_validate.merge_grid): per-road series and the flowing / broken split."""
import jax
import numpy as np
import pytest

from sumo_validate.merge_grid import FLOWING_SPEED, regimes
from zmerge_jax.calibration import simulate, stack


def test_per_road_series_sum_to_the_group_series(small):
    sim, params, _ = small
    groups = stack([params, params.replace(traffic=params.traffic.replace(ramp_flow=params.traffic.ramp_flow * 2))])
    key = jax.random.PRNGKey(5)
    summed = jax.device_get(simulate(sim, groups, key, 2, 40))
    roads = jax.device_get(simulate(sim, groups, key, 2, 40, per_road=True))
    assert roads["merge_bins"].shape[:3] == (2, 2, 40)
    assert float(np.asarray(roads["active"]).sum()) > 0
    for k, v in summed.items():
        np.testing.assert_allclose(np.asarray(roads[k], np.float64).sum(axis=1), v, rtol=1e-5, atol=1e-4, err_msg=k)


def test_regimes_split_runs_at_the_flowing_speed():
    seeds = [dict(average_speed_mps=s, ramp_success_rate_pct=r, merge_x_mean_m=x)
             for s, r, x in [(9.0, 20.0, 280.0), (FLOWING_SPEED, 100.0, 210.0), (19.0, 90.0, 220.0), (8.0, 30.0, 290.0)]]
    fast = dict(per_road=dict(average_speed_mps=[18.0, 10.0, 10.0], ramp_success_rate_pct=[70.0, 30.0, 40.0],
                              merge_x_mean_m=[250.0, 270.0, float("nan")]))
    [row] = regimes({"c": dict(per_seed=seeds)}, {"c": fast})
    assert row["sumo"]["flowing_share"] == 0.5 and row["sumo"]["n"] == 4
    assert row["sumo"]["success_flowing"] == pytest.approx(95.0) and row["sumo"]["success_broken"] == pytest.approx(25.0)
    assert row["fast"]["flowing_share"] == pytest.approx(1 / 3)
    assert row["fast"]["merge_x_broken"] == pytest.approx(270.0)  # a road without merges is left out


def test_calibration_loss_over_cells_is_calibrate_s_loss_against_the_seed_means():
    from sumo_validate.merge_grid import calibration_loss
    from tests.conftest import DEFAULT_CONFIG
    from zmerge_jax.config import load_config

    c = load_config(DEFAULT_CONFIG).calibrate
    seeds = [{m: 1.0 + i for m in c.metrics} for i in range(3)]          # seed means 2.0 for every metric
    sumo = {"a": dict(per_seed=seeds), "b": dict(per_seed=seeds)}
    exact = {"a": {m: 2.0 for m in c.metrics}, "b": {m: 2.0 for m in c.metrics}}
    cfg = load_config(DEFAULT_CONFIG)
    assert calibration_loss(sumo, exact, cfg) == 0.0
    off = {"a": dict(exact["a"], **{c.metrics[0]: 2.0 + 2 * c.tolerances[0]}), "b": exact["b"]}
    assert calibration_loss(sumo, off, cfg) == pytest.approx(4.0 / (2 * len(c.metrics)))  # one term of 2 tolerances
