"""Shared fixtures: one small simulator compiled once per test session (JAX compile time dominates)."""
from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402

# One JAX persistent compilation cache for the whole run: this process, the xdist workers and every process a test
# starts (SUMO units, notebook kernels, CLI runs) inherit these variables, so a program compiled in one of them (the
# same simulator, twin or trainer at the same shapes) is read back, not compiled again, in the others. A cache
# changes no result: it holds the executable XLA would build. The folder is made by the first process (the xdist
# controller) and removed by it at the end; ZMERGE_TEST_JAX_CACHE=off runs without it.
CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
CACHE_MIN_COMPILE_S = "0.2"  # shorter compiles are not worth a file (eager ops compile in milliseconds)
CACHE_STATS = "hits-{pid}.json"
_OWN_CACHE = None
if os.environ.get("ZMERGE_TEST_JAX_CACHE", "on") != "off" and not os.environ.get(CACHE_ENV):
    _OWN_CACHE = tempfile.mkdtemp(prefix="zmerge-test-jax-cache-")
    os.environ[CACHE_ENV] = _OWN_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", CACHE_MIN_COMPILE_S)

import jax  # noqa: E402
import pytest  # noqa: E402

from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.simulator import Simulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "default.yaml"
SMALL_SLOTS = 32
_SAVED = {"hits": 0, "saved_s": 0.0}


def _on_event(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _SAVED["hits"] += 1


def _on_duration(event, duration, **_):
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        _SAVED["saved_s"] += duration


if os.environ.get(CACHE_ENV):
    jax.monitoring.register_event_listener(_on_event)
    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def pytest_sessionfinish(session):
    """Each process that imported this file writes what the shared cache saved it (this one included)."""
    folder = os.environ.get(CACHE_ENV)
    if folder and os.path.isdir(folder):
        Path(folder, CACHE_STATS.format(pid=os.getpid())).write_text(json.dumps(_SAVED))


def pytest_terminal_summary(terminalreporter):
    folder = os.environ.get(CACHE_ENV)
    if not folder or not os.path.isdir(folder):
        return
    stats = [json.loads(p.read_text()) for p in Path(folder).glob(CACHE_STATS.format(pid="*"))]
    hits, saved = sum(s["hits"] for s in stats), sum(s["saved_s"] for s in stats)
    terminalreporter.write_line(f"JAX compilation cache (shared by the test processes): {hits} programs read back "
                                f"instead of compiled, {saved:.0f} s of compile saved")


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the process that made the folder removes it
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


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
