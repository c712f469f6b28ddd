"""At the default demand with PR 0 the segment congests and ramp vehicles queue; at low demand it flows."""
import jax
import jax.numpy as jnp
import numpy as np

from zmerge_jax.metrics import summarize
from zmerge_jax.rollout import rollout

ENVS, STEPS = 4, 3000


def summary(sim, params, seed):
    final, metrics = rollout(sim, jax.random.PRNGKey(seed), params, ENVS, STEPS)
    series = {k: np.asarray(v).sum(0) for k, v in metrics.items()}
    summ = summarize(series, ENVS, STEPS, 0.1)
    # The per-step counter increments add up to the final counters (nothing is lost between steps).
    assert summ["collisions"] == float(np.sum(np.asarray(final.counters.collided)))
    assert np.isclose(summ["inflow_veh_per_h"] * summ["simulated_hours"], float(np.sum(np.asarray(final.counters.inserted))))
    return summ, series


def test_default_demand_congests_and_the_ramp_queues(full):
    sim, params, _ = full
    heavy, heavy_series = summary(sim, params, 0)
    light_params = params.replace(traffic=params.traffic.replace(mainline_flow=jnp.float32(600.0),
                                                                 ramp_flow=jnp.float32(200.0)))
    light, _ = summary(sim, light_params, 0)

    # Light traffic flows freely: every arrival is inserted, ramp vehicles merge without stopping.
    assert light["backlog_final_mean"] < 2
    assert light["ramp_success_rate_pct"] > 90
    assert light["queue_premerge_mean"] < 0.05 and light["queue_ramp_mean"] < 0.05
    assert light["queue_accel_lane_mean"] < 0.5
    assert light["average_speed_mps"] > 22
    # The paper's demand exceeds what the merge can carry: a growing backlog, slower traffic, queues on the
    # mainline before the merge and on the ramp, and more ramp vehicles that have to stop.
    assert heavy["backlog_final_mean"] > 50
    assert heavy["average_speed_mps"] < 0.6 * light["average_speed_mps"]
    assert heavy["queue_premerge_mean"] > 0.5
    assert heavy["queue_ramp_mean"] > light["queue_ramp_mean"] + 0.02
    assert heavy["ramp_success_rate_pct"] < light["ramp_success_rate_pct"]
    # Both demands arrive in full (inserted + still waiting, to Poisson noise: 467 and 2700 expected arrivals, sd
    # 4.6 % and 1.9 %); light traffic leaves as it arrives (all but the few vehicles on the road at the end),
    # while the merge passes well under 60 % of the heavy demand, yet more than at light demand.
    per_env_hours = STEPS * 0.1 / 3600
    for s, demand, tolerance in ((light, 2 * 600 + 200, 0.2), (heavy, 2 * 3600 + 900, 0.06)):
        arrived = s["inflow_veh_per_h"] + s["backlog_final_mean"] / per_env_hours
        assert (1 - tolerance) * demand < arrived < (1 + tolerance) * demand, (arrived, demand)
    assert light["outflow_veh_per_h"] > 0.9 * light["inflow_veh_per_h"]
    assert light["outflow_veh_per_h"] < heavy["outflow_veh_per_h"] < 0.6 * (2 * 3600 + 900)
    assert heavy["slot_starved"] == 0 and light["slot_starved"] == 0  # 128 slots hold even the jam
    # Speed falls as the segment fills: the last minute is slower than the first.
    speed = heavy_series["speed_sum"] / np.maximum(heavy_series["active"], 1)
    assert speed[-600:].mean() < speed[:600].mean()
    assert heavy["collisions"] == 0 and light["collisions"] == 0
