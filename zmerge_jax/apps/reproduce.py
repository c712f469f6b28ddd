"""``zmerge reproduce``: the paper's evaluation in one command, every method x every PR scored in SUMO.

    zmerge reproduce --out results/reproduce [--methods zmerge,baseline1,baseline2,baseline3]
        [--prs 0.05,0.1,0.2,0.4,0.6] [--train-seeds 2] [--sumo-seeds 3] [--first-sumo-seed 5001]
        [--duration 600] [--train-config configs/fast.yaml] [--backend local|ray] [--workers N] [--quick]

1. *Train* every method x training seed in the fast simulator (``zmerge_jax.training.loop.run_training``;
   training seed k is the config's ``seed + k``). ``--train-pr`` says how the penetration rate enters
   training: ``range`` (default) draws it per episode from U(min PR, max PR) (``randomize.penetration_rates``),
   a number trains at that fixed PR (docs/reproduction.md: which was measured better, and why).
2. *Score* every policy in SUMO (``sumo_validate.evaluate.run_seeds``) at every PR x SUMO seed, beside the
   rule and keep policies and ``hv`` (every vehicle human-driven: the keep policy with ``env.method=hv``) on
   the same seeds (``--first-sumo-seed``, 5001 and up: docs/seeds.md).
3. *Report* into ``--out``: ``table.md`` (the paper's table with its numbers beside each cell, queue length,
   comfort, decision latency, the reference policies), the figures as PNG and ``results.json`` (every unit
   with its raw per-seed summary).

Every *unit* (one training run, one SUMO seed of one policy at one PR) lives in ``--out/units/`` under a name
ending in a hash of everything it depends on (the resolved configuration and the arguments); it writes
``unit.json`` when it has finished. A rerun with the same arguments skips finished units; Ctrl-C or a killed
worker loses only the units in flight (an interrupted training run resumes from its last checkpoint). A unit
that fails is reported with its error in the table's footnote and in ``results.json``; the others go on.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import queue
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

METHODS = ("zmerge", "baseline1", "baseline2", "baseline3")
REFERENCES = ("rule", "keep", "hv")     # hv: the keep policy with env.method=hv (every vehicle human-driven)
LABELS = {"zmerge": "Z-Merge", "baseline1": "Baseline-1", "baseline2": "Baseline-2", "baseline3": "Baseline-3",
          "rule": "rule", "keep": "keep", "hv": "all HV"}
COLORS = {"zmerge": "tab:green", "baseline1": "tab:blue", "baseline2": "tab:red", "baseline3": "tab:purple",
          "rule": "black", "keep": "tab:gray", "hv": "tab:brown"}
UNIT_VERSION = 1                        # part of every unit's hash: change when a unit's meaning changes
DONE_FILE = "unit.json"
PROFILE_TIMES = (200.0, 290.0, 360.0)   # s: vehicles injected near these times (the paper's comfort figure)
PROFILE_WINDOW = 5.0                    # s either side of each profile time
TRAIN_TASK_CPUS = 2                     # CPUs a Ray training task asks for (XLA uses every core it is given)
MIN_DURATION = 400.0                    # s: the 360 s profiles need the vehicles to have passed the segment
FIGURE_PR = 0.6                         # the PR of the time-series figures (the paper's), or the nearest evaluated

# The paper's "Effect of PRs on the performance of Z-Merge and Baselines": PR -> (efficiency m/s, AV collision
# rate %, ramp success rate %), each (mean, std).
PAPER_TABLE = {
    "zmerge": {0.05: ((10.65, 0.86), (6.27, 3.79), (16.46, 6.84)), 0.1: ((12.31, 1.42), (5.31, 3.20), (25.31, 7.63)),
               0.2: ((16.38, 1.68), (4.99, 2.01), (51.15, 11.20)), 0.4: ((21.58, 0.91), (4.26, 1.29), (85.23, 4.99)),
               0.6: ((23.28, 0.78), (2.66, 0.88), (93.25, 2.85))},
    "baseline1": {0.05: ((10.24, 0.75), (11.26, 6.88), (7.92, 5.85)), 0.1: ((11.35, 0.87), (9.06, 3.74), (28.19, 5.75)),
                  0.2: ((13.24, 1.29), (6.88, 1.98), (43.42, 5.93)), 0.4: ((17.12, 1.82), (3.52, 1.46), (76.51, 7.90)),
                  0.6: ((18.10, 1.33), (2.14, 0.87), (89.51, 4.75))},
    "baseline2": {0.05: ((9.56, 0.73), (0.00, 0.00), (16.42, 4.10)), 0.1: ((9.43, 0.73), (0.07, 0.31), (20.92, 4.14)),
                  0.2: ((9.41, 0.57), (0.10, 0.32), (28.16, 4.48)), 0.4: ((9.34, 0.72), (0.02, 0.08), (45.47, 5.36)),
                  0.6: ((9.12, 0.91), (0.07, 0.13), (59.36, 5.03))},
    "baseline3": {0.05: ((9.82, 1.02), (6.32, 3.82), (17.50, 5.85)), 0.1: ((9.06, 2.01), (4.95, 2.63), (20.82, 5.20)),
                  0.2: ((12.15, 3.71), (5.01, 1.78), (38.84, 11.10)), 0.4: ((19.61, 2.99), (6.13, 1.69), (73.61, 6.65)),
                  0.6: ((22.38, 1.10), (6.21, 1.35), (82.61, 4.68))},
}
PAPER_KEYS = ("average_speed_mps", "av_collision_rate_pct", "ramp_success_rate_pct")
PAPER_DECISION_MS = dict(mean=11.70, p90_below=16.0)  # the paper's per-step decision time (M4 Pro, 6,000 steps)

# Tables of table.md: (title, [(summary key, column label, format)]); a metric is one more entry of a list.
PAPER_METRICS = [("average_speed_mps", "Efficiency (m/s)", "{:.2f}"), ("av_collision_rate_pct", "Safety (%)", "{:.2f}"),
                 ("ramp_success_rate_pct", "Succ. rate (%)", "{:.1f}")]
# Beside the success rate, which counts only resolved ramp vehicles (docs/metrics.md): the ramp demand served
RAMP_DEMAND_METRICS = [("ramp_served_veh_per_h", "ramp served (veh/h)", "{:.0f}"),
                       ("ramp_waiting_share_pct", "ramp waiting (%)", "{:.1f}")]
MAIN_METRICS = PAPER_METRICS + RAMP_DEMAND_METRICS
MISSING = "-"                           # a cell whose finished units never recorded the key (units of older code)
NO_RESULT = "n/a"                       # a cell without a finished unit, or with no finite value
# {comfort}/{acceptable} in a label: the scenario's metrics.comfort_accel / acceptable_accel (metrics.accel_labels)
TABLES = [
    ("Queue length (vehicles below 2 m/s, mean over time)",
     [("queue_premerge_mean", "pre-merging", "{:.2f}"), ("queue_accel_lane_mean", "acceleration lane", "{:.2f}"),
      ("queue_ramp_mean", "on-ramp", "{:.2f}")]),
    ("Comfort (share of vehicle-steps above the thresholds, mean |jerk|)",
     [("share_above_comfort_pct", "|a|>{comfort} (%)", "{:.1f}"), ("share_above_acceptable_pct", "|a|>{acceptable} (%)", "{:.1f}"),
      ("mean_abs_jerk_mps3", "|jerk| (m/s^3)", "{:.2f}")]),
    ("AV comfort past the warm-up zone (share of AV-steps above the thresholds, mean |jerk|; docs/metrics.md)",
     [("av_past_warmup_share_above_comfort_pct", "AV |a|>{comfort} (%)", "{:.1f}"),
      ("av_past_warmup_share_above_acceptable_pct", "AV |a|>{acceptable} (%)", "{:.1f}"),
      ("av_past_warmup_mean_abs_jerk_mps3", "AV |jerk| (m/s^3)", "{:.2f}")]),
    ("Decision latency (policy forward pass for all agents of a step) and closed-loop step, ms",
     [("decision_ms_p50", "decision p50", "{:.2f}"), ("decision_ms_p90", "decision p90", "{:.2f}"),
      ("step_ms_p50", "step p50", "{:.2f}"), ("step_ms_p90", "step p90", "{:.2f}")]),
]

DEFAULTS = dict(methods=",".join(METHODS), prs="0.05,0.1,0.2,0.4,0.6", train_seeds=2, sumo_seeds=3, duration=600.0,
                train_config="configs/fast.yaml", train_steps=None, train_minutes=None, train_pr="range")
QUICK = dict(methods=",".join(METHODS), prs="0.2,0.6", train_seeds=1, sumo_seeds=1, duration=60.0,
             train_config="configs/smoke.yaml", train_steps=600, train_minutes=None, train_pr="range")


class ReproduceError(ValueError):
    """A bad argument: stops the command before any work, naming the flag and what is allowed."""


# --------------------------------------------------------------------------------------------------
# The plan: arguments checked, units listed
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Plan:
    out: Path
    methods: tuple
    prs: tuple
    train_seeds: int
    sumo_seeds: tuple
    duration: float
    config: str
    train_config: str
    overrides: tuple
    train_pr: str             # "range" or a fixed PR
    train_steps: int | None
    train_minutes: float | None
    backend: str
    workers: int
    quick: bool


@dataclass
class Unit:
    kind: str                 # "train" or "sumo"
    name: str                 # directory name under units/<kind>/ (ends in the hash)
    key: str
    label: str                # method or reference policy
    train_seed: int | None = None
    pr: float | None = None
    sumo_seed: int | None = None
    spec: object = None       # EvalSpec (sumo) or Config (train)
    depends: str | None = None  # name of the training unit a sumo unit scores
    trace: bool = False
    status: str = "pending"   # pending | cached | done | failed
    error: str | None = None
    result: dict = field(default_factory=dict)

    def dir(self, out: Path) -> Path:
        return out / "units" / self.kind / self.name


def _parse_list(text: str, flag: str, kind):
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise ReproduceError(f"{flag} is empty; give a comma-separated list")
    try:
        return tuple(kind(t) for t in items)
    except ValueError:
        raise ReproduceError(f"{flag} must be a comma-separated list of {kind.__name__}s, got {text!r}") from None


def make_plan(args) -> Plan:
    """Check every argument (before any work) and fill the defaults (``--quick``'s where it is given)."""
    base = QUICK if args.quick else DEFAULTS
    get = lambda name: base[name] if getattr(args, name) is None else getattr(args, name)  # noqa: E731
    methods = _parse_list(get("methods"), "--methods", str)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ReproduceError(f"--methods: unknown method {unknown[0]!r}; allowed: {', '.join(METHODS)}")
    prs = _parse_list(get("prs"), "--prs", float)
    bad = [p for p in prs if not 0.0 < p <= 1.0]
    if bad:
        raise ReproduceError(f"--prs: penetration rate {bad[0]} is outside (0, 1]; allowed: 0 < PR <= 1, e.g. 0.05,0.6")
    for flag in ("train_seeds", "sumo_seeds"):
        if int(get(flag)) < 1:
            raise ReproduceError(f"--{flag.replace('_', '-')} must be at least 1, got {get(flag)}")
    duration = float(get("duration"))
    if not duration > 0:
        raise ReproduceError(f"--duration must be > 0 s, got {duration}")
    if duration < MIN_DURATION and not args.quick:
        raise ReproduceError(f"--duration {duration:g} s is too short for the figures: the acceleration profiles of "
                             f"vehicles injected at 360 s need at least {MIN_DURATION:g} s (or pass --quick)")
    train_pr = str(get("train_pr"))
    if train_pr != "range":
        try:
            fixed = float(train_pr)
        except ValueError:
            fixed = -1.0
        if not 0.0 < fixed <= 1.0:
            raise ReproduceError(f"--train-pr must be 'range' or a penetration rate in (0, 1], got {train_pr!r}")
    if args.first_sumo_seed < 1:
        raise ReproduceError(f"--first-sumo-seed must be >= 1 (reported results use 5001 and up), got {args.first_sumo_seed}")
    if args.backend not in ("local", "ray"):
        raise ReproduceError(f"--backend must be local or ray, got {args.backend!r}")
    if args.train_steps is not None and args.train_steps < 1:
        raise ReproduceError(f"--train-steps must be at least 1, got {args.train_steps}")
    if args.train_minutes is not None and not args.train_minutes > 0:
        raise ReproduceError(f"--train-minutes must be > 0, got {args.train_minutes}")
    for flag, path in (("--config", args.config), ("--train-config", get("train_config"))):
        if not Path(path).is_file():
            raise ReproduceError(f"{flag}: config file not found: {path}")
    if args.workers is not None and args.workers < 1:
        raise ReproduceError(f"--workers must be at least 1, got {args.workers}")
    from sumo_validate.settings import import_sumo
    import_sumo()  # SumoNotAvailable names the extra to install
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ReproduceError("--backend ray needs Ray: pip install -e '.[ray]' (or use --backend local)") from None
    n = int(get("sumo_seeds"))
    return Plan(out=Path(args.out), methods=methods, prs=prs, train_seeds=int(get("train_seeds")),
                sumo_seeds=tuple(range(args.first_sumo_seed, args.first_sumo_seed + n)), duration=duration,
                config=str(args.config), train_config=str(get("train_config")), overrides=tuple(args.overrides),
                train_pr=train_pr, train_steps=get("train_steps"), train_minutes=get("train_minutes"),
                backend=args.backend, workers=args.workers or max(1, min(os.cpu_count() or 1, 8)), quick=args.quick)


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _pr_text(pr: float) -> str:
    return f"{pr:g}"


def training_config(plan: Plan, method: str, k: int):
    """The training configuration of ``method`` and training seed ``k``."""
    from zmerge_jax.config import load_config

    base = load_config(plan.train_config)
    extra = [f"env.method={method}", f"seed={base.seed + k}"]
    if plan.train_steps is not None:
        extra.append(f"train.total_steps={plan.train_steps}")
    if plan.train_pr == "range":
        extra += ["randomize.enabled=true", "randomize.driver_spread=0.0", "randomize.demand_spread=0.0",
                  f"randomize.penetration_rates=[{min(plan.prs)},{max(plan.prs)}]"]
    else:
        extra.append(f"traffic.penetration_rate={plan.train_pr}")
    return load_config(plan.train_config, list(plan.overrides) + extra)


def figure_pr(prs) -> float:
    return min(prs, key=lambda p: (abs(p - FIGURE_PR), -p))


def make_units(plan: Plan) -> list[Unit]:
    """Every unit of the run: training units first, then the SUMO units (keys: what each depends on)."""
    from zmerge_jax.config import load_config, to_dict

    from sumo_validate.evaluate import EvalSpec
    from sumo_validate.settings import SumoSettings

    settings = SumoSettings()
    scenario_slots = load_config(plan.config, list(plan.overrides)).traffic.max_vehicles
    fig_pr, first_seed = figure_pr(plan.prs), plan.sumo_seeds[0]
    units, train_units = [], {}
    for method in plan.methods:
        for k in range(plan.train_seeds):
            cfg = training_config(plan, method, k)
            key = _hash(dict(v=UNIT_VERSION, kind="train", config=to_dict(cfg), minutes=plan.train_minutes))
            u = Unit("train", f"{method}-s{k}-{key}", key, method, train_seed=k, spec=cfg)
            units.append(u)
            train_units[(method, k)] = u
    for pr in plan.prs:
        pr_set = (f"traffic.penetration_rate={pr}",)
        for seed in plan.sumo_seeds:
            trace = pr == fig_pr and seed == first_seed
            for method in plan.methods:
                for k in range(plan.train_seeds):
                    tu = train_units[(method, k)]
                    overrides = tuple(plan.overrides) + pr_set + (f"traffic.max_vehicles={scenario_slots}",)
                    spec = EvalSpec(checkpoint=str(tu.dir(plan.out)), policy=None, overrides=overrides,
                                    duration=plan.duration, settings=settings, trace=trace and k == 0)
                    key = _hash(dict(v=UNIT_VERSION, kind="sumo", train=tu.key, overrides=overrides, seed=seed,
                                     duration=plan.duration, trace=spec.trace, settings=settings.result_fields()))
                    units.append(Unit("sumo", f"{method}-s{k}-pr{_pr_text(pr)}-seed{seed}-{key}", key, method,
                                      train_seed=k, pr=pr, sumo_seed=seed, spec=spec, depends=tu.name, trace=spec.trace))
            for ref in REFERENCES:
                overrides = tuple(plan.overrides) + pr_set + (("env.method=hv",) if ref == "hv" else ())
                cfg = load_config(plan.config, list(overrides))
                spec = EvalSpec(config=plan.config, overrides=overrides, policy="keep" if ref == "hv" else ref,
                                duration=plan.duration, settings=settings, trace=trace and ref == "hv")
                key = _hash(dict(v=UNIT_VERSION, kind="sumo", config=to_dict(cfg), policy=spec.policy, seed=seed,
                                 duration=plan.duration, trace=spec.trace, settings=settings.result_fields()))
                units.append(Unit("sumo", f"{ref}-pr{_pr_text(pr)}-seed{seed}-{key}", key, ref, pr=pr, sumo_seed=seed,
                                  spec=spec, trace=spec.trace))
    return units


# --------------------------------------------------------------------------------------------------
# Running units
# --------------------------------------------------------------------------------------------------
def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=float))
    os.replace(tmp, path)


