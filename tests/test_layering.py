"""docs/spec.md §0: layers import only downward, and ``inference/`` never imports ``ltsgns_pyro``."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_BELOW_MODELS = {
    "model", "lazy_tasks", "loader", "tasks", "nn", "graph", "graph_store", "data", "viz", "families", "scenes",
    "likelihood", "nearest", "nearest_kernel", "seeding", "diagnostics",
}
# layer -> the ltsgns_pyro layers it may import (besides itself)
ALLOWED = {
    "scenes": set(),
    "seeding": set(),
    "families": {"scenes"},
    "data": {"families", "scenes", "seeding"},
    "viz": set(),
    "nn": set(),
    "nearest_kernel": set(),
    "nearest": {"nearest_kernel"},
    "likelihood": {"nearest"},
    "graph": {"families", "scenes"},
    "tasks": {"graph", "data", "families", "scenes", "seeding"},
    "diagnostics": {"data", "families", "scenes", "nn", "seeding"},
    "graph_store": {"graph", "families", "scenes"},
    "lazy_tasks": {"tasks", "graph", "graph_store", "data", "families", "scenes", "seeding"},
    "loader": {"lazy_tasks", "tasks", "graph", "graph_store", "data", "families", "scenes", "seeding"},
    "model": {"tasks", "nn", "graph", "data", "families", "scenes", "likelihood", "nearest", "seeding"},
    "baselines": {"model", "tasks", "nn", "graph", "data", "families", "scenes", "likelihood", "nearest", "seeding"},
    "evaluate": {"baselines", *_BELOW_MODELS},
    "train": {"evaluate", "baselines", *_BELOW_MODELS},
    "experiment": {"train", "evaluate", "baselines", *_BELOW_MODELS},
    "api": {"train", "evaluate", *_BELOW_MODELS},
    "cli": {"api", "experiment", "train", "evaluate", "baselines", *_BELOW_MODELS},
}


def imported_modules(path: Path) -> set[str]:
    mods = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            mods |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mods.add(node.module)
    return mods


def layer_of(path: Path) -> str:
    rel = path.relative_to(ROOT / "ltsgns_pyro")
    return rel.parts[0].removesuffix(".py")


def test_inference_never_imports_ltsgns_pyro():
    files = list((ROOT / "inference").rglob("*.py"))
    assert files
    for f in files:
        bad = [m for m in imported_modules(f) if m.split(".")[0] == "ltsgns_pyro"]
        assert not bad, f"{f.relative_to(ROOT)} imports {bad}"


@pytest.mark.parametrize("path", sorted((ROOT / "ltsgns_pyro").rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_layers_import_only_downward(path):
    if path.name == "__init__.py" and path.parent.name == "ltsgns_pyro":
        return
    layer = layer_of(path)
    assert layer in ALLOWED, f"unknown layer {layer!r}: add it to ALLOWED with its place in docs/spec.md §0"
    for m in imported_modules(path):
        parts = m.split(".")
        if parts[0] != "ltsgns_pyro" or len(parts) == 1:
            continue
        assert parts[1] == layer or parts[1] in ALLOWED[layer], f"{path.relative_to(ROOT)} ({layer}) imports {m}"
