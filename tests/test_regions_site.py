"""Regions of an imported site (issue 35): the study grid (3 x 3 blocks, imported through the
same path as any network) split into its centre and its periphery, the partition's checks on
bad input, and each region measured in the same SUMO loading run (their accumulations add up
to the site region's)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from micro.partition_loading import run_loading_partition
from micro.site_import import ImportRequest, import_site
from micro.site_loading import run_loading
from micro.site_partition import REST, SitePartition, partition_site, read_partition
from micro.site_region import RegionSpec, read_network
from perimeter_dual.cli import main
from perimeter_dual.core.imported_site import load_site
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site import GridSite
from tests.test_site_import import _grid_files

pytestmark = pytest.mark.micro

GRID = Scenario(name="regions-test", site=GridSite(grid_blocks=3, n_inner_od_points=10), demand_scale=0.1)
L = GRID.site.link_length_m
CENTRE = RegionSpec(bbox=(L - 50.0, L - 50.0, 2 * L + 50.0, 2 * L + 50.0))


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("regions")
    net, routes, box = _grid_files(GRID, folder)
    return load_site(
        import_site(ImportRequest(network=net, routes=(routes,), region=RegionSpec(bbox=box), out=folder / "site"))
    )


def test_the_grid_splits_into_centre_and_periphery(site) -> None:
    partition = partition_site(site, [("centre", CENTRE), ("periphery", REST)])
    centre, periphery = partition.regions
    assert set(centre.edges) | set(periphery.edges) == set(site.region_edges)
    assert not set(centre.edges) & set(periphery.edges)
    # the centre block's 4 junctions: 8 links between them and their inner OD points' connectors
    assert len(centre.edges) >= 8 and len(periphery.edges) > len(centre.edges)
    assert [(i, h) for i, h, _ in partition.boundaries] == [(0, 1), (1, 0)]
    # every link from a centre junction to a periphery junction crosses: 8 each way on 3 x 3 blocks
    assert all(len(edges) == 8 for _, _, edges in partition.boundaries)
    assert partition.outer_gates[0] == () and set(partition.outer_gates[1]) == {g.edge for g in site.gates}
    assert partition.next_region == ((0, 1), (0, 1))
    again = SitePartition.from_dict(json.loads(json.dumps(partition.to_dict())), site)
    assert again == partition and again.fingerprint() == partition.fingerprint()


def test_an_edited_partition_or_one_of_another_site_is_refused(site, tmp_path: Path) -> None:
    doc = partition_site(site, [("centre", CENTRE), ("periphery", REST)]).to_dict()
    edited = json.loads(json.dumps(doc))
    edited["regions"][0]["edges"].pop()
    with pytest.raises(ValueError, match="edited"):
        SitePartition.from_dict(edited, site)
    other = {**doc, "site_fingerprint": "0" * 64}
    with pytest.raises(ValueError, match="another site"):
        SitePartition.from_dict(other, site)
    with pytest.raises(ValueError, match="no such partition"):
        read_partition(tmp_path / "missing.json", site)


def _corner_edges(site, corner: tuple[float, float]) -> list[str]:
    net = read_network(site.network_path).net
    near = []
    for eid in site.region_edges:
        edge = net.getEdge(eid)
        ends = [n.getCoord()[:2] for n in (edge.getFromNode(), edge.getToNode())]
        if all(abs(x - corner[0]) <= L + 1 and abs(y - corner[1]) <= 45 for x, y in ends):
            near.append(eid)
    return near


@pytest.mark.parametrize(
    ("regions", "message"),
    [
        ([("centre", CENTRE)], "at least 2 regions"),
        ([("a", REST), ("b", REST)], "only one region can be the rest"),
        ([("centre", CENTRE), ("again", CENTRE), ("periphery", REST)], "overlap"),
        ([("centre", CENTRE), ("centre", REST)], "distinct"),
        ([("centre", CENTRE), ("east", RegionSpec(bbox=(2 * L + 60, -60, 3 * L + 60, 3 * L + 60)))], "in no region"),
        ([("nowhere", RegionSpec(bbox=(L + 60, L + 60, L + 100, L + 100))), ("rest", REST)], "holds no"),
    ],
)
def test_a_bad_partition_is_refused_in_one_line(site, regions, message) -> None:
    with pytest.raises(ValueError, match=message):
        partition_site(site, regions)


def test_a_region_that_is_not_connected_is_refused(site, tmp_path: Path) -> None:
    pieces = _corner_edges(site, (0.0, 0.0)) + _corner_edges(site, (3 * L, 3 * L))
    listed = tmp_path / "corners.txt"
    listed.write_text("\n".join(pieces) + "\n")
    with pytest.raises(ValueError, match="not connected"):
        partition_site(site, [("corners", RegionSpec(edges=listed)), ("rest", REST)])


def test_more_regions_than_the_site_holds_are_refused(site) -> None:
    too_many = [(f"r{i}", CENTRE) for i in range(len(site.region_edges) // 4 + 1)]
    with pytest.raises(ValueError, match="need at least 4 edges each"):
        partition_site(site, too_many)


def test_the_regions_accumulations_add_up_to_the_sites_in_one_loading_run(site) -> None:
    partition = partition_site(site, [("centre", CENTRE), ("periphery", REST)])
    whole = run_loading(site, 1.0, 1)
    both = run_loading_partition(site, partition, 1.0, 1)
    centre, periphery = both.regions
    n = min(len(whole.accumulation_veh), len(centre.accumulation_veh), len(periphery.accumulation_veh))
    total = np.asarray(centre.accumulation_veh[:n]) + np.asarray(periphery.accumulation_veh[:n])
    assert np.allclose(total, whole.accumulation_veh[:n], rtol=1e-9, atol=1e-9)
    assert max(centre.accumulation_veh) > 0 and max(periphery.accumulation_veh) > 0
    # each region's Edie accumulation against its visits' own count (independent of edgeData)
    for run in (centre, periphery):
        assert np.mean(run.accumulation_from_visits_veh) == pytest.approx(np.mean(run.accumulation_veh), rel=0.1)
    # every trip enters the periphery first (the centre has no outer gate); some end in the centre
    assert both.trips and all(t.origin == 1 or t.gate == -1 for t in both.trips)
    assert {t.destination for t in both.trips} == {0, 1}
    # the centre's entries are the periphery's boundary crossings into it (no outer gate feeds it)
    assert sum(centre.inflow_veh_h) > 0 and sum(centre.inflow_veh_h) == pytest.approx(
        sum(centre.outflow_veh_h), rel=0.02
    )


def test_the_partition_and_mfd_commands(site, tmp_path: Path, capsys) -> None:
    box = ",".join(f"{v:g}" for v in CENTRE.bbox)
    part = tmp_path / "partition"
    args = ["regions", "partition", str(site.directory), "--region", f"centre=bbox:{box}", "--region", "periphery=rest"]
    assert main([*args, "--out", str(part)]) == 0
    assert (part / "partition.json").is_file() and (part / "partition.png").is_file()
    assert "centre:" in capsys.readouterr().out
    out = tmp_path / "mfd"
    mfd = ["regions", "mfd", str(site.directory), "--partition", str(part), "--scales", "1", "--seeds", "1", "2"]
    assert main([*mfd, "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| centre |" in table and "| periphery |" in table
    written = {"regions_mfd.json", "regions_mfd.md", "regions_mfd.png", "regions_calibration.json", "runs"}
    assert {p.name for p in out.iterdir()} >= written | {"regions_heldout.json", "regions_heldout.md"}
    assert "Held-out loading runs (seed 2" in table and "| 1 | centre |" in table  # the held-out targets
    assert main([*mfd, "--out", str(out)]) == 0  # cached: nothing runs again
    assert "2 cached, 0 to run" in capsys.readouterr().err
    _check_calibration(site, part, out / "regions_calibration.json")
    compare = ["regions", "compare", str(site.directory), "--partition", str(part), "--seeds", "1", "2"]
    calibration = ["--calibration", str(out / "regions_calibration.json")]
    controllers = ["--controllers", "npc", "pi-outer", "greedy", "pi-regions"]
    assert main([*compare, *calibration, *controllers, "--out", str(tmp_path / "cmp")]) == 0
    assert "| pi-regions - pi-outer |" in capsys.readouterr().out
    train = ["regions", "train", str(site.directory), "--partition", str(part), *calibration, "--seed", "2"]
    assert main([*train, "--timesteps", "256", "--envs", "4", "--out", str(tmp_path / "ppo")]) == 0
    policy = ["--policy", str(tmp_path / "ppo" / "policy.zip")]
    assert (
        main(
            [*compare, *calibration, *policy, "--controllers", "pi-outer", "ppo-regions", "--out", str(tmp_path / "p")]
        )
        == 0
    )
    assert "| ppo-regions - pi-outer |" in capsys.readouterr().out
    assert main([*compare, *calibration, "--controllers", "ppo-regions", "--out", str(tmp_path / "p")]) == 2
    assert "ppo-regions needs a policy" in capsys.readouterr().err
    other = tmp_path / "other.json"
    doc = json.loads((out / "regions_calibration.json").read_text())
    other.write_text(json.dumps({**doc, "partition_fingerprint": "f" * 64}))
    assert main([*compare, "--calibration", str(other), "--out", str(tmp_path / "cmp2")]) == 2
    assert "another partition" in capsys.readouterr().err
    for bad in ("centre=bbox:1,2,3", "centre", "centre=circle:5"):
        with pytest.raises(SystemExit) as stop:
            main([*args[:3], "--region", bad, "--out", str(part)])
        assert stop.value.code == 2
        assert "--region" in capsys.readouterr().err


def _check_calibration(site, part: Path, path: Path) -> None:
    """The calibrated network is the partition's: its regions' storages as jam accumulations,
    its boundaries and routes, every trip of the scale-1 runs in its demand."""
    from calibration.regions_calibrate import RegionsCalibration

    partition = read_partition(part, site)
    doc = json.loads(path.read_text())
    calibration = RegionsCalibration.from_dict(doc, partition.fingerprint())
    net = calibration.network
    assert net.names == ("centre", "periphery")
    assert [m.jam_accumulation_veh for m in net.regions] == pytest.approx([r.storage_veh for r in partition.regions])
    assert net.boundaries == ((0, 1), (1, 0)) and net.next_region == partition.next_region
    assert len(net.gate_regions) == len(partition.outer_gates[1]) and set(net.gate_regions) == {1}
    assert 0.8 * site.demand_vehicles <= calibration.demand.total_veh() <= 1.05 * site.demand_vehicles
    with pytest.raises(ValueError, match="another partition"):
        RegionsCalibration.from_dict(doc, "0" * 64)


def test_the_partitioner_finds_connected_regions_of_low_density_variance(site, tmp_path: Path) -> None:
    """A density field dense west of the grid's middle and light east of it: the normalized cut
    finds the two halves (connected, accepted as a partition), and refuses what cannot be."""
    from micro.site_partitioner import find_regions, partition_quality

    network = read_network(site.network_path).net
    middle = 1.5 * L

    def density(edge: str) -> float:
        x = sum(network.getEdge(edge).getFromNode().getCoord()[:1] + network.getEdge(edge).getToNode().getCoord()[:1])
        return 40.0 if x / 2 < middle else 5.0

    densities = {e: density(e) for e in site.region_edges}
    found = find_regions(site, densities, 2, seed=1)
    assert found == find_regions(site, densities, 2, seed=1)  # seeded
    assert sorted(e for r in found for e in r) == sorted(site.region_edges)
    quality = partition_quality(densities, found)
    assert quality["within_variance_share"] < 0.3  # one region per half, up to the edges on the middle line
    assert quality["regions"][0]["mean_density_veh_km_lane"] > quality["regions"][1]["mean_density_veh_km_lane"]
    partition = partition_site(site, [(f"r{i}", _edges_spec(tmp_path, edges, i)) for i, edges in enumerate(found)])
    assert partition.k == 2
    with pytest.raises(ValueError, match="at least 2 regions"):
        find_regions(site, densities, 1)
    with pytest.raises(ValueError, match="need at least 4 edges each"):
        find_regions(site, densities, len(site.region_edges))
    with pytest.raises(ValueError, match="no density for"):
        find_regions(site, {}, 2)


def _edges_spec(folder: Path, edges: list[str], index: int) -> RegionSpec:
    path = folder / f"r{index}.txt"
    path.write_text("\n".join(edges) + "\n")
    return RegionSpec(edges=path)
