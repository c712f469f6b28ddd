"""Score a policy in SUMO: one closed-loop run per seed, seeds in parallel processes, results never lost.

``run_seed`` drives one ``SumoMergeEnv`` for the scenario's duration with a policy
``policy(key, obs, state, params) -> HybridAction`` (the reference policies of
``zmerge_jax.agents.reference`` or a checkpoint's, through ``zmerge_jax.policy.load_policy``)
and returns the summary of ``zmerge_jax.metrics.summarize`` and ``summarize_agents`` (rewards, the
profiler's replacements) on the fast simulator's per-step rows (``rollout.env_step_metrics``), plus
latencies: *decision* = the policy's forward pass for all agents of the step with the profiler and the
decoding of its actions (one compiled call, ``SumoMergeEnv.decider``, until its result is ready),
*closed-loop step* = everything of one step (policy, profiler and decoding, libsumo control,
``simulationStep``, reading SUMO back, reward, observation and metrics). The first step is left out of
the latencies (it compiles).

With ``EvalSpec.trace`` a run also records where ramp vehicles merge (``zmerge_jax.metrics.merge_stats``
per step: ``merge_bin_<i>`` and ``merge_x_sum`` columns, ``merge_x_mean_m`` and ``merge_share`` in the
summary) and every vehicle's trajectory (``seed_<n>_trajectory.npz``: x, v, lane, active per step and slot),
for the sim-to-sim comparison (``sumo_validate.sweeps``).

``run_seeds`` runs seeds in separate processes (``spawn``; libsumo is one SUMO per process), at most
``workers`` at a time, each on a CPU core of its own (``pin_to_core``, ``SumoSettings.pin_cpu``), or as Ray
tasks (``backend="ray"``, not pinned). Each finished seed writes
``seed_<n>.json`` and ``seed_<n>_series.csv`` at once; ``results.json`` (per-seed summaries, mean and
std over the finished seeds, failures) is rewritten whenever a seed finishes. A seed that raises or whose
process dies is reported with its error; the others go on.
"""
from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import queue
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sumo_validate.settings import SumoSettings

PROGRESS_EVERY = 100  # steps between progress messages of a worker
POLL_S = 0.2          # s between looks at the workers
MS = 1e3
LATENCY_QUANTILES = (50, 90)
WORKER_NAME = "sumo-eval-seed-"  # + seed: the name of a seed's process


class EvalError(RuntimeError):
    """An evaluation that cannot start (bad checkpoint, bad arguments)."""


@dataclass(frozen=True)
class EvalSpec:
    """Everything a worker needs to rebuild the run (it is pickled to each process)."""

    config: str | None = None           # YAML config of the scenario (reference policies)
    overrides: tuple = ()               # section.key=value, applied last
    policy: str | None = "rule"         # a reference policy, or None with a checkpoint
    checkpoint: str | None = None       # a trainer's run directory or checkpoint file
    duration: float = 300.0             # s per seed
    settings: SumoSettings = field(default_factory=SumoSettings)
    trace: bool = False                 # also where ramp vehicles merge, and the vehicles' trajectories (sim2sim)


def load_checkpoint_policy(path: str, capacity: int | None = None):
    """``(Config, policy)`` from ``zmerge_jax.policy.load_policy``, with clear errors.

    ``capacity``: the number of vehicle slots the policy will see when it differs from the checkpoint's.
    """
    from zmerge_jax.policy import CheckpointError, load_policy

    p = Path(path)
    if not p.exists():
        raise EvalError(f"checkpoint not found: {p}")
    try:
        return load_policy(p) if capacity is None else load_policy(p, capacity=capacity)
    except CheckpointError as err:
        raise EvalError(f"cannot use checkpoint {p}: {err}") from None
    except OSError as err:
        raise EvalError(f"cannot read checkpoint {p}: {err}") from None


