"""The site apart from the settings: the study grid is one site, its fields read only by the grid's
generator, and a scenario's identity (its dict, fingerprint and network fingerprint) unchanged."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from perimeter_dual.core.scenario import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.site import GRID_FIELDS, GridSite

ROOT = Path(__file__).resolve().parents[1]
#: What only the grid knows of itself: its generator (micro/network.py) builds the network from them.
GRID_ONLY = {
    "grid_blocks",
    "link_length_m",
    "lanes_per_link",
    "connector_lanes",
    "signal_cycle_s",
    "intersections_per_side",
    "n_intersections",
    "n_inner_links",
    "max_inner_od_points",
}
GENERATOR = {ROOT / "micro" / "network.py", ROOT / "perimeter_dual" / "core" / "site.py"}


def test_the_default_scenario_keeps_its_identity():
    """Golden values from before the split: every stored key and calibration stays valid."""
    assert DEFAULT_SCENARIO.fingerprint() == "d7cb8cde57bea8c4"
    assert DEFAULT_SCENARIO.site.fingerprint() == "e6ccd27c48a0a04e"
    # a smaller grid is named for its grid since issue 33 (it was "study-5x5": 20e6c6febad181a4)
    assert Scenario().replace(grid_blocks=2).fingerprint() == "eb5ee96926ed18cd"
    assert Scenario(feeder_skew=3).fingerprint() == "43825aa4b1b110f7"
    assert set(GRID_FIELDS) <= set(DEFAULT_SCENARIO.to_dict())


def test_the_site_is_a_value_of_its_own():
    small = Scenario(site=GridSite(grid_blocks=2, n_inner_od_points=10))
    assert Scenario.from_dict(small.to_dict()) == small
    assert small.replace(grid_blocks=3).site == GridSite(grid_blocks=3, n_inner_od_points=10)
    assert small.replace(demand_scale=0.5).site is small.site
    assert small.site.n_feeders == small.site.n_feeders == 12
    assert small.site.fingerprint() == small.site.fingerprint() != DEFAULT_SCENARIO.site.fingerprint()
    # the demand settings do not move the site
    assert DEFAULT_SCENARIO.replace(demand_scale=1.0).site.fingerprint() == DEFAULT_SCENARIO.site.fingerprint()


def test_bad_sites_and_fields_are_refused_in_one_line():
    with pytest.raises(ValueError, match=r"Scenario.grid_blocks must be an integer in \[1, 50\]; got 0"):
        Scenario().replace(grid_blocks=0)
    with pytest.raises(ValueError, match=r"Scenario\.site must be a GridSite"):
        Scenario(site="grid")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"unknown scenario field\(s\) \['blocks'\]"):
        Scenario.from_dict({"blocks": 5})
    with pytest.raises(ValueError, match=r"Scenario\.lanes_per_link must be a finite number"):
        GridSite(lanes_per_link=True)  # type: ignore[arg-type]


def _grid_reads(path: Path) -> list[str]:
    return [
        f"{path.name}:{node.lineno} reads .{node.attr}"
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Attribute)
        and node.attr in GRID_ONLY
        and not (isinstance(node.value, ast.Name) and node.value.id == "args")  # the CLI's parsed options
    ]


def test_nothing_outside_the_grid_generator_reads_the_grid_fields():
    found = [
        hit
        for folder in ("perimeter_dual", "macro", "micro", "calibration")
        for path in sorted((ROOT / folder).rglob("*.py"))
        if path not in GENERATOR
        for hit in _grid_reads(path)
    ]
    assert not found, found


def test_the_check_can_fail(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f(scenario):\n    return scenario.site.lanes_per_link\n")
    assert _grid_reads(bad)
