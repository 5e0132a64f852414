"""The package's layers (DESIGN.md): imports point down (inside functions too), and only the
registered builders build plants."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLANT_CLASSES = {"MacroPlant", "BatchMacroPlant", "MicroPlant", "SiteMicroPlant"}
_CORE, _CONTROLLERS, _RL = "perimeter_dual.core", "perimeter_dual.controllers", "perimeter_dual.rl"
_EXPERIMENTS, _CLI = "perimeter_dual.experiments", "perimeter_dual.cli"
#: Every layer above each package (DESIGN.md's order: core; macro and micro; controllers;
#: calibration; rl; experiments and the CLI), its sibling plant, and the research code on top.
_ABOVE_PLANTS = (_CONTROLLERS, "calibration", _RL, _EXPERIMENTS, _CLI, "research")
#: package -> what it must never import, at the top of a module or inside a function
FORBIDDEN = {
    "perimeter_dual/core": ("macro", "micro", *_ABOVE_PLANTS),
    "macro": ("micro", *_ABOVE_PLANTS),
    "micro": ("macro", *_ABOVE_PLANTS),
    "perimeter_dual/controllers": ("micro", "calibration", _RL, _EXPERIMENTS, _CLI, "research"),
    "calibration": (_RL, _EXPERIMENTS, _CLI, "research"),
    "perimeter_dual/rl": (_EXPERIMENTS, _CLI, "research"),
    "perimeter_dual/experiments": (_CLI, "research"),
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


def test_only_the_registered_builders_build_plants():
    """A plant is built only by the builder the registry names for it (and MacroPlant, a batch of
    one, holds a BatchMacroPlant)."""
    from perimeter_dual.core.registry import REGISTRY

    builders = {
        ROOT / (entry.entry_point.partition(":")[0].replace(".", "/") + ".py") for entry in REGISTRY.entries("plant")
    }
    macro_plant = ROOT / "macro" / "plant.py"
    found = [
        hit
        for folder in ("perimeter_dual", "calibration", "macro", "micro")
        for path in _modules(folder)
        if path not in builders | {macro_plant}
        for hit in _plant_constructions(path)
    ]
    assert not found, found
    assert all(_plant_constructions(path) for path in builders), "each registered builder builds its plant"


def test_the_checks_can_fail(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from micro import MicroPlant\nplant = MicroPlant(None)\n\n\ndef f():\n    import macro.plant\n")
    assert _imports(bad) == ["micro", "macro.plant"]
    assert _plant_constructions(bad) == ["bad.py:2 builds MicroPlant"]