def resolve(spec: EvalSpec):
    """``(Config, policy)`` of ``spec``: the checkpoint's config (or ``spec.config``) with the overrides."""
    from zmerge_jax.config import Config, apply_overrides, from_dict, load_config, to_dict

    if spec.checkpoint:
        trained, policy = load_checkpoint_policy(spec.checkpoint)
        cfg = from_dict(Config, apply_overrides(to_dict(trained), list(spec.overrides)))
        if cfg.env.method != trained.env.method:
            raise EvalError(f"checkpoint {spec.checkpoint} holds a {trained.env.method!r} policy; it cannot be scored "
                            f"as {cfg.env.method!r} (drop the env.method override)")
        if cfg.traffic.max_vehicles != trained.traffic.max_vehicles:  # the policy packs agents into that many rows
            _, policy = load_checkpoint_policy(spec.checkpoint, capacity=cfg.traffic.max_vehicles)
        return cfg, policy
    from zmerge_jax.agents.reference import POLICIES
    from zmerge_jax.env import MergeEnv

    cfg = load_config(spec.config, list(spec.overrides))
    if spec.policy not in POLICIES:
        raise EvalError(f"unknown policy {spec.policy!r}; allowed: {', '.join(POLICIES)}")
    return cfg, POLICIES[spec.policy](MergeEnv.from_config(cfg)[0])




def step_keys(key, num_steps: int) -> np.ndarray:
    """(T, 2, key) host array of each step's (policy key, step key): ``key, k_policy, k_step = split(key, 3)``
    step after step, computed in one compiled scan instead of a dispatch per step."""
    import jax

    def body(k, _):
        k, k_policy, k_step = jax.random.split(k, 3)
        return k, jax.numpy.stack([k_policy, k_step])

    return np.asarray(jax.jit(lambda k: jax.lax.scan(body, k, None, length=num_steps)[1])(key))


def pin_to_core(core: int = 0) -> int | None:
    """Run this process on one CPU core (the ``core``-th it may use, modulo their number), if JAX has not started in
    it.

    A seed's process makes three small compiled calls per step; XLA's CPU runtime hands their work to a pool of
    threads, one per core the process may use, and on this 2-core machine moving it between the cores cost more
    than it saved (the closed-loop step, BENCHMARKS.md 2026-12-16 twin13). Pinned before JAX starts, the pools
    are sized for one core. Where JAX's backend has started (e.g. a test process) this would pin the calling thread
    only, so it does nothing. Returns the core, or None. The results are the same either way."""
    import sys

    if not hasattr(os, "sched_setaffinity") or ("jax" in sys.modules and _jax_started()):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    core = allowed[core % len(allowed)]
    os.sched_setaffinity(0, {core})
    return core


def _jax_started() -> bool:
    from jax._src import xla_bridge  # no public API tells whether the backend (and its threads) exists yet

    return getattr(xla_bridge, "backends_are_initialized", lambda: True)()


