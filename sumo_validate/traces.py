"""What a traced SUMO sweep left on disk (``sweeps.sumo_traffic``), read back as arrays."""
from __future__ import annotations

from pathlib import Path

import numpy as np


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
