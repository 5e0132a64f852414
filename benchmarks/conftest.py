"""`pytest benchmarks`: the study's tables and speed at both fidelities.

``--profile quick`` (default) fits a CI run; ``--profile full`` runs the study-sized work.
Every benchmark writes its numbers to ``benchmarks/results/<name>.json`` (or
``$PERIMETER_DUAL_BENCH_DIR``) and asserts what the study claims in a form that can fail.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import pytest

from perimeter_dual.core.store import atomic_write_json
from perimeter_dual.core.versions import versions

matplotlib.use("Agg")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--profile", choices=("quick", "full"), default="quick", help="benchmark size (default quick)")
    parser.addoption(
        "--calibration",
        default="shipped",
        help="the macro model's calibration for the transfer benchmarks: 'shipped' (default) or a file",
    )


@pytest.fixture(scope="session")
def profile(request: pytest.FixtureRequest) -> str:
    return request.config.getoption("--profile")


@pytest.fixture(scope="session")
def calibration(request: pytest.FixtureRequest) -> str:
    return request.config.getoption("--calibration")


@pytest.fixture(scope="session")
def results_dir() -> Path:
    root = Path(os.environ.get("PERIMETER_DUAL_BENCH_DIR", Path(__file__).parent / "results"))
    root.mkdir(parents=True, exist_ok=True)
    return root


@pytest.fixture(scope="session")
def write_result(results_dir: Path, profile: str):
    """write_result(name, numbers) -> path: the numbers with profile and versions, atomically."""

    def write(name: str, numbers: dict) -> Path:
        return atomic_write_json(results_dir / f"{name}.json", {"profile": profile, "versions": versions(), **numbers})

    return write
