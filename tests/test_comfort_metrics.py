"""Comfort figures (``metrics.step_metrics`` / ``summarize``), of every vehicle and of the AVs past the warm-up zone,
on a hand-built step whose shares and jerk are counted by hand (thresholds 1.47 and 2.12 m/s^2, dt 0.1 s,
warm-up zone 0..50 m: configs/default.yaml)."""
import jax.numpy as jnp
import numpy as np
import pytest

from zmerge_jax.metrics import AV_PAST_WARMUP, step_metrics, summarize
from zmerge_jax.types import StepEvents

# x (m), is AV, accel before, accel now (m/s^2); all on lane 1, present in both steps
VEHICLES = [
    (30.0, True, 0.0, 3.0),    # AV in the warm-up zone: all-vehicle figures only
    (50.0, True, 0.0, 3.0),    # AV at the end of the warm-up zone (x = warmup_end): not past it
    (120.0, True, 0.5, 2.5),   # AV past it: above both thresholds, |jerk| 20
    (200.0, True, 1.8, 1.8),   # AV past it: above 1.47 only, |jerk| 0
    (250.0, True, 0.0, 0.2),   # AV past it: below both, |jerk| 2
    (150.0, False, 0.0, -3.0),  # HV past it: all-vehicle figures only, |jerk| 30
]


def test_comfort_of_avs_past_the_warm_up_zone_by_hand(small, quiet_params):
    sim, _, _ = small
    m = quiet_params.metrics
    assert (float(m.comfort_accel), float(m.acceptable_accel)) == pytest.approx((1.47, 2.12))
    assert float(quiet_params.road.warmup_end) == 50.0 and float(quiet_params.sim.step_length) == pytest.approx(0.1)
    x, av, a0, a1 = (np.array(c) for c in zip(*VEHICLES))
    lanes, v = np.ones(len(x), np.int32), np.full(len(x), 20.0)
    prev = sim.state_from_arrays(quiet_params, x, v, lanes, is_av=av, accel=a0)
    state = sim.state_from_arrays(quiet_params, x, v, lanes, is_av=av, accel=a1)
    z = jnp.zeros(sim.num_slots, bool)
    events = StepEvents(exited=z, collided=z, merged=z, merge_success=z, lane_change=z.astype(jnp.int32),
                        inserted=z, arrivals=jnp.zeros(sim.num_lanes, jnp.int32))
    out = step_metrics(quiet_params, prev, state, events, sim.num_lanes)
    s = summarize({k: np.asarray(val)[None] for k, val in out.items()}, 1, 1, 0.1)

    assert s["share_above_comfort_pct"] == pytest.approx(100.0 * 5 / 6)
    assert s["share_above_acceptable_pct"] == pytest.approx(100.0 * 4 / 6)
    assert s["mean_abs_jerk_mps3"] == pytest.approx((30 + 30 + 20 + 0 + 2 + 30) / 6, rel=1e-5)
    assert int(out[AV_PAST_WARMUP + "active"]) == 3
    assert s[AV_PAST_WARMUP + "share_above_comfort_pct"] == pytest.approx(100.0 * 2 / 3)
    assert s[AV_PAST_WARMUP + "share_above_acceptable_pct"] == pytest.approx(100.0 / 3)
    assert s[AV_PAST_WARMUP + "mean_abs_jerk_mps3"] == pytest.approx((20 + 0 + 2) / 3, rel=1e-5)

    # a vehicle inserted in this step has no jerk; with no AV past the zone the AV figures are undefined
    inserted = z.at[2].set(True)
    out = step_metrics(quiet_params, prev, state, events.replace(inserted=inserted), sim.num_lanes)
    s = summarize({k: np.asarray(val)[None] for k, val in out.items()}, 1, 1, 0.1)
    assert s[AV_PAST_WARMUP + "mean_abs_jerk_mps3"] == pytest.approx((0 + 2) / 2, rel=1e-5)
    hv = sim.state_from_arrays(quiet_params, x, v, lanes, is_av=np.zeros(len(x), bool), accel=a1)
    s = summarize({k: np.asarray(val)[None] for k, val in step_metrics(quiet_params, prev, hv, events,
                                                                        sim.num_lanes).items()}, 1, 1, 0.1)
    assert np.isnan(s[AV_PAST_WARMUP + "share_above_acceptable_pct"])
    assert np.isnan(s[AV_PAST_WARMUP + "mean_abs_jerk_mps3"])
