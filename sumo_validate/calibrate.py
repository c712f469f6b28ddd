"""The calibration of the fast simulator to SUMO (``zmerge calibrate``): SUMO targets, the search, the check.

    zmerge calibrate [--config configs/default.yaml] [--out results/calibration] [--write-config PATH]

``calibrate`` is the whole fit of ``CalibrateConfig``: SUMO targets on the fitting seeds and demands
(``sweeps.sumo_traffic``), the search (``zmerge_jax.calibration.search``), then the gaps before and after on
seeds and demand levels the fit never saw (``zmerge_jax.calibration.fast_traffic`` beside SUMO,
``tables.gap_rows``), written to ``calibration.json``, ``gaps.md`` and a config holding the fitted
``surrogate``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from zmerge_jax.calibration import fast_traffic, loss, search
from zmerge_jax.config import load_config, to_dict

from sumo_validate.settings import SumoSettings
from sumo_validate.sweeps import sumo_traffic
from sumo_validate.tables import gap_markdown, gap_rows, mean_abs_gaps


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
