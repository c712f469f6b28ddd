"""Insertion: SUMO's departSpeed="max" rule for IDM, Poisson arrivals and the backlog."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.sumo_reference import insertion_speed as reference_insertion_speed
from zmerge_jax.dynamics import idm
from zmerge_jax.dynamics.insertion import insertion_speed

# Inserted speeds observed in SUMO 1.28 (tools/sumo_probe/insertion_fit.txt): getLeader gap (bumper gap
# minus minGap), leader speed -> inserted speed.
SUMO_OBSERVED = [(54.47, 29.44, 32.00), (1.91, 30.93, 11.15), (13.50, 14.97, 15.26), (13.87, 15.75, 15.88),
                 (8.17, 15.72, 4.02), (2.35, 8.08, 0.00), (0.24, 6.13, 0.00)]


def test_insertion_speed_matches_sumo_observations_and_the_reference(small):
    _, params, _ = small
    speed = jax.jit(insertion_speed)  # op by op, the 32 unrolled iterations take 20 s to dispatch
    gaps = jnp.array([g + 2.5 for g, _, _ in SUMO_OBSERVED], jnp.float32)
    tails = jnp.array([v for _, v, _ in SUMO_OBSERVED], jnp.float32)
    got = np.asarray(speed(params, gaps, tails, jnp.ones_like(gaps, bool), jnp.float32(32.0)))
    # The observations are printed to 0.01 m and 0.01 m/s; one IDM step from 32 m/s amplifies that rounding.
    np.testing.assert_allclose(got, [v for _, _, v in SUMO_OBSERVED], atol=0.05)
    # A grid against the plain-Python reference.
    grid_g, grid_v = np.meshgrid(np.linspace(2.5, 150.0, 40), np.linspace(0.0, 32.0, 9))
    got = np.asarray(speed(params, jnp.asarray(grid_g.ravel(), jnp.float32), jnp.asarray(grid_v.ravel(), jnp.float32),
                           jnp.ones(grid_g.size, bool), jnp.float32(32.0)))
    expected = [reference_insertion_speed(g, v) for g, v in zip(grid_g.ravel(), grid_v.ravel())]
    np.testing.assert_allclose(got, expected, atol=2e-3)


@pytest.mark.parametrize("delta", [4.0, 3.5])
def test_insertion_speed_is_one_kernel_with_the_free_terms_values(small, delta):
    """The 32 unrolled iterations compile without a conditional (``idm.free_term(in_chain=True)``: a ``cond`` per
    free term split the chain into some 280 kernels per step, BENCHMARKS.md session 23), and that form gives
    the ``cond`` form's values, at SUMO's delta 4 (two squarings) and at another (the float power)."""
    _, params, _ = small
    d = params.driver.replace(delta=jnp.float32(delta))
    v = jnp.linspace(0.0, 35.0, 64, dtype=jnp.float32)
    v0 = jnp.float32(32.0)
    fused = jax.jit(lambda d, v: idm.free_term(d, v, v0, in_chain=True))(d, v)
    np.testing.assert_array_equal(fused, jax.jit(lambda d, v: idm.free_term(d, v, v0))(d, v))
    gaps = jnp.linspace(2.5, 150.0, 12, dtype=jnp.float32)
    hlo = jax.jit(insertion_speed).lower(params.replace(driver=d), gaps, gaps / 5.0, jnp.ones(12, bool), v0).as_text()
    assert "stablehlo.case" not in hlo and "stablehlo.if" not in hlo  # the lowered program holds no conditional


def test_arrivals_are_poisson_and_wait_in_a_backlog(small, quiet_params):
    sim, params, step = small
    # 1800 veh/h on the ramp only, the mainline closed: 0.05 arrivals per step on average.
    p = quiet_params.replace(traffic=quiet_params.traffic.replace(ramp_flow=jnp.float32(1800.0)))
    state = sim.reset(jax.random.PRNGKey(0), p)
    arrivals, inserted = 0, 0
    for i in range(2000):
        state, events = step(jax.random.PRNGKey(i), state, p)
        arrivals += int(events.arrivals[0])
        inserted += int(np.sum(np.asarray(events.inserted)))
        assert int(events.arrivals[1]) == 0 and int(events.arrivals[2]) == 0
    assert arrivals == pytest.approx(100, abs=35)  # Poisson mean 100, sd 10
    assert inserted + int(state.backlog[0]) == arrivals
    lanes = np.asarray(state.vehicles.lane)[np.asarray(state.vehicles.active)]
    assert (lanes <= 1).all()  # ramp vehicles only (some merged)


def test_poisson_arrivals_equal_jax_random_poisson():
    """insertion.poisson runs only Knuth's sampler where JAX would select it: the same draws, any rate."""
    from zmerge_jax.dynamics.insertion import poisson
    keys = jax.random.split(jax.random.PRNGKey(0), 500)
    for lam in ([0.025, 0.1, 0.1], [0.0, 3.0, 9.99], [12.0, 0.5, 50.0], [np.nan, 1.0, 0.0]):
        lam = jnp.asarray(lam, jnp.float32)
        ours = jax.jit(jax.vmap(poisson, in_axes=(0, None)))(keys, lam)
        ref = jax.vmap(lambda k: jax.random.poisson(k, lam, lam.shape).astype(jnp.int32))(keys)
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))


def test_slot_starved_arrivals_are_counted(small, quiet_params):
    """With every slot taken, a lane whose waiting vehicle fits on the road counts one slot-starved insertion
    per step; with one slot free the first such lane (the ramp) inserts and the two others are starved."""
    from zmerge_jax.metrics import slot_starved_warning, step_metrics, summarize
    sim, params, step = small
    n = sim.num_slots
    # n vehicles on the mainline, 15 m apart from x = 80 m: the lane starts (x = 0, ramp at 100 m) are clear.
    lanes = np.arange(n) % 2 + 1
    x = 80.0 + 15.0 * (np.arange(n) // 2)
    for vehicles, expect_starved, expect_inserted in ((n, 3, 0), (n - 1, 2, 1)):
        state = sim.state_from_arrays(quiet_params, x[:vehicles], np.full(vehicles, 20.0), lanes[:vehicles])
        state = state.replace(backlog=jnp.ones((3,), jnp.int32))
        new, events = step(jax.random.PRNGKey(0), state, quiet_params)
        assert int(np.sum(np.asarray(events.collided))) == 0 and int(np.sum(np.asarray(events.exited))) == 0
        assert int(new.counters.slot_starved) == expect_starved
        assert int(np.sum(np.asarray(events.inserted))) == expect_inserted
        assert np.asarray(new.backlog).tolist() == ([1, 1, 1] if expect_inserted == 0 else [0, 1, 1])
        m = step_metrics(quiet_params, state, new, events, sim.num_lanes)
        assert int(m["count_slot_starved"]) == expect_starved
        summary = summarize({k: np.asarray(v)[None] for k, v in m.items()}, 1, 1, 0.1)
        assert summary["slot_starved"] == expect_starved
    assert "traffic.max_vehicles = 32" in slot_starved_warning(3.0, 32)
    assert slot_starved_warning(0.0, 32) is None

