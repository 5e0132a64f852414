"""The test lanes and the optional back-ends.

``pytest`` runs the fast lane: every module, each plant on one short real episode (SUMO micro
and meso on the 2x2-block scenario). ``pytest --lane slow`` runs only the tests marked ``slow``
(full-size SUMO episodes, the whole calibration pipeline, fine-tuning on SUMO); ``--lane all``
runs both. CI (``.ci/run``) runs the fast lane, then the slow one. The lanes cover ``tests/``
only: ``pytest benchmarks`` keeps its own ``slow`` marks and its own time.

A test marked ``micro`` needs the SUMO wheels and one marked ``ray`` needs Ray: each is skipped
where its back-end is not installed (CI installs ``.[all]``, so nothing is skipped there).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

TESTS = Path(__file__).resolve().parent
LANES = ("fast", "slow", "all")
#: Seconds a test may take (setup and teardown included) unless it carries its own ``timeout`` mark.
TIMEOUT_S = 600.0
#: The module each marker needs, imported (or the test skipped) before the test runs.
BACKENDS = {"micro": "libsumo", "ray": "ray"}


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--lane",
        choices=LANES,
        default="fast",
        help="tests/ lane: fast (default, no test marked slow), slow (only those) or all",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    lane = config.getoption("--lane")
    kept, dropped = [], []
    for item in items:
        if TESTS not in item.path.parents:
            kept.append(item)
            continue
        if item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(TIMEOUT_S))
        if item.get_closest_marker("ray") is not None:  # one local Ray cluster at a time
            item.add_marker(pytest.mark.xdist_group("ray"))
        slow = item.get_closest_marker("slow") is not None
        (kept if lane == "all" or slow == (lane == "slow") else dropped).append(item)
    if dropped:
        config.hook.pytest_deselected(items=dropped)
        items[:] = kept


def pytest_runtest_setup(item: pytest.Item) -> None:
    for marker, module in BACKENDS.items():
        if item.get_closest_marker(marker) is not None:
            pytest.importorskip(module, reason=f"marked {marker!r}: needs {module}")