def _load_done(unit: Unit, out: Path) -> bool:
    path = unit.dir(out) / DONE_FILE
    if not path.is_file():
        return False
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    if record.get("key") != unit.key:
        return False
    unit.status, unit.result = "cached", record["result"]
    return True


def _mark_done(unit: Unit, out: Path, result: dict) -> None:
    unit.status, unit.result = "done", result
    _atomic_json(unit.dir(out) / DONE_FILE, dict(key=unit.key, kind=unit.kind, label=unit.label, result=result))


def train_unit(cfg, run_dir: str, max_seconds: float | None) -> dict:
    """One training run into ``run_dir`` (resumed from its checkpoint when there is one); its summary."""
    from zmerge_jax.training import checkpoint
    from zmerge_jax.training.loop import run_training

    run_dir = Path(run_dir)
    resume = (run_dir / checkpoint.CHECKPOINT_FILE).is_file()
    summary = run_training(cfg, run_dir, resume=resume, progress=False, max_seconds=max_seconds, log=lambda m: None)
    if summary["stopped_by"] == "interrupted":
        raise KeyboardInterrupt
    return dict(step=summary["step"], stopped_by=summary["stopped_by"], wall_s=summary["wall_s"],
                final_eval=summary["final_eval"])


def _error_line(err: BaseException) -> str:
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[-1] if text else ''}"


