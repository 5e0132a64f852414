"""`network import`: a SUMO network, its demand and a region made a site folder (issue 34).

The known answer: the study grid, written out as a SUMO network with one replication's trips
and imported with a box around its region, gives the built-in site's gates (one per feeder,
each carrying traffic). Bad input gets one line and writes nothing. The real networks (RESCO's
ingolstadt21 and cologne8 from the sumo-rl wheel) are imported in the slow lane.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from micro.episode import MicroOptions, write_episode_files
from micro.network import build_network
from micro.site_import import ImportRequest, import_site, resco_file
from micro.site_plant import SiteMicroPlant
from micro.site_region import RegionSpec
from perimeter_dual.cli import main
from perimeter_dual.core.imported_site import load_site
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site import GridSite

pytestmark = pytest.mark.micro

SMALL = Scenario(name="import-test", site=GridSite(grid_blocks=2, n_inner_od_points=10), demand_scale=0.05)


def _grid_files(scenario: Scenario, folder: Path) -> tuple[Path, Path, tuple[float, float, float, float]]:
    """The scenario's network, one replication's trips, and a box around its region (the inner OD
    points' 40 m connectors inside it, the meters 68 m outside it)."""
    net = build_network(scenario, cache_dir=folder / "cache")
    files = write_episode_files(scenario, 1, options=MicroOptions(), directory=folder / "episode")
    side = scenario.site.grid_blocks * scenario.site.link_length_m
    return net.net, files.routes, (-50.0, -50.0, side + 50.0, side + 50.0)


def small_site(folder: Path):
    """The small grid's files and the site imported from them (the fixture of the site tests)."""
    net, routes, box = _grid_files(SMALL, folder)
    request = ImportRequest(network=net, routes=(routes,), region=RegionSpec(bbox=box), out=folder / "site")
    return net, routes, box, load_site(import_site(request))


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, tuple[float, float, float, float]]:
    return _grid_files(SMALL, tmp_path_factory.mktemp("grid"))


def _request(net: Path, routes: Path, out: Path, **region: object) -> ImportRequest:
    return ImportRequest(network=net, routes=(routes,), region=RegionSpec(**region), out=out)


def test_the_study_grid_imports_with_the_built_in_sites_gates(grid, tmp_path: Path) -> None:
    net, routes, box = grid
    out = import_site(_request(net, routes, tmp_path / "site", bbox=box))
    site = load_site(out)
    layout = build_network(SMALL, cache_dir=net.parent.parent).layout
    assert [g.edge for g in site.gates] == sorted(layout.feeder_dn_edges)
    assert site.n_feeders == SMALL.site.n_feeders == 12
    assert all(g.vehicles > 0 and g.metered for g in site.gates)
    assert set(site.region_edges) == set(layout.grid_edges) | set(layout.connector_edges)
    assert site.region_length_km == pytest.approx(SMALL.site.inner_link_length_km + 2 * 10 * 0.040, rel=0.02)
    # every exogenous trip enters through exactly one gate
    doc = json.loads((out / "site.json").read_text())
    assert sum(g.vehicles for g in site.gates) == doc["gate_run"]["trip_kinds"]["outside_to_inside"]
    # every feeder ends at a boundary signal: its inbound green is a share of the cycle, and with no
    # exits from the region no phase serves inbound and outbound at once
    signals = doc["perimeter_signals"]
    assert sorted(signals) == [g.edge for g in site.gates]
    assert all(0 < p["inbound_green_share"] < 1 and p["phases_inbound_and_outbound"] == [] for p in signals.values())
    assert (out / "site.png").stat().st_size > 10_000
    assert (out / "gates.csv").read_text().count("\n") == 13


def test_a_region_given_by_its_edges_finds_the_same_gates(grid, tmp_path: Path) -> None:
    net, routes, box = grid
    by_box = load_site(import_site(_request(net, routes, tmp_path / "box", bbox=box)))
    edges = tmp_path / "region.txt"
    edges.write_text("# the region\n" + "\n".join(by_box.region_edges) + "\n")
    by_edges = load_site(import_site(_request(net, routes, tmp_path / "edges", edges=edges)))
    assert [g.edge for g in by_edges.gates] == [g.edge for g in by_box.gates]
    assert by_edges.fingerprint() == by_box.fingerprint()  # the same region and gates: one site


def test_a_polygon_in_network_coordinates_gives_the_boxs_region(grid, tmp_path: Path) -> None:
    net, routes, (x0, y0, x1, y1) = grid
    polygon = tmp_path / "region.geojson"
    ring = [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]
    polygon.write_text(json.dumps({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}}))
    by_polygon = load_site(import_site(_request(net, routes, tmp_path / "poly", polygon=polygon)))
    by_box = load_site(import_site(_request(net, routes, tmp_path / "box", bbox=(x0, y0, x1, y1))))
    assert by_polygon.region_edges == by_box.region_edges