def run_seed(spec: EvalSpec, seed: int, progress=None, observer=None, core: int | None = None) -> dict:
    """One closed-loop SUMO run; returns ``{"seed", "summary", "series"}`` (series: name -> (T,) array).

    ``progress`` (optional): a queue that receives ``(seed, steps done since the last message)``.
    ``observer`` (optional): called after each step with ``(state before the step, action, info)``.
    ``core`` (a local worker's, with ``spec.settings.pin_cpu``): the process runs on that core (``pin_to_core``).
    """
    if core is not None and spec.settings.pin_cpu:
        pin_to_core(core)
    import jax

    from zmerge_jax.metrics import merge_stats, summarize, summarize_agents, traffic_summary
    from zmerge_jax.rollout import Trajectory
    from sumo_validate.env import SumoMergeEnv

    cfg, policy = resolve(spec)
    t_start = time.perf_counter()
    with SumoMergeEnv(cfg, spec.settings, spec.duration) as twin:
        params = twin.params
        obs, _ = twin.reset(seed)
        # the policy (with the profiling and decoding of its action: SumoMergeEnv.decider) and the trace read the
        # state packed; the observer gets it unpacked
        decide = twin.decider(policy)
        trace_fn = twin.on_state(lambda state, p, events: (merge_stats(p, state.sim, events), (
            state.sim.vehicles.x, state.sim.vehicles.v, state.sim.vehicles.lane, state.sim.vehicles.active)))
        keys = step_keys(jax.random.PRNGKey(seed), twin.num_steps)
        rows, decision_s, step_s, merges, traj = [], [], [], [], []
        for t in range(twin.num_steps):
            key_policy, key_step = keys[t]
            if observer is not None:
                state_before, ids_before = twin.state, twin.vehicle_ids
            t0 = time.perf_counter()
            decision = jax.block_until_ready(decide(twin.packed_state, key_policy, obs))
            t1 = time.perf_counter()
            obs, info = twin.advance(key_step, decision)
            t2 = time.perf_counter()
            rows.append(info["metrics_row"])  # rollout.env_step_metrics, on the device until the run ends
            if spec.trace:
                merge, vehicles = jax.device_get(trace_fn(twin.packed_state, params, twin.events()))
                merges.append(merge)
                traj.append(vehicles)
            if observer is not None:
                info.update(reward_terms=twin.outcome()[2], sim_state=twin.state.sim, vehicle_ids=ids_before,
                            events=twin.events(), metrics=twin.metrics(info["metrics_row"]))  # as step's info
                observer(state_before, decision.action, info)
            decision_s.append(t1 - t0)
            step_s.append(t2 - t0)
            if progress is not None and (t + 1) % PROGRESS_EVERY == 0:
                progress.put((seed, PROGRESS_EVERY))
        teleports = twin.teleports
        series = twin.metrics(np.stack(jax.device_get(rows)).astype(np.float64))
    series["decision_ms"] = np.array(decision_s) * MS
    series["step_ms"] = np.array(step_s) * MS
    # the series carry every counter's per-step increase (``count_*``), as the fast simulator's do
    if spec.trace:
        series["merge_x_sum"] = np.array([m["merge_x_sum"] for m in merges])
        series["merge_bins"] = np.stack([m["merge_bins"] for m in merges])
        summary = traffic_summary(series, 1, len(rows), cfg.sim.step_length)
    else:
        summary = summarize(series, 1, len(rows), cfg.sim.step_length)
    summary.update(summarize_agents(series))
    summary.update(seed=seed, method=cfg.env.method, penetration_rate=cfg.traffic.penetration_rate,
                   teleports=teleports, wall_s=time.perf_counter() - t_start)
    for name in ("decision_ms", "step_ms"):
        timed = series[name][1:] if len(rows) > 1 else series[name]  # step 0 compiles
        for q in LATENCY_QUANTILES:
            summary[f"{name}_p{q}"] = float(np.percentile(timed, q))
    result = dict(seed=seed, summary=summary, series=series)
    if spec.trace:
        result["trajectory"] = Trajectory(*(np.stack(a) for a in zip(*traj)))
    return result


# --------------------------------------------------------------------------------------------------
# Writing results
# --------------------------------------------------------------------------------------------------
def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_seed(out: Path, result: dict) -> None:
    """``seed_<n>_series.csv`` (one row per step) and ``seed_<n>.json`` (the summary), each written atomically."""
    seed, series = result["seed"], dict(result["series"])
    bins = series.pop("merge_bins", None)
    if bins is not None:  # one column per bin
        series.update({f"merge_bin_{i}": bins[:, i] for i in range(bins.shape[1])})
    names = list(series)
    table = np.column_stack([series[k] for k in names])
    csv = out / f"seed_{seed}_series.csv"
    tmp = csv.with_name(csv.name + ".tmp")
    np.savetxt(tmp, table, delimiter=",", header=",".join(names), comments="", fmt="%.6g")
    os.replace(tmp, csv)
    if "trajectory" in result:
        tmp = out / f"seed_{seed}_trajectory.tmp.npz"
        np.savez_compressed(tmp, **{f.name: getattr(result["trajectory"], f.name)
                                    for f in dataclasses.fields(result["trajectory"])})
        os.replace(tmp, out / f"seed_{seed}_trajectory.npz")
    _atomic_write(out / f"seed_{seed}.json", json.dumps(result["summary"], indent=2, default=float))


