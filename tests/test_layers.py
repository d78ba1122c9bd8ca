"""The package's layering, read from its own imports: each layer uses only those below it."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchrl_protopool"
DESIGN = ROOT / "docs" / "design.md"
# The layering, the one statement of it: docs/design.md's table ("The layers") must say the same
# (test_the_design_docs_state_these_rules), so a change here is made there too.
BASE = {"errors", "keys", "seeding", "checkpoint", "distributed", "locking", "devices"}
# each room and the rooms it may import (besides itself); ``errors`` is the bottom: it imports none
ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    **{name: {"errors"} for name in BASE - {"errors"}},
    "envs": {"errors", "keys"},
    "modules": {"errors", "keys", "checkpoint"},
    "objectives": {"errors", "keys", "modules"},
    "teachers": BASE | {"envs", "modules"},
    "data": BASE | {"envs", "modules", "teachers"},
    "training": BASE | {"envs", "modules", "objectives", "data"},
    "evaluation": BASE | {"envs", "modules", "data", "training"},
    "explain": BASE | {"envs", "modules", "data", "training", "evaluation"},
    "runs": BASE | {"teachers"},
    "workflows": BASE
    | {"envs", "modules", "objectives", "teachers", "data", "training", "evaluation", "explain", "runs"},
    "demo": BASE
    | {"envs", "modules", "objectives", "teachers", "data", "training", "evaluation", "explain", "runs", "workflows"},
}
TOP = {"__init__", "cli"}  # the user-facing entry points may use every layer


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


EVERY = frozenset({"every room"})  # what a TOP room may import, as the docs' table writes it


def documented_layers(text: str) -> dict[str, frozenset[str]]:
    """The rooms of docs/design.md's layer table (``| room | may import | holds |``) and what
    each may import: the names in backquotes, ``base`` for the rows marked ``(base)``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.replace(" ", "").startswith("|room|mayimport|"))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        room_cell, may_cell = [c.strip() for c in line.strip().strip("|").split("|")][:2]
        rows.append((room_cell, may_cell))
    base = {r for cell, _ in rows if "(base)" in cell for r in _names(cell)}
    table: dict[str, frozenset[str]] = {}
    for room_cell, may_cell in rows:
        if may_cell == "every room":
            allowed = EVERY
        else:
            outside = re.sub(r"`[^`]*`", "", may_cell)
            allowed = frozenset(_names(may_cell) | (base if re.search(r"\bbase\b", outside) else set()))
        for room in _names(room_cell):
            table[room] = allowed
    return table


def _names(cell: str) -> set[str]:
    """``modules/``, ``cli.py``: the rooms ``modules``, ``cli``."""
    return {re.sub(r"(\.py|/)$", "", name) for name in re.findall(r"`([^`]+)`", cell)}


def _layering() -> dict[str, frozenset[str]]:
    return {room: frozenset(rooms) for room, rooms in ALLOWED.items()} | {room: EVERY for room in TOP}


def _differences(documented: dict[str, frozenset[str]]) -> list[str]:
    expected = _layering()
    problems = []
    for room in sorted(set(documented) | set(expected)):
        if room not in documented:
            problems.append(f"docs/design.md has no row for {room} (tests/test_layers.py: {sorted(expected[room])})")
        elif room not in expected:
            problems.append(f"docs/design.md has a row for {room}, a room tests/test_layers.py does not know")
        elif documented[room] != expected[room]:
            problems.append(
                f"row {room}: docs/design.md says it may import {sorted(documented[room])}, "
                f"tests/test_layers.py says {sorted(expected[room])}"
            )
    return problems


FILES = sorted(p for p in PACKAGE.rglob("*.py") if _room(p) not in TOP)


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_each_room_imports_only_the_layers_below(path):
    room = _room(path)
    assert room in ALLOWED, f"{room} is a new room: add it to the layering with what it may import"
    forbidden = _forbidden(room, _imported_rooms(path))
    assert not forbidden, f"{path.relative_to(PACKAGE)} ({room}) imports {sorted(forbidden)}"


def test_the_design_docs_state_these_rules():
    problems = _differences(documented_layers(DESIGN.read_text()))
    assert not problems, "the layer table of docs/design.md differs from this test's:\n" + "\n".join(problems)


def test_the_docs_check_catches_a_differing_row():
    text = DESIGN.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| `modules/` |"))
    wrong = text.replace(row, row.replace("`keys`, ", "`keys`, `data`, ", 1))
    assert wrong != text
    assert _differences(documented_layers(wrong)) == [
        f"row modules: docs/design.md says it may import {sorted(ALLOWED['modules'] | {'data'})}, "
        f"tests/test_layers.py says {sorted(ALLOWED['modules'])}"
    ]
    missing = text.replace(row + "\n", "")
    assert _differences(documented_layers(missing))[0].startswith("docs/design.md has no row for modules")


def test_every_room_of_the_layering_exists():
    rooms = {_room(p) for p in PACKAGE.rglob("*.py")}
    stale = sorted(set(_layering()) - rooms)
    assert not stale, f"{stale}: no such module or subpackage: remove it from this test's table and docs/design.md's"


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


#: the drivers built on the distillation loop: its public API only
LOOP_DRIVERS = ("training/online.py", "training/sizing.py", "workflows.py", "cli/commands.py", "cli/__init__.py")


def _private_names(path: Path, cls: str) -> set[str]:
    """The underscore names ``cls`` defines in ``path``: its methods and its ``self._x`` attributes."""
    (node,) = (n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef) and n.name == cls)
    names = {f.name for f in node.body if isinstance(f, ast.FunctionDef)}
    names |= {a.attr for a in ast.walk(node) if isinstance(a, ast.Attribute) and isinstance(a.value, ast.Name)}
    return {n for n in names if n.startswith("_") and not n.startswith("__")}


def _loop_privates_touched(path: Path, private: set[str]) -> list[str]:
    """Where ``path`` reads a private name of the loop on anything but ``self``, or subclasses it."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and node.attr in private:
            if not (isinstance(node.value, ast.Name) and node.value.id == "self"):
                found.append(f"{path.name}:{node.lineno}: .{node.attr}")
        if isinstance(node, ast.ClassDef) and any(
            getattr(b, "id", getattr(b, "attr", "")) == "Distiller" for b in node.bases
        ):
            found.append(f"{path.name}:{node.lineno}: class {node.name}(Distiller)")
    return found


def test_the_loop_drivers_use_only_its_public_api():
    private = _private_names(PACKAGE / "training" / "distiller.py", "Distiller")
    assert {"_restore", "_kept", "_held_out"} <= private  # the scan sees the loop's private state
    touched = [hit for driver in LOOP_DRIVERS for hit in _loop_privates_touched(PACKAGE / driver, private)]
    assert not touched, f"drivers reach into Distiller's private state: {touched}; add public API to the loop instead"


def test_the_driver_check_catches_a_private_reach(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("class Mine(Distiller):\n    pass\n\ndef f(d):\n    return d._kept\n")
    assert _loop_privates_touched(probe, {"_kept"}) == ["probe.py:1: class Mine(Distiller)", "probe.py:5: ._kept"]
