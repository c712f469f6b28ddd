"""Krauss (SUMO's default car following) against SUMO's equations, its dawdling PRNG, and departSpeed="desired"."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import DEFAULT_CONFIG, SMALL_SLOTS
from tests.sumo_reference import krauss_follow_speed, krauss_next_speed
from zmerge_jax.config import ConfigError, load_config
from zmerge_jax.dynamics import krauss
from zmerge_jax.simulator import Simulator

LEN, V0 = 5.0, 32.0

pytestmark = pytest.mark.xdist_group("krauss0")  # one worker compiles the module's fixtures once (make test: -n 2)


def small_sim(*overrides):
    cfg = load_config(DEFAULT_CONFIG, [f"traffic.max_vehicles={SMALL_SLOTS}", "traffic.penetration_rate=0.0",
                                       "traffic.mainline_flow=0", "traffic.ramp_flow=0", *overrides])
    return Simulator.from_config(cfg)


@pytest.fixture(scope="module")
def krauss0():
    """(sim, params, jitted step): Krauss drivers without dawdling, no arrivals."""
    sim, params = small_sim("driver.model=krauss", "driver.sigma=0.0")
    return sim, params, jax.jit(sim.step)


@pytest.mark.parametrize("gap, v, v_leader", [
    (40.0, 20.0, 20.0),   # following at equal speed
    (60.0, 25.0, 15.0),   # closing in on a slower leader
    (25.0, 25.0, 5.0),    # closing in fast on a slow leader: emergency braking
    (5.0, 2.0, 0.0),      # creeping up to a standing leader
    (30.0, 10.0, 25.0),   # leader pulling away
    (200.0, 31.0, 30.0),  # far behind: the desired speed caps
])
def test_following_at_sigma_0_matches_sumo_equations(krauss0, gap, v, v_leader):
    sim, params, step = krauss0
    x_f = 60.0
    state = sim.state_from_arrays(params, [x_f, x_f + gap + LEN], [v, v_leader], [1, 1])
    new, _ = step(jax.random.PRNGKey(0), state, params)
    assert float(new.vehicles.v[0]) == pytest.approx(krauss_next_speed(v, V0, leader=(gap, v_leader)), abs=2e-4)


def test_free_road_and_lane_end_at_sigma_0(krauss0):
    sim, params, step = krauss0
    for v in (0.0, 5.0, 31.0, 32.0):  # free road: accel up to the desired speed, no IDM free term
        new, _ = step(jax.random.PRNGKey(0), sim.state_from_arrays(params, [60.0], [v], [1]), params)
        assert float(new.vehicles.v[0]) == pytest.approx(min(V0, v + 0.26), abs=1e-5)
    for x, v in ((250.0, 20.0), (290.0, 15.0), (298.0, 2.0)):  # towards the dead end at 300 m
        new, _ = step(jax.random.PRNGKey(0), sim.state_from_arrays(params, [x], [v], [0]), params)
        assert float(new.vehicles.v[0]) == pytest.approx(krauss_next_speed(v, V0, lane_end_gap=300.0 - x), abs=2e-4)


def test_insertion_speed_is_krauss_safe_speed_without_relaxation(krauss0):
    _, params, _ = krauss0
    gaps = np.linspace(3.0, 150.0, 25)
    for v_tail in (0.0, 10.0, 25.0):
        got = np.asarray(krauss.insertion_speed(params.driver, jnp.asarray(gaps, jnp.float32), jnp.float32(v_tail),
                                                jnp.ones(gaps.shape, bool), jnp.float32(V0), 0.1))
        expected = [min(V0, krauss_follow_speed(V0, g - 2.5, v_tail, on_insertion=True)) for g in gaps]
        np.testing.assert_allclose(got, expected, atol=2e-4)


def test_dawdling_draws_from_the_key_and_matches_sumo_dawdle2():
    sim, params = small_sim("driver.model=krauss")  # SUMO's default sigma 0.5
    d = params.driver
    v = jnp.asarray([0.5, 2.0, 10.0, 25.0, 31.9], jnp.float32)
    v_safe = jnp.asarray([np.inf, np.inf, 10.5, 20.0, np.inf], jnp.float32)  # 20: braking beyond decel
    key = jax.random.PRNGKey(3)
    got = np.asarray(krauss.finalize_speed(d, v, v_safe, jnp.float32(V0), 0.1, key))
    u = np.asarray(jax.random.uniform(key, v.shape, jnp.float32))
    expected = [krauss_next_speed(float(vi), V0, u=float(ui), v_safe=float(vs)) for vi, vs, ui in zip(v, v_safe, u)]
    np.testing.assert_allclose(got, expected, atol=1e-5)
    other = np.asarray(krauss.finalize_speed(d, v, v_safe, jnp.float32(V0), 0.1, jax.random.PRNGKey(4)))
    assert not np.allclose(got, other)  # another key, other draws


def test_krauss_step_traces_once_and_vmap_equals_single_calls():
    sim, params = small_sim("driver.model=krauss", "traffic.mainline_flow=3600", "traffic.ramp_flow=900")
    traces = []

    def step(key, state):
        traces.append(1)
        return sim.step(key, state, params)

    jstep = jax.jit(step)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    states = jax.vmap(sim.reset, in_axes=(0, None))(keys, params)
    vstep = jax.jit(jax.vmap(sim.step, in_axes=(0, 0, None)))
    singles = [sim.reset(k, params) for k in keys]
    for t in range(60):
        step_keys = jax.random.split(jax.random.PRNGKey(100 + t), 2)
        states, _ = vstep(step_keys, states, params)
        singles = [jstep(k, s)[0] for k, s in zip(step_keys, singles)]
    assert len(traces) == 1
    for i, s in enumerate(singles):  # the same vehicles, speeds to float32 rounding (XLA fuses the batch otherwise)
        np.testing.assert_array_equal(np.asarray(states.vehicles.active[i]), np.asarray(s.vehicles.active))
        np.testing.assert_allclose(np.asarray(states.vehicles.v[i]), np.asarray(s.vehicles.v), rtol=0, atol=1e-4)
    assert int(states.counters.inserted.sum()) > 10


def test_desired_insertion_waits_for_a_safe_desired_speed():
    sim, params = small_sim("traffic.depart_speed=desired", "traffic.mainline_flow=3600")
    step = jax.jit(sim.step)
    state = sim.reset(jax.random.PRNGKey(0), params)
    speeds = []
    for t in range(300):
        state, events = step(jax.random.PRNGKey(t), state, params)
        speeds += np.asarray(state.vehicles.v)[np.asarray(events.inserted)].tolist()
    assert len(speeds) > 10 and np.allclose(speeds, V0)  # everyone enters at the desired speed
    assert int(state.backlog.sum()) > 0  # and some wait for room to do so


def test_bad_regime_settings_name_the_key():
    with pytest.raises(ConfigError, match=r"driver\.model = 'wiedemann'.*idm, krauss"):
        load_config(DEFAULT_CONFIG, ["driver.model=wiedemann"])
    with pytest.raises(ConfigError, match=r"traffic\.depart_speed = 'avg'.*max, desired"):
        load_config(DEFAULT_CONFIG, ["traffic.depart_speed=avg"])
    with pytest.raises(ConfigError, match=r"driver\.sigma"):
        load_config(DEFAULT_CONFIG, ["driver.sigma=1.5"])


def test_ramp_demand_counts_every_arrival_and_shows_a_starved_ramp():
    """Beside the success rate: served per hour and the share of ramp arrivals still waiting. Stopping every ramp
    vehicle where it enters resolves none of them (success rate undefined), and the waiting share says so."""
    from zmerge_jax.metrics import step_metrics, summarize
    from zmerge_jax.types import VehicleControl
    sim, params = small_sim("traffic.mainline_flow=1200", "traffic.ramp_flow=900")
    step = jax.jit(sim.step)
    metrics = jax.jit(lambda p, s, n, e: step_metrics(p, s, n, e, sim.num_lanes))

    def run(starve: bool, steps=600):
        state, rows = sim.reset(jax.random.PRNGKey(0), params), []
        for t in range(steps):
            veh = state.vehicles
            hold = veh.active & (veh.lane == 0) & starve  # speed 0 (setSpeed) from the step after insertion
            control = VehicleControl.none(sim.num_slots).replace(speed_mask=hold)
            new, events = step(jax.random.PRNGKey(t), state, params, control)
            rows.append(jax.device_get(metrics(params, state, new, events)))
            state = new
        series = {k: np.array([r[k] for r in rows]) for k in rows[0]}
        return summarize(series, 1, steps, 0.1), state

    s, state = run(starve=False)
    assert s["ramp_arrivals"] == s["ramp_inserted"] + int(state.backlog[0]) > 5
    assert s["ramp_served_veh_per_h"] == pytest.approx(float(state.counters.ramp_merged) / (60.0 / 3600.0))
    assert s["ramp_waiting_share_pct"] < 50.0
    starved, state = run(starve=True)
    assert starved["ramp_resolved"] == 0 and np.isnan(starved["ramp_success_rate_pct"])
    assert starved["ramp_served_veh_per_h"] == 0.0 and starved["ramp_waiting_share_pct"] == 100.0
