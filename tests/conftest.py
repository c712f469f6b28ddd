"""Shared fixtures: one small simulator compiled once per test session (JAX compile time dominates)."""
from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax  # noqa: E402
import pytest  # noqa: E402

from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.simulator import Simulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "default.yaml"
SMALL_SLOTS = 32


@pytest.fixture(scope="session")
def default_cfg():
    return load_config(DEFAULT_CONFIG)


@pytest.fixture(scope="session")
def small(default_cfg):
    """(sim, params, jitted step) with 32 slots and the default scenario, PR 0."""
    cfg = load_config(DEFAULT_CONFIG, [f"traffic.max_vehicles={SMALL_SLOTS}", "traffic.penetration_rate=0.0"])
    sim, params = Simulator.from_config(cfg)
    return sim, params, jax.jit(sim.step)


@pytest.fixture(scope="session")
def quiet_params(small):
    """Default params with no arrivals, for hand-built scenarios."""
    _, params, _ = small
    return params.replace(traffic=params.traffic.replace(mainline_flow=params.traffic.mainline_flow * 0,
                                                         ramp_flow=params.traffic.ramp_flow * 0))


@pytest.fixture(scope="session")
def full(default_cfg):
    """(sim, params, jitted step) with the default 128 slots, PR 0."""
    cfg = load_config(DEFAULT_CONFIG, ["traffic.penetration_rate=0.0"])
    sim, params = Simulator.from_config(cfg)
    return sim, params, jax.jit(sim.step)
