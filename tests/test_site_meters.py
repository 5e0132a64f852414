"""Meters on an imported network (issue 34): netconvert splits each metered gate and puts a
signal across it; driven cycle by cycle as the study grid's meters are, a meter releases what it
is commanded, within 5 %, while its queue holds vehicles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from micro.meters import meter_phases, release_counts
from micro.site_import import ImportRequest, import_site, resco_file
from micro.site_loading import write_scaled_demand
from micro.site_meters import METER_SUFFIX, build_metered_network, meter_link_states
from micro.site_region import RegionSpec
from micro.sumo_tools import sumo_binary
from perimeter_dual.core.imported_site import ImportedSite, load_site

pytestmark = pytest.mark.micro
CYCLE_S = 96.0


def _drive(site: ImportedSite, folder: Path, rate_veh_h: float, scale: float, cycles: int) -> dict[str, np.ndarray]:
    """Run the site's demand at ``scale`` on its metered network, every meter at ``rate_veh_h``:
    per cycle and meter, the vehicles commanded, released and queued upstream at the cycle's end."""
    import libsumo

    metered = build_metered_network(site, cache_dir=folder / "cache")
    split = {g.edge: f"{g.edge}{METER_SUFFIX}" for g in site.metered_gates}
    write_scaled_demand(site, scale, 1, folder / "demand.rou.xml", split_edges=split)
    loops = [
        f'<inductionLoop id="rel{k}_{lane}" lane="{edge}_{lane}" pos="0.5" period="{CYCLE_S:g}" file="NUL"/>'
        for k, (edge, lanes) in enumerate(zip(metered.released_edges, metered.car_lanes))
        for lane in range(len(lanes))
        if lanes[lane] >= 0
    ]
    (folder / "loops.add.xml").write_text("<additional>" + "".join(loops) + "</additional>\n")
    begin = site.demand_window_s[0]
    libsumo.start([str(sumo_binary("sumo")), "-n", str(metered.net), "-r", str(folder / "demand.rou.xml"),
                   "-a", str(folder / "loops.add.xml"), "-b", f"{begin:g}", "--no-step-log", "true",
                   "--no-warnings", "true", "--xml-validation", "never", "--time-to-teleport", "300"])  # fmt: skip
    n = site.n_feeders
    commanded, released, queued = np.zeros((cycles, n)), np.zeros((cycles, n)), np.zeros((cycles, n))
    remainder = np.zeros(n)
    try:
        for c in range(cycles):
            counts, remainder = release_counts(np.full(n, rate_veh_h), CYCLE_S, remainder)
            for k, (meter, gate) in enumerate(zip(metered.meters, site.metered_gates)):
                phases = meter_phases(int(counts[k]), CYCLE_S, gate.lanes, 1.0, c % gate.lanes)
                logic = libsumo.trafficlight.Logic(
                    "ctl",
                    0,
                    0,
                    [libsumo.trafficlight.Phase(d, meter_link_states(st, metered.car_lanes[k])) for d, st in phases],
                )
                libsumo.trafficlight.setProgramLogic(meter, logic)
            libsumo.simulationStep(begin + (c + 1) * CYCLE_S)
            commanded[c] = counts
            for k, gate in enumerate(site.metered_gates):
                ids = [i for i in libsumo.inductionloop.getIDList() if i.startswith(f"rel{k}_")]
                released[c, k] = sum(libsumo.inductionloop.getLastIntervalVehicleNumber(i) for i in ids)
                queued[c, k] = libsumo.edge.getLastStepHaltingNumber(gate.edge)
    finally:
        libsumo.close()
    return {"commanded": commanded, "released": released, "queued": queued}


def _realised_share(run: dict[str, np.ndarray], min_cycles: int) -> dict[int, float]:
    """Released over commanded per meter, over the cycles whose queue held more than the cycle's
    release at its start and at its end (so that the meter, not the demand, limited the flow)."""
    c, r, q = run["commanded"], run["released"], run["queued"]
    held = (q[1:] > c[1:]) & (q[:-1] > c[1:])
    shares = {}
    for k in range(c.shape[1]):
        rows = np.flatnonzero(held[:, k]) + 1
        if len(rows) >= min_cycles and c[rows, k].sum() > 0:
            shares[k] = float(r[rows, k].sum() / c[rows, k].sum())
    return shares


def test_a_meter_is_a_signal_across_its_gate(tmp_path: Path) -> None:
    from tests.test_site_import import SMALL, _grid_files

    net, routes, box = _grid_files(SMALL, tmp_path)
    site = load_site(
        import_site(ImportRequest(network=net, routes=(routes,), region=RegionSpec(bbox=box), out=tmp_path / "s"))
    )
    metered = build_metered_network(site, cache_dir=tmp_path / "cache")
    assert len(metered.meters) == site.n_feeders
    assert all(
        len(lanes) == gate.lanes and min(lanes) == 0 for lanes, gate in zip(metered.car_lanes, site.metered_gates)
    )
    assert build_metered_network(site, cache_dir=tmp_path / "cache") == metered  # from the cache
    assert meter_link_states("Gr", (-1, 0, 1)) == "GGr"


@pytest.mark.slow
def test_a_meter_realises_its_commanded_rate_on_cologne8(tmp_path: Path) -> None:
    out = tmp_path / "site"
    request = ImportRequest(
        network=resco_file("cologne8", ".net.xml"),
        routes=(resco_file("cologne8", ".rou.xml"),),
        region=RegionSpec(bbox=(13700.0, 17000.0, 14550.0, 17700.0)),
        out=out,
        begin_s=25200.0,
        end_s=28800.0,
    )
    site = load_site(import_site(request))
    run = _drive(site, tmp_path, rate_veh_h=120.0, scale=2.0, cycles=36)
    shares = _realised_share(run, min_cycles=5)
    assert len(shares) >= 2, (shares, run["queued"].max(axis=0))
    for k, share in shares.items():
        assert share == pytest.approx(1.0, abs=0.05), (site.metered_gates[k].edge, share)