def aggregate(summaries: list) -> dict:
    """Mean and std (ddof 1; 0 for one seed) over seeds of every numeric figure."""
    out = {}
    for key in summaries[0] if summaries else ():
        values = [s[key] for s in summaries if isinstance(s.get(key), (int, float)) and not isinstance(s.get(key), bool)]
        if len(values) != len(summaries) or key == "seed":
            continue
        arr = np.asarray(values, dtype=np.float64)
        finite = arr[np.isfinite(arr)]
        out[key] = dict(mean=float(finite.mean()) if finite.size else math.nan,
                        std=float(finite.std(ddof=1)) if finite.size > 1 else 0.0, n=int(finite.size))
    return out


def mean_and_std(results: dict) -> dict:
    """``{"mean": {figure: mean}, "std": {figure: std}}`` over the finished seeds of ``run_seeds``' results."""
    agg = results["aggregate"]
    return dict(mean={k: v["mean"] for k, v in agg.items()}, std={k: v["std"] for k, v in agg.items()})


def write_results(out: Path, spec: EvalSpec, seeds: list, summaries: dict, failures: dict) -> dict:
    done = [summaries[s] for s in sorted(summaries)]
    results = dict(spec=asdict(spec), seeds=list(seeds), finished=sorted(summaries), failed=failures,
                   per_seed=done, aggregate=aggregate(done))
    _atomic_write(out / "results.json", json.dumps(results, indent=2, default=str))
    return results


# --------------------------------------------------------------------------------------------------
# Running seeds
# --------------------------------------------------------------------------------------------------
def _worker(spec: EvalSpec, seed: int, out: str, progress, core: int) -> None:
    try:
        write_seed(Path(out), run_seed(spec, seed, progress, core=core))
    except BaseException:
        _atomic_write(Path(out) / f"seed_{seed}.error.txt", traceback.format_exc())
        raise


def _drain(channel, on_progress) -> None:
    """Pass on every progress message waiting in one worker's queue."""
    try:
        while True:
            on_progress(*channel.get_nowait())
    except queue.Empty:
        pass


_cores_lock = threading.Lock()
_cores_in_use: dict = {}  # core index -> this process's running workers on it (run_seeds may run in threads)