def _run_sumo_unit(unit: Unit, out: Path, backend: str) -> tuple[dict | None, str | None]:
    from sumo_validate.evaluate import run_seeds

    try:
        results = run_seeds(unit.spec, [unit.sumo_seed], unit.dir(out), workers=1, backend=backend, show_progress=False)
    except Exception as err:  # the spec cannot start (e.g. an unreadable checkpoint): this unit fails, not the run
        return None, _error_line(err)
    if results["failed"]:
        return None, str(results["failed"].get(unit.sumo_seed, next(iter(results["failed"].values()))))
    return results["per_seed"][0], None


def _train_all(units: list[Unit], plan: Plan, report) -> None:
    """Training units one after the other in this process, or as Ray tasks. (One after the other: several seeds
    as one vmapped program measured 0.37x as fast on CPU, benchmarks/train_throughput.py --seeds.)"""
    max_s = None if plan.train_minutes is None else 60.0 * plan.train_minutes
    if plan.backend == "ray":
        import ray
        ray.init(ignore_reinit_error=True, log_to_driver=False)
        task = ray.remote(num_cpus=TRAIN_TASK_CPUS)(train_unit)
        pending = {task.remote(u.spec, str(u.dir(plan.out)), max_s): u for u in units}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            u = pending.pop(ready[0])
            try:
                result = ray.get(ready[0])
            except Exception as err:  # a task that raised or whose worker died
                report(u, None, _error_line(err))
            else:
                report(u, result, None)
        return
    for u in units:
        try:
            result = train_unit(u.spec, str(u.dir(plan.out)), max_s)
        except KeyboardInterrupt:
            raise
        except Exception as err:
            traceback.print_exc(file=sys.stderr)
            report(u, None, _error_line(err))
        else:
            report(u, result, None)


