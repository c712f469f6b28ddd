"""Compacted slot views (``compaction``): a batch stepped on views gives what stepping all slots gives."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from zmerge_jax import compaction
from zmerge_jax.agents.reference import random_policy
from zmerge_jax.config import load_config
from zmerge_jax.env import MergeEnv
from zmerge_jax.rollout import ChunkedRollout, rollout, scan_env_steps, scan_env_steps_envs, scan_steps_envs
from zmerge_jax.simulator import Simulator

from conftest import DEFAULT_CONFIG

ENVS = 16      # small batches: view_min_envs is lowered to 1 so that they are compacted
SLOTS = 48     # slots per road (jams at 1.5x demand need more than the views)
VIEW = 20
SMALL = 12     # the smaller view tier
SIM_RUNS = pytest.mark.xdist_group("compaction_sim_runs")  # one worker builds the module's rollouts once (make test: -n 2)


def _config(*overrides):
    return load_config(DEFAULT_CONFIG, [f"traffic.max_vehicles={SLOTS}", f"sim.view_slots={VIEW}", f"sim.small_view_slots={SMALL}",
                                        "sim.view_min_envs=1", "sim.view_large_share=0.25", *overrides])


def _leaves(tree):
    return [(jax.tree_util.keystr(p), np.asarray(v)) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _fits(sim, states):
    return np.asarray(jax.vmap(lambda a: compaction.fits_view(a, sim.view_slots, sim.num_lanes))(states.vehicles.active))


@pytest.fixture(scope="module")
def sim_runs():
    """(compacted sim, per-step fits, final states and metrics with views, the same without) at 1.5x demand."""
    cfg = _config("traffic.penetration_rate=0.0", "traffic.mainline_flow=5400", "traffic.ramp_flow=1350")
    sim, params = Simulator.from_config(cfg)
    off = dataclasses.replace(sim, view_slots=0)
    on = rollout(sim, jax.random.PRNGKey(3), params, ENVS, 400)
    plain = rollout(off, jax.random.PRNGKey(3), params, ENVS, 400)
    return sim, params, on, plain


ACCEL_ATOL = 1e-4  # m/s^2: a slot's acceleration is (v' - v) / dt, so an ulp of a speed (3.8e-6 at 32 m/s) is 3.8e-5


def _assert_same(tree, ref, rtol, atol, jerk_rtol=None):
    """Discrete leaves exactly; floats to ``rtol``/``atol``: XLA fuses the smaller shapes differently, which can
    move a float by an ulp (``keep_right`` here; at the default 128 slots and 48-slot views the simulator's
    results were bit-identical, BENCHMARKS.md). ``jerk_rtol``: the summed |jerk| (a second difference of speed
    over the step, so an ulp of a speed is 1 / dt^2 = 100 of its ulps) to this instead, where given. The slots'
    acceleration (a difference of speeds over dt) to at least ``ACCEL_ATOL``: measured 1.9e-5 apart for one slot of
    256 once ``idm.free_term`` squares (session 21), one ulp of its speed."""
    for (name, a), (_, b) in zip(_leaves(tree), _leaves(ref)):
        if a.dtype.kind == "f":
            tol = jerk_rtol if jerk_rtol is not None and "jerk" in name else rtol
            np.testing.assert_allclose(a, b, rtol=tol, atol=max(atol, ACCEL_ATOL) if name.endswith(".accel") else atol,
                                       err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


@SIM_RUNS
def test_views_equal_all_slots(sim_runs):
    """Every field of every slot (empty ones too), every counter and every per-step metric: discrete ones exactly,
    floats to 1e-4 relative: on all 128 slots the strategic advice is computed on the acceleration lane's
    candidates, on a view on every slot (``strategic.CANDIDATE_SHARE``), which rounds differently (measured
    largest difference 1.9e-4 in a step's summed |jerk| of 8 m/s^3, 2026-12-16; 6.8e-4 of 31 m/s^3, with the
    next-edge leader's follow speed, 2026-12-21: summed |jerk| to 2e-3)."""
    _, _, on, plain = sim_runs
    _assert_same(on, plain, rtol=1e-4, atol=1e-3, jerk_rtol=2e-3)


@SIM_RUNS
def test_the_rollout_used_views_and_the_fallback(sim_runs):
    """The check above covers every branch: steps where enough roads fit the smaller views, steps where they
    fit only the larger ones, jammed steps where too many fit neither (all slots), and roads too full for a
    view in any."""
    sim, _, (final, metrics), _ = sim_runs
    active = np.asarray(metrics["active"])  # (E, T) vehicles on each road after each step
    n_view, _ = compaction.bucket_sizes(ENVS, sim.large_share)
    fit = (active <= VIEW - sim.num_lanes).sum(axis=0)  # an upper bound on the roads that fit
    fit_small = (active <= SMALL - sim.num_lanes).sum(axis=0)
    assert (fit_small >= n_view).sum() > 20     # steps that could go on the smaller views
    assert ((fit >= n_view) & (fit_small < n_view)).sum() > 20  # ... that must take the larger ones
    assert (fit >= n_view).sum() > 50           # steps that could go on views
    assert (fit < n_view).sum() > 50            # steps that must fall back
    assert active.max() > VIEW                  # roads beyond any view
    assert not _fits(sim, final).all()


def test_fits_view_needs_every_vehicle_in_the_first_slots_and_room_per_lane():
    active = np.zeros(12, bool)
    active[:4] = True
    assert compaction.fits_view(active, 8, 3)       # 4 vehicles, 4 free of 8
    assert not compaction.fits_view(active, 6, 3)   # 2 free of 6: no room for three insertions
    active[9] = True
    assert compaction.fits_view(active, 10, 3)      # 5 vehicles, all in the first 10 slots, 5 free there
    assert not compaction.fits_view(active, 9, 3)   # the vehicle in slot 9 is past a 9-slot view
    assert not compaction.fits_view(active, 7, 2)


def test_bucket_sizes():
    assert compaction.bucket_sizes(1024, 0.125) == (896, 128)
    assert compaction.bucket_sizes(4, 0.125) == (3, 1)
    assert compaction.bucket_sizes(1, 0.5) == (0, 1)


@SIM_RUNS
def test_step_envs_with_batched_params_traces_once(sim_runs):
    sim, params, _, _ = sim_runs
    batched = jax.tree.map(lambda x: np.broadcast_to(x, (ENVS,) + np.shape(x)), params)
    states = jax.vmap(sim.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), ENVS), params)
    traces = []

    def run(s, k, p):
        traces.append(1)
        return scan_steps_envs(sim, p, s, k, 3, params_batched=True)

    f = jax.jit(run)
    out1 = f(states, jax.random.split(jax.random.PRNGKey(1), ENVS), batched)
    f(out1[0], jax.random.split(jax.random.PRNGKey(2), ENVS), batched)
    assert len(traces) == 1


