"""The multi-region micro plant (issue 35) on the 3 x 3 grid imported as a site and split into
centre and periphery: meters on every boundary act, each region's measurement holds against
SUMO's own edgeData, every multi-region controller runs on SUMO, and the SUMO comparison is
stored per episode and resumes. The boundary meters' programme is checked in the fast lane; the
SUMO episodes run in the slow lane."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from micro.regions_plant import RegionsMicroPlant, boundary_phases
from micro.site_import import ImportRequest, import_site
from micro.site_partition import REST, partition_site
from micro.site_region import RegionSpec
from perimeter_dual.core.imported_site import load_site
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import EpisodeStatus
from tests.test_regions_site import CENTRE, GRID
from tests.test_site_import import _grid_files

SCALE = 2.0


@pytest.mark.parametrize(
    ("u", "expected"),
    [
        (1.0, [(96.0, "GG")]),
        (0.5, [(48.0, "GG"), (48.0, "rr")]),
        (0.001, [(1.0, "GG"), (95.0, "rr")]),
        (0.0, [(96.0, "rr")]),
    ],
)
def test_a_boundary_meter_is_green_for_its_share_of_the_cycle(u: float, expected) -> None:
    phases = boundary_phases(u, 96.0, 2)
    assert phases == expected
    assert sum(d for d, _ in phases) == 96.0


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory):
    """The site, its centre / periphery partition and the partition's calibration (loading runs
    at scales 1 and 2, seeds 1 and 2)."""
    from calibration.regions_calibrate import calibrate_regions
    from calibration.regions_mfd import measure_regions_mfd

    folder = tmp_path_factory.mktemp("regions-micro")
    net, routes, box = _grid_files(GRID, folder)
    site = load_site(
        import_site(ImportRequest(network=net, routes=(routes,), region=RegionSpec(bbox=box), out=folder / "site"))
    )
    partition = partition_site(site, [("centre", CENTRE), ("periphery", REST)])
    mfd = measure_regions_mfd(site, partition, [1.0, SCALE], [1, 2], cache=folder / "runs")
    return site, partition, calibrate_regions(mfd), folder


def _plant(case) -> RegionsMicroPlant:
    site, partition, calibration, _ = case
    scenario = Scenario(name=site.name, site=site, demand_scale=SCALE, control_cycle_s=calibration.cycle_s)
    return RegionsMicroPlant(scenario, partition, calibration.plant(demand_scale=SCALE))


class _Fixed:
    """Every boundary at one control u, the gates open."""

    def __init__(self, u: float):
        self.u, self.name = u, f"u={u:g}"

    def reset(self, plant) -> None:
        self.n_boundaries = len(plant.network.boundaries)

    def act(self, observation):
        return None, np.full((1, self.n_boundaries), self.u)


def _episode(case, controller) -> tuple[list, object]:
    from perimeter_dual.controllers.regions import run_regions_episode

    plant = _plant(case)
    seen: list = []
    try:
        (summary,) = run_regions_episode(plant, controller, [1], observe=seen.append)
    finally:
        plant.close()
    return seen, summary


def _by_vehicle(plant: RegionsMicroPlant) -> np.ndarray:
    """n_ij counted vehicle by vehicle through libsumo (where each is, the last region on its route)."""
    import libsumo

    region_of = {e: r for r, edges in enumerate(plant.metered_network.region_counted_edges) for e in edges}
    own = {e: r for r, region in enumerate(plant.partition.regions) for e in region.edges}
    n = np.zeros((plant.partition.k, plant.partition.k))
    for v in libsumo.vehicle.getIDList():
        here = region_of.get(libsumo.vehicle.getRoadID(v))
        if here is not None:
            bound = [own[e] for e in libsumo.vehicle.getRoute(v) if e in own]
            n[here, bound[-1] if bound else here] += 1
    return n


def _departure_edges(plant: RegionsMicroPlant) -> list[tuple[str, float, float]]:
    """Each vehicle's departure edge, departure and arrival [s], from SUMO's tripinfo output."""
    import xml.etree.ElementTree as ET

    trips = ET.parse(plant._dir / "tripinfo.xml").getroot().iter("tripinfo")
    return [(t.get("departLane", "").rsplit("_", 1)[0], float(t.get("depart")), float(t.get("arrival"))) for t in trips]


@pytest.mark.micro
@pytest.mark.slow
def test_each_regions_measurement_holds_vehicle_by_vehicle_and_against_edgedata(case) -> None:
    plant = _plant(case)
    seen = [plant.reset([1])]
    try:
        while not (seen[-1].done[0] or seen[-1].truncated[0]):
            seen.append(plant.step(None, None))
            if len(seen) % 4 == 0 and plant.status is EpisodeStatus.RUNNING:
                assert np.array_equal(seen[-1].accumulation_veh[0], _by_vehicle(plant))
        (summary,) = plant.summaries()
        departed = _departure_edges(plant)
    finally:
        plant.close()
    assert summary.status is EpisodeStatus.COMPLETED and summary.trips_completed == summary.trips_generated
    # every entry into a region is a departure on a region's edge or a pass through an outer gate
    # (of the vehicles on the road at some cycle's end: a trip that begins and ends between two
    # is in no count of the plant)
    inside = {e for region in case[1].regions for e in region.edges}
    ends = [case[0].demand_window_s[0] + o.time_s for o in seen]
    seen_departed = [e for e, t0, t1 in departed if any(t0 <= t < t1 for t in ends)]
    entered = sum(o.entered_veh[0].sum() for o in seen)
    assert seen[-1].gate_arrived_veh[0].sum() + sum(e in inside for e in seen_departed) == entered
    assert len(seen_departed) > 0.95 * len(departed)
    assert all(np.all(b.gate_arrived_veh <= a.gate_arrived_veh) for b, a in itertools.pairwise(seen))
    n = np.array([o.region_accumulation_veh[0] for o in seen])
    # vehicle-hours in each region: the cycle-end samples (trapezoid) against edgeData's (every
    # step): within 10 % (the samples fall at one phase of the grid's signal cycle)
    sampled = 0.5 * (n[1:] + n[:-1]).sum(axis=0) * case[2].cycle_s / 3600.0
    assert sampled == pytest.approx(summary.tts_inside_h, rel=0.10)
    assert summary.tts_outside_h > 0
    assert summary.tts_h == pytest.approx(sum(summary.tts_inside_h) + summary.tts_outside_h)
    for before, after in itertools.pairwise(seen):  # per region, every cycle: the change is what moved
        moved = after.entered_veh + after.transfer_in_veh - after.transfer_out_veh - after.completed_veh
        assert np.array_equal(after.region_accumulation_veh - before.region_accumulation_veh, moved)
    # trips bound for the centre are in the periphery at some point (they all enter there)
    assert max(o.accumulation_veh[0, 1, 0] for o in seen) > 0
    assert sum(o.transfer_veh[0].sum() for o in seen) > 0


@pytest.mark.micro
@pytest.mark.slow
def test_boundary_meters_hold_transfers_back(case) -> None:
    open_, open_summary = _episode(case, _Fixed(1.0))
    held, held_summary = _episode(case, _Fixed(0.1))
    moved = [sum(o.transfer_veh[0].sum() for o in run[:40]) for run in (open_, held)]
    assert moved[1] < 0.9 * moved[0]  # the first hour: u = 0.1 (green 10 s of 96) passes less than open
    halted = [max(o.boundary_queue_veh[0].sum() for o in run[:40]) for run in (open_, held)]
    assert halted[1] > halted[0]  # and more stand at the boundary meters
    assert held_summary.tts_h > open_summary.tts_h


@pytest.mark.micro
@pytest.mark.slow
def test_the_micro_comparison_runs_every_controller_stores_each_episode_and_resumes(case, capsys) -> None:
    from perimeter_dual.cli import main

    site, partition, _, folder = case
    (folder / "part").mkdir(exist_ok=True)
    (folder / "part" / "partition.json").write_text(json.dumps(partition.to_dict()))
    (folder / "cal.json").write_text(json.dumps(case[2].to_dict()))
    args = ["regions", "compare", str(site.directory), "--partition", str(folder / "part"), "--plant", "micro"]
    args += ["--calibration", str(folder / "cal.json"), "--seeds", "1", "2", "--demand-scale", f"{SCALE:g}"]
    args += ["--controllers", "pi-outer", "greedy", "pi-regions", "mpc-regions", "--out", str(folder / "cmp")]
    assert main(args) == 0
    out = capsys.readouterr()
    assert "SUMO (micro plant" in out.out and "| mpc-regions - pi-outer |" in out.out
    doc = json.loads((folder / "cmp" / "comparison.json").read_text())
    assert doc["plant"] == "micro" and set(doc["runs"]) == {"pi-outer", "greedy", "pi-regions", "mpc-regions"}
    assert all(v == "completed" for run in doc["runs"].values() for v in run["status"].values())
    assert doc["runs"]["mpc-regions"]["median_solve_ms"] > 0
    figures = doc["runs"]["greedy"]["interfaces"]["1"]  # each run keeps its gates' and boundaries' figures
    assert sum(figures["gates"]["arrived_veh"]) > 0 and len(figures["boundaries"]["mean_u"]) == len(doc["boundaries"])
    assert "At the outer gates" in out.out and "halted at its meters" in out.out
    # a rerun reads every episode back; an edited key reruns that one alone
    assert main(args) == 0
    assert "8 stored, 0 to run" in capsys.readouterr().err
    path = folder / "cmp" / "runs" / "greedy-2.json"
    stored = json.loads(path.read_text())
    path.write_text(json.dumps({**stored, "key": "0" * 64}))
    assert main(args) == 0
    assert "7 stored, 1 to run" in capsys.readouterr().err
    assert json.loads(path.read_text())["record"]["tts_h"] == pytest.approx(stored["record"]["tts_h"])


@pytest.mark.micro
@pytest.mark.slow
def test_a_model_of_another_partition_or_two_seeds_are_refused(case) -> None:
    from calibration.regions_calibrate import RegionsCalibration

    site, partition, calibration, _ = case
    scenario = Scenario(name=site.name, site=site, demand_scale=SCALE, control_cycle_s=calibration.cycle_s)
    model = calibration.plant(demand_scale=SCALE)
    doc = calibration.to_dict()
    doc["boundaries"] = [[1, 0], [0, 1]]
    doc["boundary_capacity_veh_h"] = doc["boundary_capacity_veh_h"][::-1]
    swapped = RegionsCalibration.from_dict(doc, partition.fingerprint()).plant(demand_scale=SCALE)
    with pytest.raises(ValueError, match="not the partition's"):
        RegionsMicroPlant(scenario, partition, swapped)
    slow = Scenario(name=site.name, site=site, demand_scale=SCALE, control_cycle_s=2 * calibration.cycle_s)
    with pytest.raises(ValueError, match="control cycle"):
        RegionsMicroPlant(slow, partition, model)
    plant = RegionsMicroPlant(scenario, partition, model)
    with pytest.raises(ValueError, match="one episode at a time"):
        plant.reset([1, 2])
    plant.reset([1])
    try:
        with pytest.raises(ValueError, match="boundary_control must be 2"):
            plant.step(None, [0.5])
        with pytest.raises(ValueError, match="gate_rate_veh_h must be"):
            plant.step([-1.0] * len(model.network.gate_regions), None)
    finally:
        plant.close()


@pytest.mark.micro
@pytest.mark.slow
def test_the_partitioner_on_a_loading_runs_densities_beats_the_hand_drawn_split(case, tmp_path, capsys) -> None:
    from micro.site_partition import read_partition
    from micro.site_partitioner import edge_densities, find_regions, partition_quality
    from perimeter_dual.cli import main

    site, partition, _, _ = case
    densities = edge_densities(site, SCALE, 101)
    assert set(densities) == set(site.region_edges) and max(densities.values()) > 0
    found = find_regions(site, densities, 2)
    given = partition_quality(densities, [r.edges for r in partition.regions])
    # the found regions explain far more of the density variance than the hand-drawn split (seeds
    # 101-103 here: 0.53-0.56 of it left within against 0.99)
    assert partition_quality(densities, found)["within_variance_share"] <= 0.8 * given["within_variance_share"]
    out = tmp_path / "found"
    assert (
        main(["regions", "partition", str(site.directory), "--find", "2", "--scale", f"{SCALE:g}", "--out", str(out)])
        == 0
    )
    assert "within-region share of the density variance" in capsys.readouterr().out
    written = read_partition(out, site)
    assert [set(r.edges) for r in written.regions] == [set(r) for r in found]


@pytest.mark.micro
@pytest.mark.slow
def test_the_plant_checker_passes_on_the_multi_region_micro_plant(case) -> None:
    """Vehicles conserved per region every cycle, every vehicle SUMO was given in a region, at a
    gate, waiting, outside or arrived; the same seed the same episode; a NaN control refused."""
    from perimeter_dual.core.regions_checker import check_regions_plant

    check_regions_plant(lambda: _plant(case), lambda obs, cycle: (None, np.full((1, 2), 0.5)), seeds=(1,))
