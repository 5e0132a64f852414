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


def _plant_run(scenario, folder: Path) -> tuple[float, float, object]:
    """One no-control episode of the site's plant: wall and CPU seconds (SUMO runs in-process)."""
    from micro.episode import MicroOptions
    from micro.site_plant import SiteMicroPlant

    plant = SiteMicroPlant(scenario, options=MicroOptions(keep_files=True, cache_dir=folder / "cache"))
    wall, cpu = time.perf_counter(), time.process_time()
    obs = plant.reset(1)
    while not obs.over:
        obs = plant.step(None)
    plant.close()
    return time.perf_counter() - wall, time.process_time() - cpu, plant


def _bare_run(plant, site) -> tuple[float, float]:
    """The bare ``sumo`` binary on the plant's files, its meters held green by an additional
    programme: wall and CPU seconds (the child's)."""
    import resource
    import subprocess

    from micro.sumo_tools import sumo_binary

    args = plant.sumo_args
    npc = Path(args[args.index("-r") + 1]).parent / "npc_meters.add.xml"
    programmes = "".join(
        f'<tlLogic id="{m}" type="static" programID="npc" offset="0">'
        f'<phase duration="3600" state="{"G" * len(links)}"/></tlLogic>'
        for m, links in zip(plant.metered_network.meters, plant.metered_network.car_lanes)
    )
    npc.write_text(f"<additional>{programmes}</additional>\n")
    args[args.index("-a") + 1] += f",{npc}"
    end = site.demand_window_s[0] + plant.summary().simulated_s
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = time.perf_counter()
    proc = subprocess.run([str(sumo_binary("sumo")), *args, "-e", f"{end:g}"], capture_output=True, text=True)
    wall = time.perf_counter() - wall
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert proc.returncode == 0, proc.stderr[-500:]
    return wall, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def test_the_site_plant_costs_little_more_than_bare_sumo(profile: str, write_result, tmp_path: Path) -> None:
    """The SUMO plant on ingolstadt21's central region (no control, seed 1; demand x1, full: x2)
    against the bare ``sumo`` binary on the same files, each twice, interleaved: the CPU-time
    ratio of the fastest runs at most 1.10 (wall time is recorded too; it varies more on a
    shared machine)."""
    from micro.site_import import ImportRequest, import_site, resco_file
    from micro.site_region import RegionSpec
    from perimeter_dual.core.imported_site import load_site
    from perimeter_dual.core.scenario import Scenario

    request = ImportRequest(
        network=resco_file("ingolstadt21", ".net.xml"), routes=(resco_file("ingolstadt21", ".rou.xml"),),
        region=RegionSpec(bbox=NETWORKS["ingolstadt21"]["bbox"]), out=tmp_path / "site", begin_s=57600.0, end_s=61200.0,
    )  # fmt: skip
    site = load_site(import_site(request))
    scenario = Scenario(name="ingolstadt21", site=site, demand_scale=1.0 if profile == "quick" else 2.0)
    plant_runs, bare_runs = [], []
    for _ in range(2):
        wall, cpu, plant = _plant_run(scenario, tmp_path)
        plant_runs.append((wall, cpu))
        bare_runs.append(_bare_run(plant, site))
    numbers = {
        "plant_wall_s": [w for w, _ in plant_runs],
        "plant_cpu_s": [c for _, c in plant_runs],
        "bare_sumo_wall_s": [w for w, _ in bare_runs],
        "bare_sumo_cpu_s": [c for _, c in bare_runs],
        "cpu_ratio": min(c for _, c in plant_runs) / min(c for _, c in bare_runs),
        "wall_ratio": min(w for w, _ in plant_runs) / min(w for w, _ in bare_runs),
        "demand_scale": scenario.demand_scale,
        "tts_h": plant.summary().tts_h,
    }
    write_result("real_network_plant_cost", numbers)
    assert numbers["cpu_ratio"] <= 1.10, numbers
