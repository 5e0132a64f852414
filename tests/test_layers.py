"""The package's layers (DESIGN.md): imports point down, and only the composition root builds plants."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLANT_CLASSES = {"MacroPlant", "BatchMacroPlant", "MicroPlant"}
#: package -> what it must never import (above it, or its sibling plant)
FORBIDDEN = {
    "macro": ("micro", "calibration", "perimeter_dual.experiments", "perimeter_dual.cli", "perimeter_dual.rl"),
    "micro": ("macro", "calibration", "perimeter_dual.experiments", "perimeter_dual.cli", "perimeter_dual.rl"),
    "calibration": ("perimeter_dual.experiments", "perimeter_dual.cli", "perimeter_dual.rl"),
    "perimeter_dual/core": ("macro", "micro", "calibration", "perimeter_dual.experiments", "perimeter_dual.cli"),
}


def _modules(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_imports_point_down(folder):
    bad = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in _modules(folder)
        for name in _imports(path)
        if any(name == f or name.startswith(f + ".") for f in FORBIDDEN[folder])
    ]
    assert not bad, bad


def _plant_constructions(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call):
            name = getattr(node.func, "id", None) or getattr(node.func, "attr", None)
            if name in PLANT_CLASSES:
                found.append(f"{path.name}:{node.lineno} builds {name}")
    return found


def test_only_the_composition_root_builds_plants():
    factory = ROOT / "perimeter_dual" / "experiments" / "factory.py"
    macro_plant = ROOT / "macro" / "plant.py"  # MacroPlant is a batch of one: it holds a BatchMacroPlant
    found = [
        hit
        for folder in ("perimeter_dual", "calibration", "macro", "micro")
        for path in _modules(folder)
        if path not in (factory, macro_plant)
        for hit in _plant_constructions(path)
    ]
    assert not found, found
    assert _plant_constructions(factory), "the factory builds the plants"


def test_the_checks_can_fail(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from micro import MicroPlant\nplant = MicroPlant(None)\n")
    assert _imports(bad) == ["micro"]
    assert _plant_constructions(bad) == ["bad.py:2 builds MicroPlant"]
