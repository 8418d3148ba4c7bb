"""The package's floors hold: no module imports a package on a higher floor (design: "Third shape").

Floors, bottom up: the shared keys, the runtime settings and the envs; persistence; the replay (``data``);
the modules (MPC, actor, critic, shield); the losses (``objectives``); collection and evaluation; the
trainers. A module may import its own floor or lower ones, never a higher one.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parents[1] / "torchrl_mpc"
FLOORS = {
    "keys": 0, "runtime": 0, "atomic_files": 0, "envs": 0,
    "persistence": 1,
    "data": 2,
    "modules": 3,
    "objectives": 4,
    "collectors": 5, "evaluation": 5,
    "trainers": 6,
}


def _part(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0].removesuffix(".py")


def _imported_parts(path: Path) -> set[tuple[str, int]]:
    """(part of torchrl_mpc, line) for every import of the package in ``path``, lazy imports included."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "torchrl_mpc" and len(parts) > 1:
                found.add((parts[1], node.lineno))
            elif parts[0] == "torchrl_mpc" and isinstance(node, ast.ImportFrom):
                found.update((alias.name, node.lineno) for alias in node.names)
    return found


SOURCES = sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE)


def test_every_part_has_a_floor():
    parts = {_part(p) for p in SOURCES}
    assert parts <= set(FLOORS), f"parts without a floor in this test: {sorted(parts - set(FLOORS))}"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_import_runs_upward(path):
    floor = FLOORS[_part(path)]
    upward = [f"line {line}: torchrl_mpc.{part} (floor {FLOORS[part]})"
              for part, line in sorted(_imported_parts(path)) if part in FLOORS and FLOORS[part] > floor]
    assert not upward, f"{path.relative_to(PACKAGE)} (floor {floor}) imports a higher floor: {upward}"


def test_the_check_catches_an_upward_import(tmp_path):
    # The checker itself must fail on a violation, or the test above could never fail.
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from torchrl_mpc.collectors.schedule import MPC\n")
    assert ("collectors", 2) in _imported_parts(bad)
