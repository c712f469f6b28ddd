"""Merger-by-merger records from trajectories (sumo_validate.merge_events), on hand-made and simulated runs."""
import math

import jax
import numpy as np

from sumo_validate.merge_events import (FAST_LANE1, STUCK_QUEUE, Geometry, cell_stats, first_stopper, flow_phase,
                                        markdown, merger_records, queue_record, run_record, vehicle_spans)
from zmerge_jax.calibration import simulate, stack
from zmerge_jax.rollout import Trajectory

GEO = Geometry(merge_start=200.0, length=5.0, stop_speed=0.1, step_length=0.1, accel_lane_end=300.0, ramp_start=100.0,
               queue_speed=2.0)


def test_a_refilled_slot_starts_a_new_vehicle():
    active = np.array([[1, 0], [1, 1], [0, 1], [1, 1]], bool)
    x = np.array([[310.0, 0.0], [319.0, 5.0], [0.0, 6.0], [2.0, 1.0]])  # slot 1 refilled in place at step 3
    assert vehicle_spans(active, x) == [(0, 0, 2), (0, 3, 4), (1, 1, 3), (1, 3, 4)]


def test_a_merger_that_stops_then_merges_into_the_lane1_gap_it_met():
    # slot 0: ramp vehicle reaching the MP at step 1, stopping at step 3, merging at step 5;
    # slots 1 and 2: its lane-1 follower and leader; slot 3: a vehicle on lane 2 (not counted)
    T = 6
    x = np.zeros((T, 4))
    x[:, 0] = [195.0, 200.5, 201.0, 201.0, 201.0, 203.0]
    x[:, 1] = np.linspace(180.0, 190.0, T)
    x[:, 2] = np.linspace(230.0, 240.0, T)
    x[:, 3] = np.linspace(199.0, 209.0, T)
    v = np.full((T, 4), 20.0)
    v[:, 0] = [10.0, 5.0, 1.0, 0.05, 0.0, 2.0]
    lane = np.tile([0, 1, 1, 2], (T, 1))
    lane[5, 0] = 1
    rec = merger_records(Trajectory(x, v, lane, np.ones((T, 4), bool)), GEO)
    assert rec["t_mp"].tolist() == [0.2]
    assert rec["gap"][0] == 232.0 - 5.0 - 182.0 and rec["follower_v"][0] == 20.0
    assert rec["v_mp"][0] == 5.0 and math.isclose(rec["phase"][0], (200.5 - 182.0) / (232.0 - 182.0))
    assert rec["stopped"].tolist() == [True] and math.isclose(rec["t_stop"][0], 0.4) and rec["x_stop"][0] == 201.0
    assert rec["merged"].tolist() == [True] and math.isclose(rec["t_merge"][0], 0.6) and rec["x_merge"][0] == 203.0
    # it gets in from standing (0 m/s the step before) 203 - 5 - 190 m ahead of its lane-1 follower
    assert rec["v_before_merge"][0] == 0.0 and rec["merge_back_gap"][0] == 8.0 and rec["merge_follower_v"][0] == 20.0
    run = run_record(Trajectory(x, v, lane, np.ones((T, 4), bool)), GEO)
    assert math.isclose(run["first_stop"], 0.4)
    assert flow_phase(run)["t_mp"].size == 1  # it reached the MP before its own stop
    first = first_stopper(run)
    assert first["x_stop"] == 201.0 and first["gap"] == 45.0
    stats = cell_stats([run], duration=T * GEO.step_length)
    standing = stats["standing"]
    assert (standing["stoppers"], standing["merged"], standing["still_there"]) == (1, 1, 0)
    assert math.isclose(standing["wait_q"][50], 0.2) and math.isclose(standing["standing_s_per_run"], 0.2)
    assert standing["back_gap_median"] == 8.0 and standing["v_before_q"][50] == 0.0
    never = dict(run, mergers=dict(run["mergers"], merged=np.array([False]), t_merge=np.array([math.nan])))
    assert math.isclose(cell_stats([never], duration=1.0)["standing"]["standing_s_per_run"], 1.0 - 0.4)
    assert stats["first_stopper"]["runs"] == 1 and stats["first_stopper"]["to_stop_median"] == 0.4 - 0.2
    assert [c["mergers"] for c in stats["per_phase"]] == [0, 0, 0]  # a 45 m gap is not ample (AMPLE_GAP)
    wide = dict(run, mergers=dict(run["mergers"], gap=np.array([60.0])))
    assert [(c["mergers"], c["stopped"]) for c in cell_stats([wide])["per_phase"]] == [(0, 0), (1, 1), (0, 0)]


def test_the_stuck_state_is_a_standing_queue_beside_a_fast_lane1():
    # 4 vehicles standing at the dead end, one lane-1 vehicle passing at FAST_LANE1; the last of the queue
    # merges at step 2 (the queue falls below STUCK_QUEUE there), one vehicle stands on the on-ramp
    assert STUCK_QUEUE == 4
    T = 3
    x = np.zeros((T, 6))
    x[:, :4] = [300.0, 292.5, 285.0, 277.5]
    x[:, 4] = 250.0 + FAST_LANE1 * 0.1 * np.arange(T)
    x[:, 5] = 150.0
    v = np.zeros((T, 6))
    v[:, 4] = FAST_LANE1
    lane = np.tile([0, 0, 0, 0, 1, 0], (T, 1))
    lane[2, 3] = 1
    q = queue_record(Trajectory(x, v, lane, np.ones((T, 6), bool)), GEO)
    assert math.isclose(q["accel"], (4 + 4 + 3) / 3) and q["ramp"] == 1.0
    assert math.isclose(q["stuck_s"], 0.2) and q["stuck_merges"] == 0
    v[:, 4] = FAST_LANE1 - 1.0
    assert queue_record(Trajectory(x, v, lane, np.ones((T, 6), bool)), GEO)["stuck_s"] == 0.0


def test_merges_counted_from_the_fast_trajectory_equal_the_simulators_merge_events(small, default_cfg):
    sim, params, _ = small
    geo = Geometry.from_config(default_cfg)
    params = params.replace(traffic=params.traffic.replace(ramp_flow=params.traffic.ramp_flow * 2))
    metrics, traj = jax.device_get(simulate(sim, stack([params]), jax.random.PRNGKey(3), 2, 500, record=True))
    assert np.asarray(traj.x).shape == (1, 2, 500, sim.num_slots)
    runs = [run_record(Trajectory(*(np.asarray(getattr(traj, f))[0, e] for f in ("x", "v", "lane", "active"))),
                       geo) for e in range(2)]
    # the queues counted from the trajectory are the simulator's own metric (zmerge_jax.metrics.queue_lengths)
    accel_mean = np.asarray(metrics["queue_accel"])[0].mean(axis=-1)
    assert np.allclose([r["queues"]["accel"] for r in runs], accel_mean)
    merged = sum(int(r["mergers"]["merged"].sum()) for r in runs)
    assert merged > 0
    assert merged == int(np.asarray(metrics["merges"]).sum())
    stats = cell_stats(runs)
    assert stats["runs"] == 2 and sum(b["mergers"] for b in stats["per_bin"]) == stats["flow_mergers"]
    text = markdown({"cell": {"sumo": stats, "fast": stats}})
    assert "merger speed at MP" in text and "standing s per run" in text