def _score_all(units: list[Unit], plan: Plan, report, stop: threading.Event | None = None) -> None:
    """SUMO units on ``plan.workers`` threads, each running one unit at a time (one SUMO process each)."""
    todo, done = queue.Queue(), queue.Queue()
    for u in units:
        todo.put(u)

    def worker():
        while True:
            try:
                u = todo.get_nowait()
            except queue.Empty:
                return
            done.put((u,) + _run_sumo_unit(u, plan.out, plan.backend))

    threads = [threading.Thread(target=worker, daemon=True, name=f"reproduce-sumo-{i}")
               for i in range(min(plan.workers, len(units)))]
    for t in threads:
        t.start()
    for _ in range(len(units)):
        while True:
            try:
                u, result, error = done.get(timeout=0.5)  # a timeout, so that Ctrl-C reaches this thread
                break
            except queue.Empty:
                if stop is not None and stop.is_set():
                    raise KeyboardInterrupt from None
        report(u, result, error)


def run(plan: Plan, show_progress: bool = True) -> dict:
    """Every unit not yet finished, then ``results.json``, ``table.md`` and the figures; returns results."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    units = make_units(plan)
    for u in units:
        u.dir(plan.out).mkdir(parents=True, exist_ok=True)
    cached = sum(_load_done(u, plan.out) for u in units)
    bar = tqdm(total=len(units), initial=cached, unit="unit", desc="reproduce", file=sys.stderr, disable=not show_progress)
    say = (lambda m: bar.write(m, file=sys.stderr)) if show_progress else (lambda m: print(m, file=sys.stderr, flush=True))
    say(f"reproduce: {len(units)} units ({sum(u.kind == 'train' for u in units)} training, "
        f"{sum(u.kind == 'sumo' for u in units)} SUMO), {cached} already finished, in {plan.out}")
    by_name = {u.name: u for u in units}
    # Ctrl-C: a KeyboardInterrupt at once where Python can raise it, and a flag checked after every unit, for the
    # interrupt that lands in compiled code and is swallowed there (the unit in flight then finishes first)
    stop = threading.Event()

    def on_sigint(signum, frame):
        stop.set()
        raise KeyboardInterrupt

    main_thread = threading.current_thread() is threading.main_thread()
    old_handler = signal.signal(signal.SIGINT, on_sigint) if main_thread else None

    def report(u: Unit, result, error):
        if error is None:
            _mark_done(u, plan.out, result)
            s = result
            what = (f"step {s['step']}, {s['wall_s'] / 60:.1f} min" if u.kind == "train" else
                    f"speed {s.get('average_speed_mps', math.nan):.2f} m/s, success "
                    f"{s.get('ramp_success_rate_pct', math.nan):.1f} % (ramp served "
                    f"{s.get('ramp_served_veh_per_h', math.nan):.0f} veh/h, waiting "
                    f"{s.get('ramp_waiting_share_pct', math.nan):.1f} %), AV collisions "
                    f"{s.get('av_collision_rate_pct', math.nan):.2f} %")
            say(f"done   {u.name}: {what}")
        else:
            u.status, u.error = "failed", error
            say(f"FAILED {u.name}: {error}")
        bar.update(1)
        if stop.is_set():
            raise KeyboardInterrupt

    interrupted = False
    try:
        todo_train = [u for u in units if u.kind == "train" and u.status == "pending"]
        _train_all(todo_train, plan, report)
        todo_sumo = []
        for u in units:
            if u.kind != "sumo" or u.status != "pending":
                continue
            dep = by_name.get(u.depends) if u.depends else None
            if dep is not None and dep.status == "failed":
                report(u, None, f"its training unit {dep.name} failed")
            else:
                todo_sumo.append(u)
        _score_all(todo_sumo, plan, report, stop)
    except KeyboardInterrupt:
        interrupted = True
        say("interrupted: the units in flight are lost, every finished unit is kept; rerun the same command to continue")
    finally:
        bar.close()
        if main_thread:
            signal.signal(signal.SIGINT, old_handler)
    results = collect(plan, units, time.perf_counter() - t0, interrupted)
    if not interrupted:
        results["files"] = write_reports(plan, units, results)
    _atomic_json(plan.out / "results.json", results)
    return results


# --------------------------------------------------------------------------------------------------
# Results: aggregates and tables
# --------------------------------------------------------------------------------------------------
def _mean_std(values) -> dict:
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    return dict(mean=float(a.mean()) if a.size else math.nan, std=float(a.std(ddof=1)) if a.size > 1 else 0.0,
                n=int(a.size))


def aggregate_cell(units: list[Unit], key: str) -> dict:
    """Mean and std over training seeds x SUMO seeds, and the spread of the training seeds' means."""
    values = [u.result.get(key) for u in units]
    cell = _mean_std(values)
    seeds = sorted({u.train_seed for u in units if u.train_seed is not None})
    if seeds:
        means = [_mean_std([u.result.get(key) for u in units if u.train_seed == k])["mean"] for k in seeds]
        finite = [m for m in means if math.isfinite(m)]
        cell.update(train_seed_means=means, train_seed_std=float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0,
                    train_seed_range=[min(finite), max(finite)] if finite else [math.nan, math.nan])
    return cell


