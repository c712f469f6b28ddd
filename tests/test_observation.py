"""The 42-number AV observation (``zmerge_jax/v2x.py``), every entry worked out by hand.

Default scenario numbers used below (configs/default.yaml):
speed_limit 32, emergency_decel 9, 3 lanes (lane / 2), merge_start (MP) 200, warmup_end 50,
accel_lane_end 300, ramp_start 100, vehicle length 5 + min_gap 2.5 = 7.5 m per vehicle,
v2v_range 100, v2x_range 500, time_scale 10, min_speed_for_time 1, queue_speed 2.

Zone lengths x lanes: pre-merging 150 m x 2 mainline lanes = 300; merging 100 m x 3 lanes = 300;
ramp 100 m x 1 lane = 100; acceleration lane 100 m.

Layout: 0-7 RSU (pre v, pre k, merge v, merge k, ramp v, ramp k, accel-lane queue, pre-merge queue),
8-11 ego (v, a, lane, time to MP), then 6 x (v, a, lane, time to MP, distance) for the own-lane
leader, own-lane follower, left leader, left follower, right leader, right follower.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zmerge_jax import v2x
from zmerge_jax.dynamics.neighbours import sort_keys

ATOL = 1e-5
MISSING_LEADER = [0.0, 0.0, -1.0, 0.0, 1.0]
MISSING_FOLLOWER = [0.0, 0.0, -1.0, 0.0, -1.0]
BLOCKS = [("RSU", slice(0, 8)), ("ego", slice(8, 12)),
          ("own-lane leader", slice(12, 17)), ("own-lane follower", slice(17, 22)),
          ("left leader", slice(22, 27)), ("left follower", slice(27, 32)),
          ("right leader", slice(32, 37)), ("right follower", slice(37, 42))]


def clip(t):
    return min(max(t, -1.0), 1.0)


@pytest.fixture(scope="module")
def observe_fn(small):
    """Jitted ``observe`` (one compile for all 32-slot states of this module)."""
    sim, _, _ = small
    layout = sim.layout

    @jax.jit
    def visible(params, veh, keys):
        rsu = jnp.broadcast_to(v2x.rsu_numbers(params, veh, sim.num_lanes), (sim.num_slots, 8))
        return v2x.observe(params, layout, veh, keys, rsu, rsu_visible=True), rsu

    @jax.jit
    def hidden(params, veh, keys):
        rsu = jnp.broadcast_to(v2x.rsu_numbers(params, veh, sim.num_lanes), (sim.num_slots, 8))
        return v2x.observe(params, layout, veh, keys, rsu, rsu_visible=False)

    def run(params, state, rsu_visible=True):
        fn = visible if rsu_visible else hidden
        out = fn(params, state.vehicles, state.sorted_keys)
        if rsu_visible:
            obs, rsu = out
            return np.asarray(obs), np.asarray(rsu)[0]
        return np.asarray(out)

    return run


def build(small, params, rows):
    """State from rows (lane, x, v, accel) in slots 0.. (the rest inactive)."""
    sim, _, _ = small
    lane, x, v, a = zip(*rows)
    return sim.state_from_arrays(params, x=list(x), v=list(v), lane=list(lane), accel=list(a),
                                 is_av=[True] * len(rows))


def check_row(obs_row, expected, where):
    expected = np.asarray(expected, np.float64)
    assert obs_row.shape == (42,) and expected.shape == (42,), where
    for name, sl in BLOCKS:
        np.testing.assert_allclose(obs_row[sl], expected[sl], atol=ATOL, rtol=0,
                                   err_msg=f"{where}: block '{name}' (entries {sl.start}-{sl.stop - 1})")


def check_inactive_zero(obs, k):
    np.testing.assert_allclose(obs[k:], 0.0, atol=0, err_msg="inactive slots must read all zeros")


# --------------------------------------------------------------------------------------------------
# 1. Ramp AV with two mainline (left) neighbours, nothing on its own lane.
# --------------------------------------------------------------------------------------------------
RAMP_ROWS = [
    (0, 150.0, 20.0, -1.0),   # 0: the ramp AV
    (1, 190.0, 25.0, 0.5),    # 1: A, lane 1, 40 m ahead -> left leader
    (1, 120.0, 28.0, -0.3),   # 2: B, lane 1, 30 m behind -> left follower
    (2, 170.0, 10.0, 0.0),    # 3: C, lane 2 (not a neighbour of lane 0), pre zone, fast
    (2, 185.0, 1.5, -2.0),    # 4: D, lane 2, pre zone, slow (queue)
    (2, 195.0, 0.5, -12.0),   # 5: E, lane 2, pre zone, slow (queue)
    (1, 250.0, 30.0, 0.0),    # 6: F, lane 1, merging zone, 100 m ahead of A (not nearest)
    (2, 40.0, 30.0, 0.0),     # 7: G, lane 2, warm-up zone (in no zone)
]


def ramp_rsu():
    # pre zone (lanes >= 1, 50 <= x < 200): A, B, C, D, E (G at 40 is in the warm-up)
    pre_v = (25 + 28 + 10 + 1.5 + 0.5) / 5 / 32
    pre_k = 5 * (5 + 2.5) / (150 * 2)
    # merging zone (200 <= x <= 300, any lane): F
    mer_v = 30 / 32
    mer_k = 1 * (5 + 2.5) / (100 * 3)
    # ramp (lane 0, x < 200): the AV
    ram_v = 20 / 32
    ram_k = 1 * (5 + 2.5) / (100 * 1)
    # accel-lane queue: nobody on lane 0 in [200, 300]
    q_acc = 0 * (5 + 2.5) / 100
    # pre-merge queue: lane 1 B (28), A (25) fast -> 0; lane 2 C fast at 170, D and E slow downstream -> 2
    q_pre = (0 + 2) * (5 + 2.5) / (150 * 2)
    return [pre_v, pre_k, mer_v, mer_k, ram_v, ram_k, q_acc, q_pre]


def test_ramp_av_rsu_numbers_by_hand(small, quiet_params, observe_fn):
    state = build(small, quiet_params, RAMP_ROWS)
    _, rsu = observe_fn(quiet_params, state)
    names = ["pre speed", "pre density", "merge speed", "merge density", "ramp speed", "ramp density",
             "accel-lane queue", "pre-merge queue"]
    for i, name in enumerate(names):
        np.testing.assert_allclose(rsu[i], ramp_rsu()[i], atol=ATOL, rtol=0, err_msg=f"RSU {i} ({name})")


def test_ramp_av_all_42_entries(small, quiet_params, observe_fn):
    state = build(small, quiet_params, RAMP_ROWS)
    obs, _ = observe_fn(quiet_params, state)
    expected = (
        ramp_rsu()
        + [20 / 32, -1.0 / 9, 0 / 2, (200 - 150) / max(20, 1) / 10]                            # ego
        + MISSING_LEADER                                                                        # own leader
        + MISSING_FOLLOWER                                                                      # own follower
        + [25 / 32, 0.5 / 9, 1 / 2, (200 - 190) / max(25, 1) / 10, (190 - 150) / 100]          # left leader A
        + [28 / 32, -0.3 / 9, 1 / 2, (200 - 120) / max(28, 1) / 10, (120 - 150) / 100]         # left follower B
        + MISSING_LEADER                                                                        # no right lane
        + MISSING_FOLLOWER
    )
    check_row(obs[0], expected, "ramp AV")
    check_inactive_zero(obs, len(RAMP_ROWS))


def test_ramp_av_neighbour_own_row(small, quiet_params, observe_fn):
    """Row of E (lane 2): its acceleration -12 / 9 clips to -1; its own-lane follower is D, leader none."""
    state = build(small, quiet_params, RAMP_ROWS)
    obs, _ = observe_fn(quiet_params, state)
    expected = (
        ramp_rsu()
        + [0.5 / 32, clip(-12.0 / 9), 2 / 2, clip((200 - 195) / max(0.5, 1) / 10)]
        + MISSING_LEADER                                                                      # nothing ahead on lane 2
        + [1.5 / 32, -2.0 / 9, 2 / 2, (200 - 185) / max(1.5, 1) / 10, (185 - 195) / 100]     # D
        + MISSING_LEADER + MISSING_FOLLOWER                                                   # no lane 3
        + [30 / 32, 0 / 9, 1 / 2, (200 - 250) / max(30, 1) / 10, (250 - 195) / 100]          # right leader F
        + [25 / 32, 0.5 / 9, 1 / 2, (200 - 190) / max(25, 1) / 10, (190 - 195) / 100]        # right follower A
    )
    check_row(obs[5], expected, "lane-2 car E")


# --------------------------------------------------------------------------------------------------
# 2. Mainline AV on lane 1 with all six neighbours.
# --------------------------------------------------------------------------------------------------
FULL_ROWS = [
    (1, 250.0, 24.0, 0.8),    # 0: the AV
    (1, 290.0, 26.0, 1.2),    # 1: own-lane leader (+40)
    (1, 215.0, 22.0, -0.5),   # 2: own-lane follower (-35)
    (2, 275.0, 30.0, 2.0),    # 3: left leader (+25)
    (2, 180.0, 29.0, -2.5),   # 4: left follower (-70)
    (0, 270.0, 1.8, -4.0),    # 5: right leader (+20), accel lane, slow
    (0, 240.0, 0.5, -9.5),    # 6: right follower (-10), accel lane, slow, accel clips to -1
    (0, 215.0, 6.0, 0.0),     # 7: accel lane, fast, behind the right follower
    (1, 150.0, 1.0, 0.0),     # 8: lane 1 pre zone, slow (queue of 1)
    (1, 100.0, 20.0, 0.0),    # 9: lane 1 pre zone, fast
]


def full_rsu(without_own_leader=False):
    pre_v = (29 + 1 + 20) / 3 / 32                       # slots 4, 8, 9
    pre_k = 3 * (5 + 2.5) / (150 * 2)
    if without_own_leader:                               # slot 1 deactivated
        mer_v = (24 + 22 + 30 + 1.8 + 0.5 + 6) / 6 / 32
        mer_k = 6 * (5 + 2.5) / (100 * 3)
    else:                                                # slots 0, 1, 2, 3, 5, 6, 7
        mer_v = (24 + 26 + 22 + 30 + 1.8 + 0.5 + 6) / 7 / 32
        mer_k = 7 * (5 + 2.5) / (100 * 3)
    ram_v = 1.0                                          # empty ramp reads free flow
    ram_k = 0.0
    q_acc = 2 * (5 + 2.5) / 100                          # fast at 215, slow at 240 and 270 downstream
    q_pre = (1 + 0) * (5 + 2.5) / (150 * 2)              # lane 1: fast 100, slow 150; lane 2: fast 180
    return [pre_v, pre_k, mer_v, mer_k, ram_v, ram_k, q_acc, q_pre]


def full_expected(rsu=None):
    return (
        (full_rsu() if rsu is None else rsu)
        + [24 / 32, 0.8 / 9, 1 / 2, (200 - 250) / max(24, 1) / 10]                              # ego
        + [26 / 32, 1.2 / 9, 1 / 2, (200 - 290) / max(26, 1) / 10, (290 - 250) / 100]           # own leader
        + [22 / 32, -0.5 / 9, 1 / 2, (200 - 215) / max(22, 1) / 10, (215 - 250) / 100]          # own follower
        + [30 / 32, 2.0 / 9, 2 / 2, (200 - 275) / max(30, 1) / 10, (275 - 250) / 100]           # left leader
        + [29 / 32, -2.5 / 9, 2 / 2, (200 - 180) / max(29, 1) / 10, (180 - 250) / 100]          # left follower
        + [1.8 / 32, -4.0 / 9, 0 / 2, clip((200 - 270) / max(1.8, 1) / 10), (270 - 250) / 100]  # right leader
        + [0.5 / 32, clip(-9.5 / 9), 0 / 2, clip((200 - 240) / max(0.5, 1) / 10), (240 - 250) / 100]  # right foll.
    )


def test_mainline_av_all_six_neighbours(small, quiet_params, observe_fn):
    state = build(small, quiet_params, FULL_ROWS)
    obs, _ = observe_fn(quiet_params, state)
    check_row(obs[0], full_expected(), "lane-1 AV with six neighbours")
    check_inactive_zero(obs, len(FULL_ROWS))


def test_deactivated_slot_is_no_neighbour_and_reads_zero(small, quiet_params, observe_fn):
    """Slot 1 (the own-lane leader) keeps its x, v, accel but is inactive: zeros, not seen, not counted."""
    sim, _, _ = small
    state = build(small, quiet_params, FULL_ROWS)
    veh = state.vehicles.replace(active=state.vehicles.active.at[1].set(False))
    state = state.replace(vehicles=veh, sorted_keys=sort_keys(sim.layout, veh.active, veh.lane, veh.x))
    obs, _ = observe_fn(quiet_params, state)
    np.testing.assert_allclose(obs[1], 0.0, atol=0, err_msg="deactivated slot 1 must read all zeros")
    expected = full_expected(full_rsu(without_own_leader=True))
    expected[12:17] = MISSING_LEADER
    check_row(obs[0], expected, "lane-1 AV, own leader deactivated")


# --------------------------------------------------------------------------------------------------
# 3. AV on lane 2 (left-most): no left lane, no own-lane follower.
# --------------------------------------------------------------------------------------------------
LEFT_ROWS = [
    (2, 120.0, 30.0, 0.0),    # 0: the AV
    (2, 160.0, 31.0, 0.3),    # 1: own-lane leader (+40)
    (2, 240.0, 15.0, 0.0),    # 2: lane 2 further ahead (not nearest), merging zone
    (1, 130.0, 27.0, -0.2),   # 3: right leader (+10)
    (1, 60.0, 33.0, 1.0),     # 4: right follower (-60), above the speed limit
    (0, 140.0, 12.0, 0.0),    # 5: ramp car: two lanes to the right, not a neighbour of lane 2
]


def test_left_lane_av_partial_neighbours(small, quiet_params, observe_fn):
    state = build(small, quiet_params, LEFT_ROWS)
    obs, _ = observe_fn(quiet_params, state)
    rsu = [
        (30 + 31 + 27 + 33) / 4 / 32, 4 * (5 + 2.5) / (150 * 2),     # pre: slots 0, 1, 3, 4
        15 / 32, 1 * (5 + 2.5) / (100 * 3),                          # merging: slot 2
        12 / 32, 1 * (5 + 2.5) / (100 * 1),                          # ramp: slot 5
        0.0, 0.0,                                                    # no slow vehicles
    ]
    expected = (
        rsu
        + [30 / 32, 0.0 / 9, 2 / 2, (200 - 120) / max(30, 1) / 10]                               # ego
        + [31 / 32, 0.3 / 9, 2 / 2, (200 - 160) / max(31, 1) / 10, (160 - 120) / 100]            # own leader
        + [0.0, 0.0, -1.0, 0.0, -1.0]                                                            # no own follower
        + [0.0, 0.0, -1.0, 0.0, +1.0]                                                            # no lane 3
        + [0.0, 0.0, -1.0, 0.0, -1.0]
        + [27 / 32, -0.2 / 9, 1 / 2, (200 - 130) / max(27, 1) / 10, (130 - 120) / 100]           # right leader
        + [33 / 32, 1.0 / 9, 1 / 2, (200 - 60) / max(33, 1) / 10, (60 - 120) / 100]              # right follower
    )
    check_row(obs[0], expected, "lane-2 AV")
    check_inactive_zero(obs, len(LEFT_ROWS))


# --------------------------------------------------------------------------------------------------
# 4. Every other vehicle beyond the V2V range.
# --------------------------------------------------------------------------------------------------
FAR_ROWS = [
    (1, 150.0, 15.0, 0.2),    # 0: the AV
    (1, 300.0, 20.0, 0.0),    # 1: own lane, 150 ahead
    (1, 30.0, 25.0, 0.0),     # 2: own lane, 120 behind (warm-up zone)
    (2, 260.0, 1.0, 0.0),     # 3: left lane, 110 ahead
    (2, 45.0, 10.0, 0.0),     # 4: left lane, 105 behind (warm-up zone)
    (0, 251.0, 0.0, 0.0),     # 5: right lane (accel lane), 101 ahead, stopped
]


def test_neighbours_beyond_v2v_range_read_missing(small, quiet_params, observe_fn):
    state = build(small, quiet_params, FAR_ROWS)
    obs, _ = observe_fn(quiet_params, state)
    rsu = [
        15 / 32, 1 * (5 + 2.5) / (150 * 2),                          # pre: the AV only (30, 45 < 50)
        (20 + 1 + 0) / 3 / 32, 3 * (5 + 2.5) / (100 * 3),            # merging: 300 (<= 300), 260, 251
        1.0, 0.0,                                                    # empty ramp
        1 * (5 + 2.5) / 100,                                         # accel lane: 251 stopped, no fast one
        0.0,                                                         # lane 1 pre: AV fast; lane 2 pre: empty
    ]
    expected = (
        rsu
        + [15 / 32, 0.2 / 9, 1 / 2, (200 - 150) / max(15, 1) / 10]
        + MISSING_LEADER + MISSING_FOLLOWER
        + MISSING_LEADER + MISSING_FOLLOWER
        + MISSING_LEADER + MISSING_FOLLOWER
    )
    check_row(obs[0], expected, "AV with all neighbours out of V2V range")


def test_v2v_range_boundary_is_inclusive(small, quiet_params, observe_fn):
    """|dx| == v2v_range (exactly 100 m) is within range."""
    rows = [(1, 150.0, 20.0, 0.0), (1, 250.0, 21.0, 0.0), (2, 50.0, 22.0, 0.0), (2, 250.5, 23.0, 0.0)]
    state = build(small, quiet_params, rows)
    obs, _ = observe_fn(quiet_params, state)
    np.testing.assert_allclose(obs[0, 12:17],
                               [21 / 32, 0.0, 1 / 2, (200 - 250) / max(21, 1) / 10, (250 - 150) / 100],
                               atol=ATOL, err_msg="own leader exactly 100 m ahead")
    np.testing.assert_allclose(obs[0, 27:32],
                               [22 / 32, 0.0, 2 / 2, (200 - 50) / max(22, 1) / 10, (50 - 150) / 100],
                               atol=ATOL, err_msg="left follower exactly 100 m behind")
    np.testing.assert_allclose(obs[0, 22:27], MISSING_LEADER, atol=ATOL,
                               err_msg="left leader 100.5 m ahead is out of range")


# --------------------------------------------------------------------------------------------------
# 5. rsu_visible=False and inactive slots.
# --------------------------------------------------------------------------------------------------
def test_rsu_hidden_zeroes_only_entries_0_to_7(small, quiet_params, observe_fn):
    state = build(small, quiet_params, FULL_ROWS)
    shown, _ = observe_fn(quiet_params, state)
    hidden = observe_fn(quiet_params, state, rsu_visible=False)
    k = len(FULL_ROWS)
    np.testing.assert_allclose(hidden[:k, 0:8], 0.0, atol=0, err_msg="RSU block with rsu_visible=False")
    np.testing.assert_allclose(hidden[:k, 8:], shown[:k, 8:], atol=0,
                               err_msg="entries 8-41 must not depend on rsu_visible")
    assert np.all(np.abs(shown[:k, 0:8]).sum(axis=1) > 0), "RSU block should be non-zero when visible"
    expected = [0.0] * 8 + full_expected()[8:]
    check_row(hidden[0], expected, "lane-1 AV, RSU hidden")
    check_inactive_zero(hidden, k)
    check_inactive_zero(shown, k)


def test_empty_road_reads_all_zeros(small, quiet_params, observe_fn):
    sim, _, _ = small
    state = sim.reset(jax.random.PRNGKey(0), quiet_params)
    obs, rsu = observe_fn(quiet_params, state)
    assert obs.shape == (sim.num_slots, v2x.OBS_DIM)
    check_inactive_zero(obs, 0)
    # The RSU itself reads free flow, empty zones and no queues.
    np.testing.assert_allclose(rsu, [1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0], atol=ATOL, err_msg="empty-road RSU")


# --------------------------------------------------------------------------------------------------
# Leader only strictly ahead; time to the MP clips at +-1; V2X range.
# --------------------------------------------------------------------------------------------------
def test_leader_only_if_strictly_ahead(small, quiet_params, observe_fn):
    rows = [
        (1, 150.0, 20.0, 0.0),    # 0: the AV
        (2, 150.0, 25.0, 0.0),    # 1: left lane, same x: not a leader (reads as the follower, dx = 0)
        (2, 180.0, 22.0, 0.0),    # 2: left lane, 30 ahead: the left leader
        (0, 150.5, 10.0, 0.0),    # 3: right lane, 0.5 m ahead: the right leader
        (0, 140.0, 11.0, 0.0),    # 4: right lane, 10 behind: the right follower
    ]
    state = build(small, quiet_params, rows)
    obs, _ = observe_fn(quiet_params, state)
    rsu = [
        (20 + 25 + 22) / 3 / 32, 3 * (5 + 2.5) / (150 * 2),
        1.0, 0.0,
        (10 + 11) / 2 / 32, 2 * (5 + 2.5) / (100 * 1),
        0.0, 0.0,
    ]
    expected = (
        rsu
        + [20 / 32, 0.0, 1 / 2, (200 - 150) / max(20, 1) / 10]
        + MISSING_LEADER + MISSING_FOLLOWER
        + [22 / 32, 0.0, 2 / 2, (200 - 180) / max(22, 1) / 10, (180 - 150) / 100]
        + [25 / 32, 0.0, 2 / 2, (200 - 150) / max(25, 1) / 10, (150 - 150) / 100]
        + [10 / 32, 0.0, 0 / 2, (200 - 150.5) / max(10, 1) / 10, (150.5 - 150) / 100]
        + [11 / 32, 0.0, 0 / 2, (200 - 140) / max(11, 1) / 10, (140 - 150) / 100]
    )
    check_row(obs[0], expected, "AV with a left car at equal x")


def test_time_to_merge_point_clips(small, quiet_params, observe_fn):
    rows = [
        (1, 60.0, 20.0, 0.0),     # 0: the AV
        (1, 10.0, 0.5, 0.0),      # 1: own follower: (200 - 10) / max(0.5, 1) / 10 = 19 -> 1
        (1, 310.0, 5.0, 0.0),     # 2: own lane 250 ahead (out of range): (200 - 310) / 5 / 10 = -2.2 -> -1
        (2, 90.0, 0.0, 0.0),      # 3: left leader: (200 - 90) / max(0, 1) / 10 = 11 -> 1
    ]
    state = build(small, quiet_params, rows)
    obs, _ = observe_fn(quiet_params, state)
    assert (200 - 10) / max(0.5, 1) / 10 == 19.0 and clip(19.0) == 1.0
    assert clip((200 - 310) / max(5, 1) / 10) == -1.0
    rsu = [
        (20 + 0) / 2 / 32, 2 * (5 + 2.5) / (150 * 2),   # pre: 60 and 90 (10 is in the warm-up)
        1.0, 0.0,                                       # merging zone empty (310 > 300)
        1.0, 0.0,
        0.0,
        (0 + 1) * (5 + 2.5) / (150 * 2),                # lane 2: the stopped car at 90
    ]
    expected = (
        rsu
        + [20 / 32, 0.0, 1 / 2, clip((200 - 60) / max(20, 1) / 10)]
        + MISSING_LEADER
        + [0.5 / 32, 0.0, 1 / 2, clip((200 - 10) / max(0.5, 1) / 10), (10 - 60) / 100]
        + [0.0 / 32, 0.0, 2 / 2, clip((200 - 90) / max(0.0, 1) / 10), (90 - 60) / 100]
        + MISSING_FOLLOWER
        + MISSING_LEADER + MISSING_FOLLOWER
    )
    check_row(obs[0], expected, "AV with clipped neighbour times")
    np.testing.assert_allclose(obs[1, 8:12], [0.5 / 32, 0.0, 1 / 2, 1.0], atol=ATOL, err_msg="ego of car at x=10")
    np.testing.assert_allclose(obs[2, 8:12], [5 / 32, 0.0, 1 / 2, -1.0], atol=ATOL, err_msg="ego of car at x=310")


def test_av_outside_v2x_range_reads_zero_rsu(small, quiet_params, observe_fn):
    """With v2x_range 120 the RSU sees 80 <= x <= 320: a car at 60 is not counted, an AV there reads 0."""
    params = quiet_params.replace(v2x=quiet_params.v2x.replace(v2x_range=quiet_params.v2x.v2x_range * 0 + 120.0))
    rows = [(1, 60.0, 10.0, 0.0), (1, 100.0, 20.0, 0.0), (2, 150.0, 1.0, 0.0)]
    state = build(small, params, rows)
    obs, rsu = observe_fn(params, state)
    expected_rsu = [(20 + 1) / 2 / 32, 2 * (5 + 2.5) / (150 * 2), 1.0, 0.0, 1.0, 0.0, 0.0,
                    1 * (5 + 2.5) / (150 * 2)]
    np.testing.assert_allclose(rsu, expected_rsu, atol=ATOL, err_msg="RSU with v2x_range 120")
    np.testing.assert_allclose(obs[0, 0:8], 0.0, atol=0, err_msg="AV at 60 (140 m from the RSU) reads no RSU")
    np.testing.assert_allclose(obs[1, 0:8], expected_rsu, atol=ATOL, err_msg="AV at 100 reads the RSU")
    np.testing.assert_allclose(obs[0, 8:12], [10 / 32, 0.0, 1 / 2, clip((200 - 60) / max(10, 1) / 10)], atol=ATOL,
                               err_msg="ego of AV at 60")