def _take_core() -> int:
    """The core index (``pin_to_core``) for a new worker: the one with the fewest of this process's workers, so
    that each running worker has a core of its own while there are as many cores (also across ``run_seeds``
    calls in threads, as ``zmerge reproduce`` makes them)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    with _cores_lock:
        core = min(range(cores), key=lambda c: (_cores_in_use.get(c, 0), c))
        _cores_in_use[core] = _cores_in_use.get(core, 0) + 1
        return core


def _give_core(core: int) -> None:
    with _cores_lock:
        _cores_in_use[core] -= 1


def _run_local(spec, seeds, out: Path, workers: int, on_progress, on_done) -> None:
    """Each worker reports progress on a queue of its own: a worker killed while it writes (holding the queue's
    lock) can then only break its own channel, never block the others (a shared queue did: the surviving
    worker hung at exit, waiting for the lock its killed neighbour held)."""
    ctx = multiprocessing.get_context("spawn")  # no fork after JAX has started; one libsumo per process
    waiting, running, channels, cores = list(seeds), {}, {}, {}
    try:
        while waiting or running:
            while waiting and len(running) < workers:
                seed = waiting.pop(0)
                channels[seed] = ctx.Queue()
                cores[seed] = _take_core()
                proc = ctx.Process(target=_worker, args=(spec, seed, str(out), channels[seed], cores[seed]),
                                   daemon=True, name=f"{WORKER_NAME}{seed}")
                proc.start()
                running[seed] = proc
            time.sleep(POLL_S)
            for seed, proc in list(running.items()):
                _drain(channels[seed], on_progress)
                if proc.exitcode is None:
                    continue
                if proc.exitcode == 0:
                    _drain(channels[seed], on_progress)  # what it wrote just before it ended
                proc.join()
                del running[seed]
                _give_core(cores.pop(seed))
                channels.pop(seed).close()
                result_file, error_file = out / f"seed_{seed}.json", out / f"seed_{seed}.error.txt"
                if proc.exitcode == 0 and result_file.is_file():
                    on_done(seed, json.loads(result_file.read_text()), None)
                else:
                    error = (error_file.read_text().strip().splitlines() or ["?"])[-1] if error_file.is_file() else None
                    on_done(seed, None, error or f"the worker process died (exit code {proc.exitcode})")
    finally:
        for core in cores.values():  # workers left running (an interrupt): their cores are free again
            _give_core(core)


def _ray_task(spec: EvalSpec, seed: int, out: str) -> dict:
    result = run_seed(spec, seed)
    write_seed(Path(out), result)  # on a shared filesystem; the driver writes the summary again
    return result["summary"]


def _run_ray(spec, seeds, out: Path, on_done) -> None:
    try:
        import ray
    except ImportError:
        raise EvalError("--backend ray needs Ray: pip install -e '.[ray]' (or use --backend local)") from None
    ray.init(ignore_reinit_error=True, log_to_driver=False)
    task = ray.remote(num_cpus=1)(_ray_task)
    pending = {task.remote(spec, seed, str(out)): seed for seed in seeds}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        seed = pending.pop(ready[0])
        try:
            summary = ray.get(ready[0])
        except Exception as err:  # a task that raised or whose worker died
            on_done(seed, None, f"{type(err).__name__}: {str(err).strip().splitlines()[-1] if str(err).strip() else ''}")
        else:
            _atomic_write(out / f"seed_{seed}.json", json.dumps(summary, indent=2, default=float))
            on_done(seed, summary, None)


def run_seeds(spec: EvalSpec, seeds: list, out: Path, workers: int = 2, backend: str = "local",
              show_progress: bool = True, on_progress=None) -> dict:
    """Run every seed; returns the final ``results.json`` content (see the module docstring).

    ``on_progress(seed, steps)``, if given, is called in this process as the local workers report steps done
    (every ``PROGRESS_EVERY`` steps; not with Ray)."""
    from tqdm import tqdm

    from sumo_validate.network import build_scenario

    cfg, _ = resolve(spec)  # fail fast: a bad checkpoint or config is reported once, before any process starts
    build_scenario(cfg, spec.settings, spec.duration)  # built once here, reused by every worker from the cache
    out.mkdir(parents=True, exist_ok=True)
    steps = int(round(spec.duration / cfg.sim.step_length))
    summaries, failures = {}, {}
    bar = tqdm(total=len(seeds) * steps, unit="step", desc=f"sumo-eval {len(seeds)} seeds", disable=not show_progress)

    def progress(seed, n):
        bar.update(n)
        if on_progress is not None:
            on_progress(seed, n)

    def on_done(seed, summary, error):
        if summary is not None:
            summaries[seed] = summary
        else:
            failures[seed] = error
            bar.write(f"sumo-eval: seed {seed} failed: {error}")
        write_results(out, spec, seeds, summaries, failures)

    write_results(out, spec, seeds, summaries, failures)
    try:
        if backend == "ray":
            _run_ray(spec, seeds, out, on_done)
        elif backend == "local":
            _run_local(spec, seeds, out, workers, progress, on_done)
        else:
            raise EvalError(f"unknown backend {backend!r}; allowed: local, ray")
    finally:
        bar.close()
    return write_results(out, spec, seeds, summaries, failures)
