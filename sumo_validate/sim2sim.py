"""The sim-to-sim gap: human-driven traffic in SUMO beside the fast simulator, and its calibration.

    zmerge calibrate [--config configs/default.yaml] [--out results/calibration] [--write-config PATH]

``sumo_traffic`` runs SUMO through the twin (``evaluate.run_seeds`` with ``trace``: every AV drives as an
HV, method ``hv``) at several demand levels; ``fast_traffic`` runs the fast simulator on the same
settings (``zmerge_jax.calibration``); ``gap_rows`` lines them up metric by metric. ``calibrate`` is the
whole fit of ``CalibrateConfig``: SUMO targets on the fitting seeds and demands, the search
(``zmerge_jax.calibration.search``), then the gaps before and after on seeds and demand levels the fit
never saw, written to ``calibration.json``, ``gaps.md`` and a config holding the fitted ``surrogate``.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config, replace, to_dict

from sumo_validate.parity import TRAFFIC_METRICS
from sumo_validate.settings import SumoSettings

# (label, format) of each metric the sim-to-sim tables show: the parity study's traffic labels, and these.
METRIC_LABELS = {key: (label, fmt) for key, label, fmt in TRAFFIC_METRICS} | {
    "ramp_success_rate_pct": ("ramp success, %", "{:.1f}"),
    "merge_x_mean_m": ("mean merge position x, m", "{:.1f}"),
    "av_average_speed_mps": ("AV mean speed, m/s", "{:.2f}"),
    "av_collision_rate_pct": ("AV collisions, %", "{:.2f}"),
    "reward_per_agent_step": ("reward per agent-step", "{:.3f}"),
    "invalid_action_share_pct": ("actions replaced by the profiler, %", "{:.1f}"),
}


def metric_rows(*keys) -> tuple:
    """(key, label, format) rows of ``keys`` for the tables (``METRIC_LABELS``)."""
    return tuple((key,) + METRIC_LABELS[key] for key in keys)


GAP_METRICS = metric_rows("average_speed_mps", "outflow_veh_per_h", "mean_vehicles_on_road", "queue_accel_lane_mean",
                          "queue_premerge_mean", "queue_ramp_mean", "ramp_success_rate_pct", "merge_x_mean_m",
                          "lane_changes_per_veh", "mean_abs_accel_mps2")


def demand_overrides(cfg: Config, factor: float, penetration_rate: float) -> tuple:
    """Overrides that run ``cfg`` at ``factor`` x its demand with every AV driving as an HV."""
    t = cfg.traffic
    return (f"traffic.mainline_flow={t.mainline_flow * factor}", f"traffic.ramp_flow={t.ramp_flow * factor}",
            f"traffic.penetration_rate={penetration_rate}", "env.method=hv")


def pooled_merge_share(per_seed: list) -> list:
    """Each merge bin's share over all seeds' merges."""
    counts = sum(np.asarray(s["merge_share"], np.float64) * s["merges"] for s in per_seed if s["merges"] > 0)
    total = sum(s["merges"] for s in per_seed)
    return (np.asarray(counts) / total).tolist() if total > 0 else []


def sumo_traffic(config: str | Path, overrides: tuple, demands, seeds, duration: float, out: Path,
                 penetration_rate: float = 0.0, workers: int = 2, settings: SumoSettings = SumoSettings(),
                 show_progress: bool = True) -> dict:
    """SUMO at each demand factor: ``{factor: {"mean": {metric: mean over seeds}, "std": ..., "per_seed": [...],
    "merge_share": pooled, "dir": where the seeds' files are}}``. Raises if a seed fails."""
    from sumo_validate.evaluate import EvalSpec, run_seeds

    cfg = load_config(config, list(overrides))
    results = {}
    for factor in demands:
        spec = EvalSpec(config=str(config), overrides=tuple(overrides) + demand_overrides(cfg, factor, penetration_rate),
                        policy="keep", duration=duration, settings=settings, trace=True)
        where = Path(out) / f"demand_{factor:g}_pr_{penetration_rate:g}"
        res = run_seeds(spec, list(seeds), where, workers=workers, show_progress=show_progress)
        if res["failed"]:
            raise RuntimeError(f"SUMO seeds failed at demand x{factor:g}: {res['failed']} (see {where})")
        agg = res["aggregate"]
        results[factor] = dict(mean={k: v["mean"] for k, v in agg.items()}, std={k: v["std"] for k, v in agg.items()},
                               per_seed=res["per_seed"], merge_share=pooled_merge_share(res["per_seed"]),
                               dir=str(where))
    return results


def surrogate_scales(cfg: Config) -> list:
    """``cfg.surrogate`` as one scale per ``cfg.calibrate.params`` entry (1 where it sets none)."""
    given = dict(zip(cfg.surrogate.params, cfg.surrogate.scales))
    unfitted = [p for p in given if p not in cfg.calibrate.params]
    if unfitted:
        raise ValueError(f"surrogate.params {unfitted} are not in calibrate.params {list(cfg.calibrate.params)}")
    return [float(given.get(p, 1.0)) for p in cfg.calibrate.params]


def fast_traffic(cfg: Config, demands, envs: int, duration: float, seed: int, scales=None,
                 penetration_rate: float | None = None, keep_series: bool = False) -> dict:
    """The fast simulator at each demand factor with ``surrogate`` scales ``scales`` (None: ``cfg.surrogate``,
    ``surrogate_scales``): ``{factor: traffic_summary}``."""
    from zmerge_jax.calibration import FastRunner

    runner = FastRunner(cfg, tuple(demands), envs, duration, seed, penetration_rate)
    return runner.run([surrogate_scales(cfg) if scales is None else scales], keep_series)[0]


def fast_trajectory(cfg: Config, factor: float, penetration_rate: float, duration: float, seed: int):
    """One fast-simulator road of ``cfg`` (its ``surrogate`` applied) at ``factor`` x demand: a ``Trajectory``."""
    import jax

    from zmerge_jax.calibration import demand_params
    from zmerge_jax.rollout import scan_steps
    from zmerge_jax.simulator import Simulator

    sim, params = Simulator.from_config(replace(cfg, traffic=dict(penetration_rate=penetration_rate)))
    params = demand_params(params, factor)
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(seed))
    steps = int(round(duration / cfg.sim.step_length))
    run = jax.jit(lambda p, s, k: scan_steps(sim, p, s, k, steps, record=True)[1][1])
    return jax.device_get(run(params, sim.reset(k_reset, params), k_run))


def sumo_trajectory(result: dict, seed: int):
    """The ``Trajectory`` that ``sumo_traffic`` recorded for ``seed`` at one demand level (``result[factor]``)."""
    from zmerge_jax.rollout import Trajectory

    with np.load(Path(result["dir"]) / f"seed_{seed}_trajectory.npz") as z:
        return Trajectory(**{k: z[k] for k in z.files})


def sumo_speed_series(result: dict) -> np.ndarray:
    """(seeds, T) mean speed on the segment per step of each SUMO seed at one demand level."""
    rows = []
    for s in result["per_seed"]:
        path = Path(result["dir"]) / f"seed_{s['seed']}_series.csv"
        table = np.genfromtxt(path, delimiter=",", names=True)
        rows.append(np.divide(table["speed_sum"], table["active"], out=np.full(table.shape, np.nan),
                              where=table["active"] > 0))
    return np.asarray(rows)


def gap_rows(sumo: dict, fast: dict, metrics=GAP_METRICS) -> list:
    """Per demand level and metric: SUMO mean and std, each fast variant (``fast``: {name: {factor: summary}})
    and its gap (fast - SUMO)."""
    rows = []
    for factor, s in sumo.items():
        for key, label, fmt in metrics:
            row = dict(demand=factor, metric=key, label=label, fmt=fmt, sumo=s["mean"].get(key, math.nan),
                       sumo_std=s["std"].get(key, math.nan))
            for name, f in fast.items():
                row[name] = f[factor][key]
                row[f"{name}_gap"] = f[factor][key] - row["sumo"]
            rows.append(row)
    return rows


def gap_markdown(rows: list, variants: tuple) -> str:
    """A Markdown table of ``gap_rows``."""
    head = "| demand | metric | SUMO (mean +- std) | " + " | ".join(f"{v} | gap" for v in variants) + " |"
    lines = [head, "|" + "---|" * (3 + 2 * len(variants))]
    for r in rows:
        f = r["fmt"]
        cells = [f"x{r['demand']:g}", r["label"], f"{f.format(r['sumo'])} +- {f.format(r['sumo_std'])}"]
        for v in variants:
            cells += [f.format(r[v]), ("+" if r[f"{v}_gap"] >= 0 else "") + f.format(r[f"{v}_gap"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def mean_abs_gaps(rows: list, variants: tuple, metrics: tuple, tolerances: tuple) -> dict:
    """Per variant and metric: the mean over demand levels of |gap| / tolerance."""
    tol = dict(zip(metrics, tolerances))
    out = {}
    for v in variants:
        out[v] = {}
        for m in metrics:
            gaps = [abs(r[f"{v}_gap"]) / tol[m] for r in rows if r["metric"] == m and math.isfinite(r[f"{v}_gap"])]
            out[v][m] = float(np.mean(gaps)) if gaps else math.nan
    return out


def calibrated_yaml(base_text: str, result: dict) -> str:
    """A config: the fitted ``surrogate`` section after a header saying where it came from."""
    names = ", ".join(result["params"])
    scales = ", ".join(f"{s:.4g}" for s in result["best_scales"])
    return (f"# The fast simulator calibrated to SUMO by `zmerge calibrate` ({time.strftime('%Y-%m-%d')}):\n"
            f"# {base_text}\n"
            f"# fit loss {result['best_loss']:.3f} (uncalibrated {result['identity_loss']:.3f}); gaps in docs/sim2sim.md.\n"
            f"# SUMO's vTypes still take driver.*; only the fast simulator scales these parameters.\n"
            f"surrogate:\n  params: [{names}]\n  scales: [{scales}]\n")


def calibrate(config: str | Path, overrides: tuple = (), out: Path = Path("results/calibration"), workers: int = 2,
              write_config: Path | None = None, settings: SumoSettings = SumoSettings(),
              show_progress: bool = True) -> dict:
    """The whole calibration of ``config``'s ``calibrate`` section (module docstring); returns the report."""
    from zmerge_jax.calibration import loss, search

    cfg = load_config(config, list(overrides))
    c = cfg.calibrate
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    fit = sumo_traffic(config, overrides, c.fit_demands, c.fit_seeds, c.duration, out / "sumo_fit",
                       c.penetration_rate, workers, settings, show_progress)
    targets = {d: r["mean"] for d, r in fit.items()}
    t_sumo_fit = time.perf_counter() - t0
    result = search(cfg, targets, progress=show_progress)
    t_search = time.perf_counter() - t0 - t_sumo_fit

    # The check: SUMO seeds and fast roads the fit never used, at the fitting and at new demand levels.
    demands = tuple(dict.fromkeys(tuple(c.fit_demands) + tuple(c.validate_demands)))
    check = sumo_traffic(config, overrides, demands, c.validate_seeds, c.duration, out / "sumo_check",
                         c.penetration_rate, workers, settings, show_progress)
    check_seed = c.seed + 1
    fast = {"before": fast_traffic(cfg, demands, c.envs, c.duration, check_seed, scales=[1.0] * len(c.params)),
            "after": fast_traffic(cfg, demands, c.envs, c.duration, check_seed, scales=result["best_scales"])}
    rows = gap_rows(check, fast)
    check_targets = {d: check[d]["mean"] for d in demands}
    split = {"fit demands": tuple(c.fit_demands), "new demands": tuple(c.validate_demands)}
    losses = {name: {v: loss({d: fast[v][d] for d in ds}, {d: check_targets[d] for d in ds}, c.metrics, c.tolerances)
                     for v in fast} for name, ds in split.items() if ds}
    report = dict(config=str(config), overrides=list(overrides), calibrate=to_dict(c), search=result,
                  check=dict(demands=list(demands), seeds=list(c.validate_seeds), fast_seed=check_seed,
                             losses=losses, mean_abs_gap=mean_abs_gaps(rows, tuple(fast), c.metrics, c.tolerances),
                             rows=rows, sumo={str(d): {k: v for k, v in r.items() if k != "per_seed"}
                                              for d, r in check.items()},
                             fast={v: {str(d): s for d, s in f.items()} for v, f in fast.items()}),
                  fit_targets={str(d): t for d, t in targets.items()},
                  wall_s=dict(sumo_fit=t_sumo_fit, search=t_search, total=time.perf_counter() - t0))
    (out / "calibration.json").write_text(json.dumps(report, indent=2, default=float))
    (out / "gaps.md").write_text(gap_markdown(rows, tuple(fast)))
    text = calibrated_yaml(f"from {config} {' '.join(overrides)}".strip(), result)
    (out / "calibrated.yaml").write_text(text)
    if write_config is not None:
        Path(write_config).write_text(text)
    return report


def calibrated_config(path: str | Path, base: Config | None = None) -> Config:
    """``base`` (default: the defaults) with the ``surrogate`` of the calibrated config at ``path``."""
    fitted = load_config(path)
    return replace(base or Config(), surrogate=to_dict(fitted.surrogate))


# --------------------------------------------------------------------------------------------------
# Policy transfer: trained policies scored in the fast simulator and in SUMO
# --------------------------------------------------------------------------------------------------
TRANSFER_METRICS = metric_rows("ramp_success_rate_pct", "average_speed_mps", "av_average_speed_mps",
                               "av_collision_rate_pct", "share_above_comfort_pct", "reward_per_agent_step",
                               "invalid_action_share_pct")
# Domain randomisation of the transfer study (docs/sim2sim.md): drivers and demand +-20 % per training episode.
RANDOMIZE_OVERRIDES = ("randomize.enabled=true", "randomize.driver_spread=0.2", "randomize.demand_spread=0.2",
                       "randomize.driver_params=[accel,decel,tau,min_gap,lc_assertive,lc_cooperative_margin,"
                       "lc_speed_gain,speed_factor]")


def surrogate_overrides(cfg: Config | None) -> tuple:
    """``--set`` overrides that give another config ``cfg``'s ``surrogate`` (None: no surrogate, the plain
    fast simulator)."""
    if cfg is None:
        return ("surrogate.params=[]", "surrogate.scales=[]")
    s = cfg.surrogate
    return (f"surrogate.params=[{','.join(s.params)}]", f"surrogate.scales=[{','.join(repr(float(v)) for v in s.scales)}]")


def variant_overrides(method: str, calibrated: Config | None = None, randomised: bool = False) -> tuple:
    """Training overrides of one transfer variant: the method, the calibrated surrogate, domain randomisation."""
    return ((f"env.method={method}",) + (surrogate_overrides(calibrated) if calibrated is not None else ())
            + (RANDOMIZE_OVERRIDES if randomised else ()))


def transfer_scores(run_dir: str | Path, simulators: dict, sumo_seeds, duration: float, out: Path, episodes: int,
                    workers: int = 2, sumo_overrides: tuple = (), settings: SumoSettings = SumoSettings(),
                    show_progress: bool = False) -> dict:
    """One trained policy from an empty road for ``duration`` s: greedy in each fast simulator of
    ``simulators`` (name -> config overrides, e.g. ``surrogate_overrides``; ``episodes`` roads) and in SUMO
    (``sumo_seeds``). Returns ``{"fast": {name: summary}, "sumo": {"mean", "std"}, "sumo_dir"}``.

    Each score is kept in ``out/transfer.json`` with what it was computed from (the policy file's hash and
    its settings); a later call returns a kept score whose policy and settings are the same instead of
    computing it again.
    """
    import hashlib

    from zmerge_jax.training.loop import score_checkpoint
    from sumo_validate.evaluate import EvalSpec, run_seeds

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    policy_file = Path(run_dir) / "policy.msgpack"
    policy = hashlib.sha256(policy_file.read_bytes()).hexdigest() if policy_file.is_file() else None
    kept_file = out / "transfer.json"
    kept = json.loads(kept_file.read_text()) if kept_file.is_file() else {}

    def score(name: str, basis: dict, compute):
        basis = dict(policy_sha256=policy, duration=duration, **basis)
        if kept.get(name, {}).get("basis") != basis:
            kept[name] = dict(basis=basis, score=compute())
            kept_file.write_text(json.dumps(kept, indent=2, default=float))
        return kept[name]["score"]

    def fast_score(overrides):
        return score_checkpoint(run_dir, episodes=episodes, overrides=tuple(overrides), references=False,
                                duration=duration)["results"]["learned"]

    def sumo_score():
        spec = EvalSpec(checkpoint=str(run_dir), overrides=tuple(sumo_overrides), duration=duration, settings=settings)
        res = run_seeds(spec, list(sumo_seeds), out, workers=workers, show_progress=show_progress)
        if res["failed"]:
            raise RuntimeError(f"SUMO seeds failed for {run_dir}: {res['failed']} (see {out})")
        agg = res["aggregate"]
        return dict(mean={k: v["mean"] for k, v in agg.items()}, std={k: v["std"] for k, v in agg.items()})

    fast = {name: score(f"fast:{name}", dict(overrides=list(ov), episodes=episodes), lambda ov=ov: fast_score(ov))
            for name, ov in simulators.items()}
    sumo = score("sumo", dict(seeds=list(sumo_seeds), overrides=list(sumo_overrides)), sumo_score)
    return dict(fast=fast, sumo=sumo, sumo_dir=str(out))