def test_environment_on_views_matches_all_slots():
    """The multi-agent step (random actions, auto-reset after 120 steps, RSU latency), on one view tier: the
    environment steps its roads through the same ``compaction`` call whatever the tiers (both tiers are checked on
    the simulator above), and each tier is one more copy of the whole step to compile (measured 18 s of 67 s)."""
    cfg = _config("env.episode_steps=120", "v2x.latency_steps=1", "sim.small_view_slots=0")
    env, params = MergeEnv.from_config(cfg)
    off = dataclasses.replace(env, sim=dataclasses.replace(env.sim, view_slots=0))
    policy = random_policy(env)
    carry = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), ENVS), params)
    keys = jax.random.split(jax.random.PRNGKey(1), ENVS)
    steps = 250
    on = jax.jit(lambda c, k: scan_env_steps_envs(env, policy, params, c, k, steps))(carry, keys)
    ref = jax.jit(lambda c, k: jax.vmap(lambda cc, kk: scan_env_steps(off, policy, params, cc, kk, steps))(c, k))(
        carry, keys)
    assert np.asarray(on[1][0]["agent_steps"]).sum() > 1000
    _assert_same(on, ref, rtol=1e-4, atol=1e-3)


def test_chunked_rollout_block_by_block_equals_all_at_once(small):
    sim, params, _ = small
    results = []
    for block in (0, 4):
        run = ChunkedRollout(dataclasses.replace(sim, block_envs=block), params, 8, 60, record_env0=True)
        results.append(run.run_chunk(run.reset(jax.random.PRNGKey(0)), jax.random.PRNGKey(1)))
    _assert_same(results[0], results[1], rtol=1e-6, atol=1e-4)


def test_rollout_is_the_chunked_path_kept_per_environment(small):
    """``rollout`` runs what ``ChunkedRollout`` runs (``run_envs``) with the same keys, keeping each environment's
    metrics; in blocks and with per-environment parameters it gives the same. Discrete fields are equal; floats
    to an ulp (``ChunkedRollout`` compiles the parameters in as constants, ``rollout`` takes them as arguments:
    measured one speed of 256 off by 2.4e-7)."""
    sim, params, _ = small
    key = jax.random.PRNGKey(5)
    k_reset, k_run = jax.random.split(key)
    chunked = ChunkedRollout(sim, params, 8, 60)
    final_c, sums, _ = chunked.run_chunk(chunked.reset(k_reset), k_run)
    final, metrics = rollout(sim, key, params, 8, 60)
    assert np.asarray(metrics["active"]).shape == (8, 60) and np.asarray(metrics["active"]).sum() > 100
    _assert_same(final, final_c, rtol=1e-6, atol=1e-5)
    _assert_same({k: np.asarray(v).sum(axis=0) for k, v in metrics.items()}, sums, rtol=1e-6, atol=1e-3)
    batched = jax.tree.map(lambda x: np.broadcast_to(x, (8,) + np.shape(x)), params)
    blocked = rollout(dataclasses.replace(sim, block_envs=4), key, batched, 8, 60, params_batched=True)
    _assert_same(blocked, (final, metrics), rtol=1e-6, atol=1e-4)
