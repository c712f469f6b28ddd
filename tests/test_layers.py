"""The import rules of the layers (docs/architecture.md), read from the source with ``ast`` (nothing is imported).

core (zmerge_jax, less the two below) imports only core; the trainer (zmerge_jax.training) and the twin
(sumo_validate) import the core and never each other; the top (zmerge_jax.cli, zmerge_jax.apps) may import
anything, and nothing below it imports the top. Imports inside functions count as well.
"""
import ast
from pathlib import Path

import pytest

from tests.conftest import ROOT

PACKAGES = ("zmerge_jax", "sumo_validate")
TOP = ("zmerge_jax.cli", "zmerge_jax.apps")
ALLOWED = {"core": {"core"}, "trainer": {"core", "trainer"}, "twin": {"core", "twin"},
           "top": {"core", "trainer", "twin", "top"}}


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def layer(module: str) -> str | None:
    """The layer of a dotted module name of this project (None: not one of its modules)."""
    if any(_under(module, t) for t in TOP):
        return "top"
    if _under(module, "zmerge_jax.training"):
        return "trainer"
    if _under(module, "sumo_validate"):
        return "twin"
    if _under(module, "zmerge_jax"):
        return "core"
    return None


def imported(source: str) -> list[tuple[int, str]]:
    """(line, dotted name) of every import in ``source``; ``from a import b`` gives ``a.b`` (b may be a module)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return out


def violations(module: str, source: str) -> list[str]:
    """Each import of ``source`` (the module ``module``) that its layer may not make."""
    own = layer(module)
    bad = []
    for line, name in imported(source):
        other = layer(name)
        if other is not None and other not in ALLOWED[own]:
            bad.append(f"{module}:{line} ({own}) imports {name} ({other})")
    return bad


def modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), path


def test_every_module_keeps_the_import_rules():
    found = list(modules())
    assert {layer(m) for m, _ in found} == {"core", "trainer", "twin", "top"}
    bad = [v for module, path in found for v in violations(module, Path(path).read_text())]
    assert not bad, "imports across the layers (docs/architecture.md):\n" + "\n".join(bad)


@pytest.mark.parametrize("module, source, crosses", [
    ("zmerge_jax.env", "from zmerge_jax.training import checkpoint", "trainer"),
    ("zmerge_jax.metrics", "def f():\n    import sumo_validate.env", "twin"),
    ("zmerge_jax.rollout", "from zmerge_jax import cli", "top"),
    ("zmerge_jax.training.loop", "from sumo_validate.evaluate import run_seeds", "twin"),
    ("sumo_validate.evaluate", "from zmerge_jax.training.checkpoint import load_policy", "trainer"),
    ("sumo_validate.cli", "from zmerge_jax.apps import transfer", "top"),
])
def test_the_check_catches_each_kind_of_crossing(module, source, crosses):
    (message,) = violations(module, source)
    assert message.endswith(f"({crosses})")


def test_allowed_imports_pass():
    assert violations("zmerge_jax.apps.transfer", "from zmerge_jax.training.loop import x\nimport sumo_validate") == []
    assert violations("sumo_validate.env", "from zmerge_jax.env import MergeEnv\nimport numpy") == []
    assert violations("zmerge_jax.training.train", "from zmerge_jax import policy") == []
