"""Import one checkout's own ``zmerge_jax`` modules, for benchmarks that compare versions of the code in one process
(``step_versions.py``, ``train_throughput.py --roots``, ``train_identity.py``)."""
from __future__ import annotations

import importlib
import sys
from pathlib import Path


def import_checkout(root: str | Path, *names: str) -> list:
    """The modules ``names`` (e.g. ``"zmerge_jax.config"``) of the checkout at ``root``, imported afresh: the
    ``zmerge_jax`` modules of an earlier call are dropped first, and the package must come from ``root``."""
    for m in [m for m in sys.modules if m == "zmerge_jax" or m.startswith("zmerge_jax.")]:
        del sys.modules[m]
    root = Path(root).resolve()
    sys.path.insert(0, str(root))
    try:
        package = importlib.import_module("zmerge_jax")
        assert Path(package.__file__).resolve().is_relative_to(root), f"{package.__file__} is not under {root}"
        return [importlib.import_module(name) for name in names]
    finally:
        sys.path.remove(str(root))