def test_min_gate_veh_leaves_the_quiet_gates_open(grid, tmp_path: Path) -> None:
    net, routes, box = grid
    everything = load_site(import_site(_request(net, routes, tmp_path / "all", bbox=box)))
    threshold = sorted(g.vehicles for g in everything.gates)[6]
    request = ImportRequest(
        network=net, routes=(routes,), region=RegionSpec(bbox=box), out=tmp_path / "busy", min_gate_veh=threshold
    )
    busy = load_site(import_site(request))
    assert {g.edge for g in busy.metered_gates} == {g.edge for g in everything.gates if g.vehicles >= threshold}
    assert 0 < busy.n_feeders < everything.n_feeders
    doc = json.loads((tmp_path / "busy" / "site.json").read_text())
    assert set(doc["metering"]["open"]) == {g.edge for g in busy.gates if not g.metered}
    assert busy.fingerprint() != everything.fingerprint()


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()  # progress lines, then the error
    errors = [line for line in lines if line.startswith("perimeter-dual:")]
    assert len(errors) == 1 and errors[0] == lines[-1], lines
    err = errors[0]
    for needle in needles:
        assert needle in err, err
    return err


def test_bad_input_gets_one_line_and_writes_nothing(grid, tmp_path: Path, capsys) -> None:
    net, routes, (x0, y0, x1, y1) = grid
    out = tmp_path / "site"
    base = ["network", "import", str(net), "--routes", str(routes), "--out", str(out)]
    _refused(capsys, [*base, "--bbox", "5000", "5000", "6000", "6000"], "lies outside the network")
    _refused(capsys, [*base, "--bbox", "20", "20", "30", "30"], "holds no car edge")
    _refused(capsys, [*base, "--bbox", "-1000", "-1000", "3000", "3000"], "every car edge")
    _refused(capsys, [*base, "--bbox", "1", "1", "0", "0"], "--bbox must be X0 Y0 X1 Y1")
    _refused(
        capsys,
        ["network", "import", str(routes), "--bbox", "0", "0", "1", "1", "--out", str(out)],
        "not a SUMO network",
        "<routes>",
    )
    stray = tmp_path / "stray.rou.xml"
    stray.write_text('<routes><trip id="a" depart="0" from="nowhere" to="f0dn"/></routes>\n')
    _refused(capsys, [*base[:4], str(stray), *base[5:], "--bbox", *map(str, (x0, y0, x1, y1))], "lacks", "'nowhere'")
    # one trip that stays inside: no vehicle crosses a gate
    edges = build_network(SMALL, cache_dir=net.parent.parent).layout.grid_edges
    inside = tmp_path / "inside.rou.xml"
    inside.write_text(f'<routes><trip id="a" depart="0" from="{edges[0]}" to="{edges[-1]}"/></routes>\n')
    _refused(
        capsys, [*base[:4], str(inside), *base[5:], "--bbox", *map(str, (x0, y0, x1, y1))], "no gate carries traffic"
    )
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".site-")]  # no half-written folder
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    _refused(capsys, [*base, "--bbox", *map(str, (x0, y0, x1, y1))], "not an empty folder")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_signal_programmes_given_at_import_run_in_every_run(grid, tmp_path: Path, capsys) -> None:
    """The grid's own programmes (split-phase plans, meters never red) live in an additional file,
    not in its network: imported with --signals, they are the ones the site's metered network runs."""
    import sumolib

    from micro.site_meters import build_metered_network

    net, routes, box = grid
    signals = net.parent / "signals.add.xml"
    base = ["network", "import", str(net), "--routes", str(routes), "--bbox", *map(str, box)]
    assert main([*base, "--signals", str(signals), "--out", str(tmp_path / "site")]) == 0
    capsys.readouterr()
    site = load_site(tmp_path / "site")
    doc = json.loads((tmp_path / "site" / "site.json").read_text())
    programmes = doc["signals"]["programmes"]
    assert set(programmes.values()) == {"fixed", "npc"} and site.signal_paths == (signals.resolve(),)
    # the perimeter signals are described by the programmes given, not the network's own
    assert {p["program"] for p in doc["perimeter_signals"].values()} == {"fixed"}
    plain = load_site(import_site(_request(net, routes, tmp_path / "plain", bbox=box)))
    assert plain.signal_paths == () and plain.fingerprint() != site.fingerprint()
    metered = sumolib.net.readNet(str(build_metered_network(site, cache_dir=tmp_path / "cache").net), withPrograms=True)
    intersection = next(tls for tls, programme in programmes.items() if programme == "fixed")
    assert "fixed" in metered.getTLS(intersection).getPrograms()
    # the site's own SUMO options go into every run; those the package sets are refused
    rerouting = "--device.rerouting.probability 1 --device.rerouting.period 120"
    assert main([*base, "--sumo-args", rerouting, "--out", str(tmp_path / "rerouting")]) == 0
    capsys.readouterr()
    rerouted = load_site(tmp_path / "rerouting")
    assert rerouted.sumo_args == tuple(rerouting.split()) and rerouted.fingerprint() != plain.fingerprint()
    plant = SiteMicroPlant(Scenario(site=rerouted))
    try:
        plant.reset(1)
        assert plant.sumo_args[-4:] == rerouting.split()
    finally:
        plant.close()
    for taken in ("--seed 3", "--time-to-teleport=10", "-e 100"):
        _refused(capsys, [*base, f"--sumo-args={taken}", "--out", str(tmp_path / "b")], "the package sets it")
    bad = tmp_path / "bad.add.xml"
    bad.write_text('<additional><tlLogic id="nowhere" programID="x" type="static"/></additional>\n')
    _refused(capsys, [*base, "--signals", str(bad), "--out", str(tmp_path / "b")], "names a signal the network lacks")
    _refused(capsys, [*base, "--signals", str(routes), "--out", str(tmp_path / "b")], "holds no <tlLogic>")
    assert not (tmp_path / "b").exists()


