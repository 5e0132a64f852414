"""The study grid as two regions (issue 35), end to end: the default grid imported as a site
(its own signal programmes and driver options, ``network import`` as for any network), split into
its centre (the inner 3 x 3 blocks) and its periphery, every region's MFD from SUMO loading runs
(scales 0.5, 1 and 1.5, seeds 101 and 102, every meter green: at 1.5 both regions gridlock), the
multi-region macro model calibrated from them, and the multi-region controllers against the
single-region PI on the outer perimeter on its macro plant at 1.5x, seeds 1-10. Writes
``benchmarks/results/regions_grid/`` (the tables docs/results/regions/study-grid holds). About
45 minutes here, most of it the two loading runs at 1.5x (34 min each, beside other work)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytestmark = [pytest.mark.micro, pytest.mark.slow]


def test_the_study_grid_as_centre_and_periphery(tmp_path: Path, write_result) -> None:
    from test_known_answer_grid import _imported_grid

    from calibration.regions_calibrate import calibrate_regions
    from calibration.regions_mfd import measure_regions_mfd, write_regions_mfd
    from micro.site_partition import REST, partition_site
    from micro.site_region import RegionSpec
    from perimeter_dual.core.scenario import Scenario
    from perimeter_dual.core.store import atomic_write_json
    from perimeter_dual.experiments.regions_compare import run_regions_comparison

    _, site = _imported_grid(tmp_path, 1)
    side = Scenario().site.link_length_m
    centre = RegionSpec(bbox=(side - 50.0, side - 50.0, 4 * side + 50.0, 4 * side + 50.0))
    partition = partition_site(site, [("centre", centre), ("periphery", REST)])
    out = Path(__file__).parent / "results" / "regions_grid"
    mfd = measure_regions_mfd(site, partition, [0.5, 1.0, 1.5], [101, 102], cache=tmp_path / "runs")
    write_regions_mfd(mfd, out / "mfd")
    calibration = calibrate_regions(mfd)
    atomic_write_json(out / "mfd" / "regions_calibration.json", calibration.to_dict())
    doc = run_regions_comparison(
        calibration, out / "compare", demand_scale=1.5, title="study grid, centre and periphery"
    )
    # every controller but pi-regions (which holds the periphery past its cap at 1.5x) completes
    assert all(
        v == "completed" for name, run in doc["runs"].items() if name != "pi-regions" for v in run["status"].values()
    )
    write_result("regions_grid", {"summaries": [s for s in mfd.summaries], "paired": doc["paired"]})
    # the centre holds the inner 3 x 3 blocks: less lane storage than the periphery
    c, p = partition.regions
    assert c.storage_veh < p.storage_veh
    print(json.dumps(doc["paired"], indent=1))
