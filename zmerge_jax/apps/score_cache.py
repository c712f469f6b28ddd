"""Scores kept in a JSON file with what they were computed from, computed again only when that changes."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[2]
SOURCE_PACKAGES = ("zmerge_jax", "sumo_validate")   # the code a score depends on (simulators, twin, policy)


def source_sha256(root: Path = ROOT, packages: tuple = SOURCE_PACKAGES) -> str:
    """A hash of every ``.py`` file of ``packages`` under ``root`` (paths and bytes): a score computed by other
    code (a model fixed, a metric redefined) is not taken for one computed by this code."""
    h = hashlib.sha256()
    for path in sorted(p for pkg in packages for p in (root / pkg).rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


class ScoreCache:
    """``get(name, basis, compute)``: the score kept under ``name`` when it was computed from ``basis`` (a
    JSON-able dict), else ``compute()``, kept (the file is rewritten at once) and returned."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.kept = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def get(self, name: str, basis: dict, compute: Callable[[], dict]) -> dict:
        if self.kept.get(name, {}).get("basis") != basis:
            self.kept[name] = dict(basis=basis, score=compute())
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps(self.kept, indent=2, default=float))
        return self.kept[name]["score"]
