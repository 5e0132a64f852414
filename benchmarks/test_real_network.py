"""Real networks (issue 34): RESCO's ingolstadt21 and cologne8, imported and their regions' MFDs
measured from SUMO loading runs, with what each costs.

``--profile quick`` (default): each network's central region, loading runs at scales 1 and 2
(cologne8 also 3) on seed 1 (about 4 minutes on 2 cores). ``--profile full``: scales 0.5 to 2.5
(cologne8 to 3) on seeds 1-3. Asserts that ingolstadt21's central region congests at twice its
demand (its loading branch's production past the critical accumulation falls below 80 % of its
peak) and that both imports find their gates; writes ``real_network.json``.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.micro, pytest.mark.slow]

NETWORKS = {
    "ingolstadt21": {
        "bbox": (212300.0, 451600.0, 213500.0, 452800.0),
        "quick": [1.0, 2.0],
        "full": [0.5, 1.0, 1.5, 2.0, 2.5],
    },
    "cologne8": {
        "bbox": (13700.0, 17000.0, 14550.0, 17700.0),
        "quick": [1.0, 2.0, 3.0],
        "full": [1.0, 1.5, 2.0, 2.5, 3.0],
    },
}


def _measure(name: str, profile: str, folder: Path) -> dict:
    from calibration.site_mfd import measure_site_mfd
    from micro.site_demand import read_sumocfg
    from micro.site_import import ImportRequest, import_site, resco_file
    from micro.site_region import RegionSpec
    from perimeter_dual.core.imported_site import load_site

    spec = NETWORKS[name]
    cfg = read_sumocfg(resco_file(name, ".sumocfg"))
    start = time.perf_counter()
    request = ImportRequest(
        network=cfg.net, routes=cfg.routes, region=RegionSpec(bbox=spec["bbox"]), out=folder / name,
        begin_s=cfg.begin_s, end_s=cfg.end_s,
    )  # fmt: skip
    site = load_site(import_site(request))
    import_s = time.perf_counter() - start
    seeds = [1] if profile == "quick" else [1, 2, 3]
    mfd = measure_site_mfd(site, spec[profile], seeds, cache=folder / f"{name}-runs")
    return {
        "region_edges": len(site.region_edges),
        "region_lane_km": site.region_lane_km,
        "gates": len(site.gates),
        "metered_gates": site.n_feeders,
        "import_wall_s": import_s,
        "mfd": mfd.summary,
        "runs": [
            {k: getattr(r, k) for k in ("scale", "seed", "vehicles", "arrived", "teleports", "tts_h", "wall_s")}
            | {"peak_accumulation_veh": max(r.accumulation_veh)}
            for r in mfd.runs
        ],
    }


def test_real_networks_import_and_their_mfds(profile: str, write_result, tmp_path: Path) -> None:
    results = {name: _measure(name, profile, tmp_path) for name in NETWORKS}
    write_result("real_network", {"networks": results})
    for name, r in results.items():
        assert r["gates"] > 0 and 0 < r["metered_gates"] <= r["gates"], name
        assert r["mfd"]["critical_accumulation_veh"] <= r["mfd"]["peak_accumulation_veh"], name
    ingolstadt = results["ingolstadt21"]["mfd"]
    assert ingolstadt["congested_branch"], ingolstadt
