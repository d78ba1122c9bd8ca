"""The package's layering, read from its own imports: each layer uses only those below it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchrl_protopool"
BASE = {"keys", "seeding", "checkpoint", "distributed", "locking", "devices"}
# each room and the rooms it may import (besides itself); the base modules import none
ALLOWED: dict[str, set[str]] = {
    **{name: set() for name in BASE},
    "envs": set(),
    "modules": {"keys", "checkpoint"},
    "objectives": {"keys", "modules"},
    "teachers": BASE | {"envs", "modules"},
    "data": BASE | {"envs", "modules", "teachers"},
    "training": BASE | {"envs", "modules", "objectives", "data"},
    "evaluation": BASE | {"envs", "modules", "data", "training"},
    "explain": BASE | {"envs", "modules", "data", "training", "evaluation"},
    "runs": BASE | {"teachers"},
}
TOP = {"__init__", "cli", "pipeline"}  # the user-facing entry points may use every layer


def _room(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_rooms(path: Path) -> set[str]:
    rooms = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + ([f"{node.module}.{a.name}" for a in node.names] if node.level == 0 else [])
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for name in names:
            parts = name.split(".")
            if parts[0] == "torchrl_protopool" and len(parts) > 1:
                rooms.add(parts[1])
    return rooms


def _forbidden(room: str, imported: set[str]) -> set[str]:
    """The rooms ``room`` imports although the layering does not allow it."""
    return {r for r in imported if r != room and r not in ALLOWED[room]}


FILES = sorted(p for p in PACKAGE.rglob("*.py") if _room(p) not in TOP)


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_each_room_imports_only_the_layers_below(path):
    room = _room(path)
    assert room in ALLOWED, f"{room} is a new room: add it to the layering with what it may import"
    forbidden = _forbidden(room, _imported_rooms(path))
    assert not forbidden, f"{path.relative_to(PACKAGE)} ({room}) imports {sorted(forbidden)}"


def test_the_rule_catches_a_crossing(tmp_path):
    crossing = tmp_path / "probe.py"
    crossing.write_text("from torchrl_protopool.data import TeacherDataset\nimport torchrl_protopool.training\n")
    assert _imported_rooms(crossing) == {"data", "training"}
    assert _forbidden("modules", _imported_rooms(crossing)) == {"data", "training"}  # in modules/: refused
    assert _forbidden("explain", _imported_rooms(crossing)) == set()  # in explain/: allowed


def test_nothing_in_the_package_imports_the_benchmark_harness():
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        assert "import harness" not in text and "torchrl_protopool.benchmark" not in text, path


def test_the_top_level_explain_is_the_package():
    import torchrl_protopool
    import torchrl_protopool.explain as explain_package

    assert torchrl_protopool.explain is explain_package
    assert callable(torchrl_protopool.explain_decisions)
