"""From the third probe (issues 33 and 34): what an imported site refused, or said, wrongly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from micro.site_import import ImportRequest, import_site
from micro.site_region import RegionSpec
from perimeter_dual.cli import main
from perimeter_dual.core.imported_site import load_site
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site_demand import site_trips
from perimeter_dual.experiments.factory import RunSpec
from tests.test_site_import import SMALL, small_site

pytestmark = pytest.mark.micro


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("probe3")
    return small_site(folder)


def _one_line(capsys, argv: list[str], needle: str) -> None:
    assert main(argv) == 2, argv
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("perimeter-dual:")]
    assert len(errors) == 1 and needle in errors[0], errors


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: d["region"].update(lane_km=0.5),
        lambda d: d["gates"][0].update(lanes=7),
        lambda d: d["demand"].update(vehicles_in_window=10),
        lambda d: d["demand"].update(files=[]),
        lambda d: d["gate_run"].pop("begin_s"),
        lambda d: d["gates"][0].pop("lanes"),
    ],
)
def test_any_edit_of_the_site_file_is_refused(grid, tmp_path: Path, edit) -> None:
    site = grid[3]
    copy = Path(shutil.copytree(site.directory, tmp_path / "copy"))
    doc = json.loads((copy / "site.json").read_text())
    edit(doc)
    (copy / "site.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="was edited since import"):
        load_site(copy)


def test_another_window_is_another_site_and_the_window_bounds_the_demand(grid, tmp_path: Path) -> None:
    net, routes, box, site = grid
    request = ImportRequest(
        network=net, routes=(routes,), region=RegionSpec(bbox=box), out=tmp_path / "late", begin_s=3000.0
    )
    late = load_site(import_site(request))
    assert late.fingerprint() != site.fingerprint()
    assert len(site_trips(late, 1.0, 1)) == late.demand_vehicles < site.demand_vehicles


def test_a_box_holds_its_boundary(grid, tmp_path: Path) -> None:
    net, routes, _, _ = grid
    side = SMALL.site.grid_blocks * SMALL.site.link_length_m
    request = ImportRequest(
        network=net, routes=(routes,), region=RegionSpec(bbox=(0.0, 0.0, side, side)), out=tmp_path / "b"
    )
    site = load_site(import_site(request))
    assert "g0_0to1_0_0" in site.region_edges  # on the box's bottom edge


def test_bad_polygons_flows_and_departures_get_one_line(grid, tmp_path: Path, capsys) -> None:
    net, routes, box, _ = grid
    base = ["network", "import", str(net), "--out", str(tmp_path / "s")]
    x0, y0, x1, y1 = box
    ring = [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]
    for geometry, needle in (
        (
            {"type": "Polygon", "coordinates": [[[x0, y0], [float("nan"), y0], [x1, y1], [x0, y0]]]},
            "two finite numbers",
        ),
        ({"type": "Polygon", "coordinates": [ring, ring]}, "with holes is not read"),
        ({"type": "Polygon", "coordinates": 5}, "list of rings"),
        ({"type": "Polygon", "coordinates": []}, "list of rings"),
    ):
        polygon = tmp_path / "p.geojson"
        polygon.write_text(json.dumps(geometry))
        _one_line(capsys, [*base, "--routes", str(routes), "--polygon", str(polygon)], needle)
    flow = tmp_path / "flow.rou.xml"
    flow.write_text('<routes><flow id="f" begin="0" end="100" period="0" from="f0up" to="o0out"/></routes>\n')
    _one_line(capsys, [*base, "--routes", str(flow), "--bbox", *map(str, box)], "period > 0 s")
    far = tmp_path / "far.rou.xml"
    far.write_text(
        '<routes><trip id="a" depart="0" from="f0up" to="o0out"/>'
        '<trip id="b" depart="1e8" from="f0up" to="o0out"/></routes>\n'
    )
    _one_line(capsys, [*base, "--routes", str(far), "--bbox", *map(str, box)], "allowed: at most 168 h")
    bare = tmp_path / "bare.net.xml"
    bare.write_text("<net></net>\n")
    _one_line(
        capsys,
        [
            "network",
            "import",
            str(bare),
            "--routes",
            str(routes),
            "--bbox",
            "0",
            "0",
            "1",
            "1",
            "--out",
            str(tmp_path / "x"),
        ],
        "sumolib can read",
    )


def test_unsorted_departures_all_reach_the_gate_run(grid, tmp_path: Path) -> None:
    net, _, box, _ = grid
    routes = tmp_path / "unsorted.rou.xml"
    trips = "".join(f'<trip id="t{d}" depart="{d}" from="f{k}up" to="o1out"/>' for k, d in enumerate((300, 0, 100)))
    routes.write_text(f"<routes>{trips}</routes>\n")
    out = import_site(ImportRequest(network=net, routes=(routes,), region=RegionSpec(bbox=box), out=tmp_path / "s"))
    doc = json.loads((out / "site.json").read_text())
    assert doc["gate_run"]["statistics"]["vehicles_loaded"] == 3
    assert sum(g["vehicles"] for g in doc["gates"]) == 3


def test_a_scenario_on_a_site_refuses_what_it_cannot_run(grid, tmp_path: Path, capsys) -> None:
    site = grid[3]
    assert Scenario(site=site).name == site.name  # not the grid's "study-5x5"
    with pytest.raises(ValueError, match=r"control_cycle_s must be >= 1 s"):
        Scenario(site=site, control_cycle_s=0.5)
    with pytest.raises(ValueError, match="busiest 15 minutes"):
        Scenario(site=site, demand_scale=1e4)
    with pytest.raises(ValueError, match="must be an imported site's object"):
        Scenario.from_dict({**Scenario(site=site).to_dict(), "site": str(site.directory)})
    with pytest.raises(ValueError, match="are fields of the grid site"):
        Scenario.from_dict({**Scenario(site=site).to_dict(), "grid_blocks": 3})
    base = ["evaluate", "--site", str(site.directory), "--plant", "micro", "--seeds", "1"]
    _one_line(
        capsys,
        [*base, "--controller", "mpc"],
        "does not run on the imported site",
    )


def test_a_moved_site_keeps_its_run_keys(grid, tmp_path: Path) -> None:
    site = grid[3]
    moved = load_site(shutil.copytree(site.directory, tmp_path / "moved"))
    keys = [RunSpec("micro", "npc", 1, Scenario(site=s).to_dict()).key() for s in (site, moved)]
    assert keys[0] == keys[1]