def test_a_site_refuses_a_changed_network_or_an_edited_site_file(grid, tmp_path: Path, capsys) -> None:
    net, routes, box = grid
    mine = tmp_path / "region.net.xml"
    shutil.copy(net, mine)
    out = import_site(_request(mine, routes, tmp_path / "site", bbox=box))
    assert main(["network", "show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "12 metered, 0 open" in shown and shown.count("perimeter signal at gate") == 12
    doc = json.loads((out / "site.json").read_text())
    edited = dict(doc, metering={**doc["metering"], "metered": doc["metering"]["metered"][1:]})
    (out / "site.json").write_text(json.dumps(edited))
    _refused(capsys, ["network", "show", str(out)], "was edited")
    (out / "site.json").write_text(json.dumps(doc))
    with open(mine, "a") as fh:
        fh.write("<!-- changed -->\n")
    _refused(capsys, ["network", "show", str(out)], "changed since import", "import it again")
    _refused(capsys, ["network", "show", str(tmp_path)], "no site.json")


@pytest.mark.slow
def test_the_default_grid_imports_with_its_24_gates(tmp_path: Path) -> None:
    scenario = Scenario()
    net, routes, box = _grid_files(scenario, tmp_path)
    request = ImportRequest(
        network=net, routes=(routes,), region=RegionSpec(bbox=box), out=tmp_path / "s", end_s=3600.0
    )
    site = load_site(import_site(request))  # the first hour reaches every gate
    layout = build_network(scenario, cache_dir=tmp_path / "cache").layout
    assert [g.edge for g in site.gates] == sorted(layout.feeder_dn_edges)
    assert site.n_feeders == 24 and all(g.vehicles > 0 for g in site.gates)


@pytest.mark.slow
def test_ingolstadt21s_central_region(tmp_path: Path) -> None:
    """The issue's measurements of the box x 212300-213500, y 451600-452800 (SUMO 1.28)."""
    out = tmp_path / "ingolstadt21"
    argv = [
        "network",
        "import",
        "resco:ingolstadt21",
        "--bbox",
        "212300",
        "451600",
        "213500",
        "452800",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    site = load_site(out)
    assert len(site.region_edges) == 292
    assert site.region_lane_km == pytest.approx(28.3, abs=0.1)
    assert len(site.gates) == 23
    assert sum(1 for g in site.gates if g.signal) == 2  # gates that end at an existing signal
    assert 18 <= site.n_feeders <= 22  # the gates SUMO's run sends traffic through
    doc = json.loads((out / "site.json").read_text())
    assert len(doc["region"]["signals"]) == 10
    assert doc["network"]["package"] == "sumo-rl"  # found by its path in the wheel, on any machine
    assert doc["demand"]["vehicles"] == 4283 and doc["demand"]["vehicle_types"] == 45


@pytest.mark.slow
def test_cologne8_imports_with_its_sumocfg(tmp_path: Path) -> None:
    out = tmp_path / "cologne8"
    cfg = resco_file("cologne8", ".sumocfg")
    argv = ["network", "import", "--sumocfg", str(cfg), "--bbox", "13700", "17000", "14550", "17700", "--out", str(out)]
    assert main(argv) == 0
    site = load_site(out)
    assert site.demand_window_s == (25200.0, 28800.0)
    assert site.n_feeders >= 4 and site.region_storage_veh > 500


def test_an_edge_list_keeps_a_hash_inside_an_id_and_drops_comments(grid, tmp_path: Path) -> None:
    """netconvert names the pieces of a cut OSM way "-136436468#0": "#" starts a comment only at a
    line's start or after a space."""
    from micro.site_region import _edge_list, read_network

    net, _, _ = grid
    network = read_network(net)
    first = sorted(e.getID() for e in network.net.getEdges())[0]
    listed = tmp_path / "edges.txt"
    listed.write_text(f"# a comment\n{first}  # the first edge\n\n")
    assert _edge_list(listed, network) == [first]
    listed.write_text(f"{first}#0\n")
    with pytest.raises(ValueError, match=f"lacks \\(first: '{first}#0'\\)"):
        _edge_list(listed, network)