def collect(plan: Plan, units: list[Unit], wall_s: float, interrupted: bool) -> dict:
    finished = [u for u in units if u.kind == "sumo" and u.status in ("done", "cached")]
    keys = sorted({k for u in finished for k, v in u.result.items() if isinstance(v, (int, float))
                   and not isinstance(v, bool)} - {"seed"})
    agg = {}
    for label in plan.methods + REFERENCES:
        for pr in plan.prs:
            cell_units = [u for u in finished if u.label == label and u.pr == pr]
            if cell_units:  # a key none of the cell's units recorded stays out of the cell (tables: MISSING)
                agg.setdefault(label, {})[_pr_text(pr)] = {k: aggregate_cell(cell_units, k) for k in keys
                                                           if any(k in u.result for u in cell_units)}
    return dict(
        command="zmerge reproduce", plan={k: (list(v) if isinstance(v, tuple) else str(v) if isinstance(v, Path) else v)
                                          for k, v in dataclasses.asdict(plan).items()},
        wall_s=wall_s, interrupted=interrupted, sumo_seeds=list(plan.sumo_seeds),
        std_over="training seeds x SUMO seeds (ddof 1); train_seed_std: std of the training seeds' means",
        units=[dict(name=u.name, kind=u.kind, label=u.label, train_seed=u.train_seed, pr=u.pr, sumo_seed=u.sumo_seed,
                    key=u.key, status=u.status, error=u.error, trace=u.trace, dir=str(u.dir(plan.out)), result=u.result)
               for u in units],
        failed=[dict(name=u.name, error=u.error) for u in units if u.status == "failed"],
        aggregate=agg, paper=dict(table={m: {_pr_text(p): dict(zip(PAPER_KEYS, v)) for p, v in rows.items()}
                                         for m, rows in PAPER_TABLE.items()}, decision_ms=PAPER_DECISION_MS))


