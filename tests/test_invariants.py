"""Invariants of the road model over random seeds, demands and penetration rates (hypothesis)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from zmerge_jax.rollout import scan_steps

STEPS = 400


@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1),
       mainline_flow=st.floats(0.0, 6000.0),
       ramp_flow=st.floats(0.0, 2500.0),
       penetration_rate=st.floats(0.0, 1.0),
       overtake_right=st.booleans())
def test_invariants_hold_on_random_traffic(small, invariant_run, seed, mainline_flow, ramp_flow, penetration_rate,
                                           overtake_right):
    sim, params, _ = small
    f32 = jnp.float32
    params = params.replace(
        traffic=params.traffic.replace(mainline_flow=f32(mainline_flow), ramp_flow=f32(ramp_flow),
                                       penetration_rate=f32(penetration_rate)),
        driver=params.driver.replace(overtake_right=f32(overtake_right)))
    final, (metrics, traj) = invariant_run(params, jax.random.PRNGKey(seed))
    x, v, lane, active = (np.asarray(a) for a in (traj.x, traj.v, traj.lane, traj.active))
    veh = final.vehicles
    d, road = params.driver, params.road

    # No NaN or infinity anywhere in the state, except +inf in lc_advice, which means "no advice" (types.py).
    for path, leaf in jax.tree_util.tree_leaves_with_path(final):
        leaf = np.asarray(leaf, dtype=float)
        if jax.tree_util.keystr(path).endswith(".lc_advice"):
            assert not np.isnan(leaf).any() and (leaf >= 0.0).all(), "lc_advice: a speed >= 0 or +inf (none)"
        else:
            assert np.all(np.isfinite(leaf)), jax.tree_util.keystr(path)
    # Speeds within [0, limit].
    assert (v[active] >= 0.0).all() and (v[active] <= float(road.speed_limit) + 1e-4).all()
    # Vehicles are conserved: inserted = exited + removed + on the road.
    c = final.counters
    assert int(c.inserted) == int(c.exited) + int(c.collided) + int(np.sum(np.asarray(veh.active)))
    assert int(np.sum(np.asarray(metrics["inserted"]))) == int(c.inserted)
    assert int(c.ramp_success) + int(c.ramp_failed) <= int(c.ramp_inserted)
    # No two vehicles overlap in a lane after a step (overlaps are collisions and were removed).
    key = np.where(active, lane * 10_000.0 + x, np.inf)
    order = np.argsort(key, axis=1)
    xs, ls, acts = (np.take_along_axis(a, order, axis=1) for a in (x, lane, active))
    same = acts[:, 1:] & acts[:, :-1] & (ls[:, 1:] == ls[:, :-1])
    gaps = xs[:, 1:] - float(d.length) - xs[:, :-1]
    assert (gaps[same] >= 0.0).all()
    # Lane 0 only between the ramp start and the dead end; the mainline never moves onto it.
    on0 = active & (lane == 0)
    assert (x[on0] - float(d.length) >= float(road.ramp_start) - 1e-3).all()
    assert (x[on0] <= float(road.accel_lane_end) + 1e-4).all()
    lanes_final = np.asarray(veh.lane)[np.asarray(veh.active)]
    assert ((lanes_final >= 0) & (lanes_final < sim.num_lanes)).all()
    assert np.asarray(veh.from_ramp)[np.asarray(veh.active) & (np.asarray(veh.lane) == 0)].all()
    # Exits happen only at the end of the mainline.
    assert (x[active & (lane >= 1)] < float(road.length) + float(road.speed_limit) * 0.1 + 1e-3).all()



@pytest.fixture(scope="module")
def invariant_run(small):
    sim, _, _ = small

    @jax.jit
    def run(params, key):
        key_reset, key_run = jax.random.split(key)
        state = sim.reset(key_reset, params)
        return scan_steps(sim, params, state, key_run, STEPS, record=True)
    return run
