"""SUMO sweeps of human-driven traffic over demand levels (the SUMO side of the sim-to-sim gap).

``sumo_traffic`` runs SUMO through the twin (``evaluate.run_seeds`` with ``trace``: every AV drives as an
HV, method ``hv``) at several demand levels and keeps where each level's seed files are
(``traces`` reads them back).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from zmerge_jax.config import Config, load_config

from sumo_validate.evaluate import EvalSpec, mean_and_std, run_seeds
from sumo_validate.settings import SumoSettings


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
    cfg = load_config(config, list(overrides))
    results = {}
    for factor in demands:
        spec = EvalSpec(config=str(config), overrides=tuple(overrides) + demand_overrides(cfg, factor, penetration_rate),
                        policy="keep", duration=duration, settings=settings, trace=True)
        where = Path(out) / f"demand_{factor:g}_pr_{penetration_rate:g}"
        res = run_seeds(spec, list(seeds), where, workers=workers, show_progress=show_progress)
        if res["failed"]:
            raise RuntimeError(f"SUMO seeds failed at demand x{factor:g}: {res['failed']} (see {where})")
        results[factor] = dict(**mean_and_std(res), per_seed=res["per_seed"],
                               merge_share=pooled_merge_share(res["per_seed"]), dir=str(where))
    return results