def _cell(agg: dict, label: str, pr: float, key: str):
    """The aggregate of ``key`` in the cell (label, PR): None without a finished unit there, ``MISSING`` when
    the cell's units hold no value of ``key`` (a unit written before the key was recorded)."""
    cell = agg.get(label, {}).get(_pr_text(pr))
    if cell is None:
        return None
    return cell.get(key, MISSING)


def _fmt(cell, fmt: str) -> str:
    if cell is MISSING:
        return MISSING
    if not cell or not math.isfinite(cell["mean"]):
        return NO_RESULT
    return f"{fmt.format(cell['mean'])} ± {fmt.format(cell['std'])}"


def _table(rows_labels, prs, agg, metrics, paper=False) -> list[str]:
    """Rows PR, columns label x metric; with ``paper``, the paper's value and the difference in each cell."""
    head = ["PR (%)"] + [f"{LABELS[lb]} {name}" for lb in rows_labels for _, name, _ in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for pr in prs:
        cells = [f"{100 * pr:g}"]
        for lb in rows_labels:
            for key, _, fmt in metrics:
                cell = _cell(agg, lb, pr, key)
                text = _fmt(cell, fmt)
                ref = PAPER_TABLE.get(lb, {}).get(round(pr, 4)) if paper else None
                if ref is not None and key in PAPER_KEYS:
                    m, s = ref[PAPER_KEYS.index(key)]
                    diff = cell["mean"] - m if isinstance(cell, dict) and math.isfinite(cell["mean"]) else math.nan
                    text += f" (paper {fmt.format(m)} ± {fmt.format(s)}; Δ {diff:+.2f})"
                cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _spread_table(methods, prs, agg, metrics) -> list[str]:
    head = ["PR (%)"] + [f"{LABELS[m]} {name}" for m in methods for _, name, _ in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for pr in prs:
        cells = [f"{100 * pr:g}"]
        for m in methods:
            for key, _, fmt in metrics:
                c = _cell(agg, m, pr, key)
                cells.append(c if c is MISSING else NO_RESULT if not c or "train_seed_means" not in c else
                             f"{fmt.format(c['train_seed_std'])} ({', '.join(fmt.format(v) for v in c['train_seed_means'])})")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def format_tables(plan: Plan, results: dict) -> str:
    from zmerge_jax.config import load_config
    from zmerge_jax.metrics import accel_labels, accel_thresholds

    agg, methods = results["aggregate"], list(plan.methods)
    n_t, n_s = plan.train_seeds, len(plan.sumo_seeds)
    seeds = f"SUMO seeds {plan.sumo_seeds[0]}-{plan.sumo_seeds[-1]}"
    out = [f"# zmerge reproduce: {len(methods)} methods x {len(plan.prs)} PRs in SUMO"
           + (" (--quick: smoke-sized, not a result)" if plan.quick else ""), "",
           f"Learned methods: mean ± std over {n_t} training seed(s) x {n_s} SUMO seed(s) ({seeds}, "
           f"{plan.duration:g} s each); reference policies: over the {n_s} SUMO seed(s). Training: "
           f"{plan.train_config}" + (f", {plan.train_steps} steps" if plan.train_steps else "")
           + (f", at most {plan.train_minutes:g} min" if plan.train_minutes else "")
           + f", PR in training: {'drawn per episode from U(%g, %g)' % (min(plan.prs), max(plan.prs)) if plan.train_pr == 'range' else 'fixed at ' + plan.train_pr}.",
           "Each cell: ours (paper's mean ± std; Δ = ours - paper's mean). Efficiency: average speed of all vehicles on "
           "the segment; safety: AV collision rate; success: ramp vehicles merged without stopping or colliding, of those "
           "resolved (merged, stopped or collided). Beside it, as the success rate leaves out the ramp vehicles that "
           "never got to merge (docs/metrics.md): ramp served = ramp vehicles that reached the mainline per simulated hour; ramp waiting "
           "= % of the ramp arrivals still waiting at the end (on the ramp or the acceleration lane unresolved, or "
           "never inserted).", "",
           "## Effect of PRs on the performance of Z-Merge and Baselines", ""]
    out += _table(methods, plan.prs, agg, MAIN_METRICS, paper=True)
    out += ["", f"### Spread between training seeds: std of the {n_t} training seeds' means (each seed's mean)", ""]
    out += _spread_table(methods, plan.prs, agg, MAIN_METRICS)
    out += ["", "## Reference policies on the same seeds", ""]
    out += _table(list(REFERENCES), plan.prs, agg, MAIN_METRICS)
    labels = accel_labels(accel_thresholds(load_config(plan.config, list(plan.overrides)).metrics))
    for title, metrics in TABLES:
        out += ["", f"## {title}", ""]
        out += _table(methods + list(REFERENCES), plan.prs, agg, [(k, name.format(**labels), f) for k, name, f in metrics])
    out += ["", f"The paper's decision time (its Fig. 'Computational overhead', a Mac Mini M4 Pro, 6,000 steps, one "
            f"cycle = states, actions, sending them, next states): mean {PAPER_DECISION_MS['mean']} ms, p90 below "
            f"{PAPER_DECISION_MS['p90_below']:g} ms; the nearest of ours is the closed-loop step."]
    failed = results["failed"]
    out += ["", "---", f"Units: {sum(u['status'] in ('done', 'cached') for u in results['units'])} finished of "
            f"{len(results['units'])}; failed: {len(failed)}. Cells: {NO_RESULT} = no finished unit (or no finite "
            f"value); {MISSING} = the cell's units did not record the figure (units written by older code)."]
    for f in failed:
        out.append(f"- FAILED `{f['name']}`: {f['error']}")
    return "\n".join(out) + "\n"


def write_reports(plan: Plan, units: list[Unit], results: dict) -> list[str]:
    files = [plan.out / "table.md"]
    files[0].write_text(format_tables(plan, results))
    try:
        from zmerge_jax.apps import reproduce_figures
        files += reproduce_figures.draw_all(plan, units, results)
    except Exception as err:  # a figure must never lose the table
        traceback.print_exc(file=sys.stderr)
        results.setdefault("figure_errors", []).append(_error_line(err))
    return [str(f) for f in files]


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------
def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("reproduce", help="the paper's evaluation: every method x PR trained and scored in SUMO",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results/reproduce"), help="output folder (default: %(default)s)")
    p.add_argument("--config", default="configs/default.yaml", help="scenario of the reference policies (default: %(default)s)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key of the scenario and of training (repeatable)")
    p.add_argument("--methods", default=None, help=f"comma-separated (default: {DEFAULTS['methods']})")
    p.add_argument("--prs", default=None, help=f"penetration rates in (0, 1] (default: {DEFAULTS['prs']})")
    p.add_argument("--train-seeds", type=int, default=None, help=f"training seeds per method (default: {DEFAULTS['train_seeds']})")
    p.add_argument("--sumo-seeds", type=int, default=None, help=f"SUMO seeds per policy and PR (default: {DEFAULTS['sumo_seeds']})")
    p.add_argument("--first-sumo-seed", type=int, default=5001, help="first SUMO seed (default: %(default)s, docs/seeds.md)")
    p.add_argument("--duration", type=float, default=None, help=f"simulated s per SUMO seed (default: {DEFAULTS['duration']:g}, at least {MIN_DURATION:g})")
    p.add_argument("--train-config", default=None, help=f"training config (default: {DEFAULTS['train_config']})")
    p.add_argument("--train-steps", type=int, default=None, help="training steps (default: the training config's train.total_steps)")
    p.add_argument("--train-minutes", type=float, default=None, help="wall-clock limit per training run (default: none)")
    p.add_argument("--train-pr", default=None, help="'range': PR drawn per episode over the evaluated PRs (default), "
                                                    "or a fixed PR for training, e.g. 0.6")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="local processes, or Ray tasks (RAY_ADDRESS)")
    p.add_argument("--workers", type=int, default=None, help="parallel SUMO units (default: CPU cores)")
    p.add_argument("--quick", action="store_true", help="a smoke-sized run in a few minutes (smoke training, PRs 0.2,0.6, "
                                                        "one seed each, 60 s): a check of the pipeline, not a result")
    p.add_argument("--json", action="store_true", help="print results.json's aggregate and failures as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=main)
    return p


def main(args) -> int:
    from zmerge_jax.config import ConfigError

    from sumo_validate.settings import SumoNotAvailable

    try:
        plan = make_plan(args)
        make_units(plan)  # every configuration loads before any work
    except (ReproduceError, ConfigError, SumoNotAvailable) as err:
        print(f"zmerge reproduce: {err}", file=sys.stderr)
        return 2
    results = run(plan, show_progress=not (args.no_progress or args.json))
    if args.json:
        print(json.dumps(dict(aggregate=results["aggregate"], failed=results["failed"], out=str(plan.out)),
                         indent=2, default=float))
    elif not results["interrupted"]:
        print((plan.out / "table.md").read_text())
        print(f"results: {plan.out / 'results.json'}; figures: {', '.join(f for f in results['files'] if f.endswith('.png'))}")
    if results["interrupted"]:
        return 130
    return 1 if results["failed"] else 0
