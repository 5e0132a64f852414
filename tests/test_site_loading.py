"""Loading runs and the MFD of an imported site (issue 34, `network mfd`).

The demand's scaling is a seeded draw per (site, scale, seed); Edie's accumulation over the
region agrees with the vehicles that entered minus those that left (two independent SUMO
outputs: edgeData and each vehicle's exit times); the MFD command resumes from its cache. In
the slow lane, ingolstadt21's central region at twice its demand shows its congested branch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from micro.site_loading import run_loading
from perimeter_dual.cli import main
from perimeter_dual.core.imported_site import load_site
from perimeter_dual.core.site_demand import site_demand, site_trips
from tests.test_site_import import small_site

pytestmark = pytest.mark.micro


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("loading")
    return small_site(folder)[3]


def _ids(vehicles) -> list[str]:
    return [v.get("id") for v in vehicles]


def test_the_demand_scale_is_a_seeded_draw(site) -> None:
    original = site_demand(site, 1.0, 1).vehicles
    assert _ids(site_demand(site, 1.0, 7).vehicles) == _ids(original)  # scale 1: the trips as they are
    doubled = site_demand(site, 2.0, 1).vehicles
    assert len(doubled) == 2 * len(original) and len(set(_ids(doubled))) == len(doubled)
    half_1, half_1_again, half_2 = (_ids(site_demand(site, 0.5, s).vehicles) for s in (1, 1, 2))
    assert half_1 == half_1_again and half_1 != half_2
    expected, sigma = 0.5 * len(original), 0.5 * np.sqrt(len(original))
    assert abs(len(half_1) - expected) < 4 * sigma
    departs = [float(v.get("depart")) for v in site_demand(site, 1.7, 3).vehicles]
    assert departs == sorted(departs)  # SUMO reads a route file in departure order
    trips = site_trips(site, 1.7, 3)  # the plants' form of the same draw
    assert np.array_equal(trips.depart_s, np.asarray(departs) - site.demand_window_s[0])
    assert trips.n_exogenous == sum(1 for v in site_demand(site, 1.7, 3).vehicles if v.get("type") == "exo")
    with pytest.raises(ValueError, match="demand scale must be a finite number > 0"):
        site_demand(site, 0.0, 1)


def test_edies_accumulation_matches_entries_minus_exits(site) -> None:
    run = run_loading(site, 1.0, 1, cycle_s=96.0)
    n, from_visits = np.asarray(run.accumulation_veh), np.asarray(run.accumulation_from_visits_veh)
    assert n.max() > 5
    # the two SUMO outputs time a passage apart: measured on this grid, Edie's (edgeData) runs about
    # 4 % above the visits' count; more than 6 % would be a counting error
    assert np.abs(from_visits - n).max() < 0.06 * n.max() + 0.5, np.abs(from_visits - n).max()
    assert 0.0 <= (n - from_visits).sum() / n.sum() < 0.06
    assert sum(run.inflow_veh_h) == pytest.approx(sum(run.outflow_veh_h))  # every visit ended
    assert run.arrived == run.vehicles and run.teleports == 0
    assert 0.05 < run.trip_length_km < 2.0
    assert max(run.production_veh_km_h) > 0 and run.tts_h > 0
    gate_entries = np.asarray(run.gate_inflow_veh_h).sum() * run.cycle_s / 3600.0
    assert gate_entries == pytest.approx(sum(g.vehicles for g in site.gates), rel=0.2)


def test_network_mfd_writes_its_points_and_resumes(site, tmp_path: Path, capsys) -> None:
    argv = [
        "network",
        "mfd",
        str(site.directory),
        "--scales",
        "0.5",
        "1",
        "--seeds",
        "1",
        "--out",
        str(tmp_path / "mfd"),
    ]
    assert main(argv) == 0
    first = json.loads((tmp_path / "mfd" / "mfd.json").read_text())
    assert "2 to run" in capsys.readouterr().err
    assert main(argv) == 0
    assert "2 cached, 0 to run" in capsys.readouterr().err
    again = json.loads((tmp_path / "mfd" / "mfd.json").read_text())
    assert again["summary"] == first["summary"] and again["site"]["fingerprint"] == site.fingerprint()
    assert [r["scale"] for r in first["runs"]] == [0.5, 1.0]
    assert 0 < first["summary"]["critical_accumulation_veh"] <= first["summary"]["peak_accumulation_veh"]
    assert (tmp_path / "mfd" / "mfd.png").stat().st_size > 10_000
    assert main([*argv[:4], "1", "1", *argv[6:]]) == 2
    assert "--scales names a scale more than once" in capsys.readouterr().err


@pytest.mark.slow
def test_ingolstadt21s_central_region_congests_at_twice_its_demand(tmp_path: Path, capsys) -> None:
    out = tmp_path / "site"
    box = ["--bbox", "212300", "451600", "213500", "452800"]
    assert main(["network", "import", "resco:ingolstadt21", *box, "--out", str(out)]) == 0
    # two seeds: on the metered network seed 1 alone keeps 91 % of the peak production past critical
    mfd = ["network", "mfd", str(out), "--scales", "1", "2", "--seeds", "1", "2", "--out", str(tmp_path / "mfd")]
    assert main(mfd) == 0
    summary = json.loads((tmp_path / "mfd" / "mfd.json").read_text())["summary"]
    assert summary["congested_branch"], summary
    assert summary["critical_accumulation_veh"] < 0.8 * summary["peak_accumulation_veh"]


def test_a_scenario_on_an_imported_site(site, tmp_path: Path) -> None:
    import shutil

    from perimeter_dual.core.demand import sample_trips
    from perimeter_dual.core.scenario import Scenario

    scenario = Scenario(name="imported", site=site)
    assert scenario.demand_scale == 1.0 and scenario.total_trips == site.demand_vehicles  # its own trips
    assert Scenario.from_dict(scenario.to_dict()) == scenario
    trips = sample_trips(scenario.replace(demand_scale=1.5), 2)
    assert np.array_equal(trips.depart_s, site_trips(site, 1.5, 2).depart_s)  # one demand definition
    moved = load_site(shutil.copytree(site.directory, tmp_path / "moved"))
    assert Scenario(name="imported", site=moved).fingerprint() == scenario.fingerprint()  # not where it lies
    with pytest.raises(ValueError, match=r"Scenario\.peakedness shapes the grid site's generated demand"):
        Scenario(site=site, peakedness=3.0)
    with pytest.raises(ValueError, match="are fields of the grid site"):
        scenario.replace(grid_blocks=3)
    with pytest.raises(ValueError, match="episode_cap_s must be >= the site's demand window"):
        scenario.replace(episode_cap_s=60.0)
    edited = dict(scenario.to_dict(), site={**scenario.to_dict()["site"], "fingerprint": "0" * 16})
    with pytest.raises(ValueError, match="is not the one this scenario was made on"):
        Scenario.from_dict(edited)
