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

from micro.site_import import ImportRequest, import_site
from micro.site_loading import run_loading, scaled_demand
from micro.site_region import RegionSpec
from perimeter_dual.cli import main
from perimeter_dual.core.imported_site import load_site
from tests.test_site_import import SMALL, _grid_files

pytestmark = pytest.mark.micro


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("loading")
    net, routes, box = _grid_files(SMALL, folder)
    return load_site(
        import_site(ImportRequest(network=net, routes=(routes,), region=RegionSpec(bbox=box), out=folder / "site"))
    )


def _ids(vehicles) -> list[str]:
    return [v.get("id") for v in vehicles]


def test_the_demand_scale_is_a_seeded_draw(site) -> None:
    _, original = scaled_demand(site, 1.0, 1)
    assert _ids(scaled_demand(site, 1.0, 7)[1]) == _ids(original)  # scale 1: the trips as they are
    doubled = scaled_demand(site, 2.0, 1)[1]
    assert len(doubled) == 2 * len(original) and len(set(_ids(doubled))) == len(doubled)
    half_1, half_1_again, half_2 = (_ids(scaled_demand(site, 0.5, s)[1]) for s in (1, 1, 2))
    assert half_1 == half_1_again and half_1 != half_2
    expected, sigma = 0.5 * len(original), 0.5 * np.sqrt(len(original))
    assert abs(len(half_1) - expected) < 4 * sigma
    departs = [float(v.get("depart")) for v in scaled_demand(site, 1.7, 3)[1]]
    assert departs == sorted(departs)  # SUMO reads a route file in departure order
    with pytest.raises(ValueError, match="demand scale must be a finite number > 0"):
        scaled_demand(site, 0.0, 1)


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
    assert main(["network", "mfd", str(out), "--scales", "1", "2", "--seeds", "1", "--out", str(tmp_path / "mfd")]) == 0
    summary = json.loads((tmp_path / "mfd" / "mfd.json").read_text())["summary"]
    assert summary["congested_branch"], summary
    assert summary["critical_accumulation_veh"] < 0.8 * summary["peak_accumulation_veh"]
