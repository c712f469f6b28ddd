"""IDM parity with SUMO's equations on hand-built states (one full simulator step each)."""
import jax.numpy as jnp
import numpy as np
import pytest

from tests.sumo_reference import next_speed

DT = 0.1
V0 = 32.0
LEN = 5.0


def step_once(small, params, x, v, lane):
    sim, _, step = small
    state = sim.state_from_arrays(params, x, v, lane)
    new, events = step(jnp.zeros((2,), jnp.uint32), state, params)
    return new, events


def test_free_road_matches_closed_form(small, quiet_params):
    for v in [0.0, 5.0, 20.0, 31.0, 32.0]:
        new, _ = step_once(small, quiet_params, [60.0], [v], [1])
        expected = next_speed(v, V0)
        # Closed form of free-road IDM: a (1 - (v/v0)^4), capped at v0.
        assert expected == pytest.approx(min(V0, v + DT * 2.6 * (1 - (v / V0) ** 4)), abs=1e-6)
        assert float(new.vehicles.v[0]) == pytest.approx(expected, abs=1e-4)
        assert float(new.vehicles.x[0]) == pytest.approx(60.0 + expected * DT, abs=1e-4)  # Euler
        assert float(new.vehicles.accel[0]) == pytest.approx((expected - v) / DT, abs=2e-3)


@pytest.mark.parametrize("gap, v, v_leader", [
    (40.0, 20.0, 20.0),   # following at equal speed
    (60.0, 25.0, 15.0),   # closing in on a slower leader
    (25.0, 25.0, 5.0),    # closing in fast on a slow leader
    (5.0, 2.0, 0.0),      # creeping up to a standing leader
    (30.0, 10.0, 25.0),   # leader pulling away
])
def test_following_matches_sumo_equations(small, quiet_params, gap, v, v_leader):
    x_f = 60.0
    x_l = x_f + gap + LEN
    new, _ = step_once(small, quiet_params, [x_f, x_l], [v, v_leader], [1, 1])
    expected = next_speed(v, V0, leader=(gap, v_leader))
    assert float(new.vehicles.v[0]) == pytest.approx(expected, abs=1e-4)
    assert float(new.vehicles.v[1]) == pytest.approx(next_speed(v_leader, V0), abs=1e-4)  # synchronous update


def test_emergency_braking_floor(small, quiet_params):
    # 30 m/s, 8 m behind a standing car: IDM asks for far more than 9 m/s^2; SUMO floors at v - 9 dt.
    new, events = step_once(small, quiet_params, [60.0, 73.0], [30.0, 0.0], [1, 1])
    assert next_speed(30.0, V0, leader=(8.0, 0.0)) == pytest.approx(30.0 - 9.0 * DT)
    assert float(new.vehicles.v[0]) == pytest.approx(30.0 - 9.0 * DT, abs=1e-4)


def test_lane_end_is_a_standing_obstacle(small, quiet_params):
    # A ramp vehicle on the ramp (no merge possible before x = 200) brakes for the dead end at 300.
    for x, v in [(150.0, 20.0), (290.0, 8.0), (299.995, 0.0)]:
        new, _ = step_once(small, quiet_params, [x], [v], [0])
        lane_end_gap = 300.0 - x
        expected = next_speed(v, V0, lane_end_gap=lane_end_gap)
        expected = min(expected, max(lane_end_gap, 0.0) / DT)  # never past the dead end
        assert float(new.vehicles.v[0]) == pytest.approx(expected, abs=1e-3)
        assert float(new.vehicles.x[0]) <= 300.0 + 1e-4


def test_platoon_trajectory_matches_reference_over_many_steps(small, quiet_params):
    """A 4-car platoon behind a leader on a single lane for 30 s, stepped against the reference."""
    sim, _, step = small
    d = quiet_params.driver
    params = quiet_params.replace(driver=d.replace(lc_keep_right=d.lc_keep_right * 0, lc_speed_gain=d.lc_speed_gain * 0))
    x = np.array([60.0, 90.0, 115.0, 140.0])
    v = np.array([25.0, 22.0, 18.0, 10.0])
    state = sim.state_from_arrays(params, x, v, [2, 2, 2, 2])
    key = jnp.zeros((2,), jnp.uint32)
    for _ in range(300):
        order = np.argsort(x)
        v_new = np.empty_like(v)
        for rank, i in enumerate(order):
            if rank + 1 < len(order):
                j = order[rank + 1]
                v_new[i] = next_speed(v[i], V0, leader=(x[j] - LEN - x[i], v[j]))
            else:
                v_new[i] = next_speed(v[i], V0)
        v = v_new
        x = x + v * DT
        state, _ = step(key, state, params)
        assert (np.asarray(state.vehicles.lane)[:4] == 2).all()
        active = np.asarray(state.vehicles.active)
        if not active[:4].all():  # the platoon has left the road
            break
        np.testing.assert_allclose(np.asarray(state.vehicles.v)[:4], v, atol=2e-3)
        np.testing.assert_allclose(np.asarray(state.vehicles.x)[:4], x, atol=2e-2)
