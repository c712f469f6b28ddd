"""Scores kept in a JSON file with what they were computed from, computed again only when that changes."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable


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
