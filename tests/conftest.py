"""Shared fixtures: one small simulator compiled once per test session (JAX compile time dominates)."""
from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

# One JAX persistent compilation cache for the whole run: the two xdist workers and the processes tests start (CLI
# runs, SUMO workers) compile many of the same programs (the simulator's step at the same shapes, a policy's
# network); one compiled in one of them is loaded by the others. A fresh folder per run, made by the first process
# (the xdist controller; its workers and subprocesses inherit the variables) and removed at its end;
# ZMERGE_TEST_JAX_CACHE=off runs without it. A cache changes no result, only compile time (the same executable).
CACHE_ENV = "ZMERGE_TEST_JAX_CACHE"
CACHE_MIN_COMPILE_S = "0.2"   # s: programs that compile faster are not worth the disk round trip
if os.environ.get(CACHE_ENV, "") != "off":
    if not os.environ.get(CACHE_ENV):
        import tempfile

        os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="zmerge-test-jax-cache-")
        os.environ[CACHE_ENV + "_OWNER"] = str(os.getpid())
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ[CACHE_ENV])
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", CACHE_MIN_COMPILE_S)
    os.environ.setdefault("ZMERGE_JAX_CACHE", os.environ[CACHE_ENV])   # zmerge render's own cache (apps/render.py)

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


def pytest_unconfigure(config):
    """The process that made the run's compilation cache removes it."""
    if os.environ.get(CACHE_ENV + "_OWNER") == str(os.getpid()):
        import shutil

        shutil.rmtree(os.environ[CACHE_ENV], ignore_errors=True)
