"""Loading runs on an imported site: its demand scaled, one bare SUMO run, the region measured.

The demand at a scale is the site's seeded draw (:func:`perimeter_dual.core.site_demand.site_demand`:
thinning or duplication, each (site, scale, seed) its own draw); SUMO's own seed comes from the
same triple.

The region is measured by **Edie's definitions** over its edges and the internal lanes of the
junctions whose movements lead into it, every ``cycle_s``: from SUMO's edgeData, the
vehicle-seconds ``sampledSeconds`` (total time spent) and ``speed * sampledSeconds`` (total
distance) of each interval give the accumulation [veh] and the production [veh-km/h]. Region
entries (through each gate, or by departing inside) and exits (leaving it, or arriving) come
from each vehicle's edge exit times (vehroute output), and the TTS from tripinfo (with unfinished
trips). Nothing here runs libsumo, so loading runs go side by side in threads.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from micro.site_meters import MeteredNetwork, build_metered_network
from micro.sumo_tools import sumo_binary, sumo_version
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.site_demand import SiteDemand, draw_seed, site_demand, site_vehicle_ids
from perimeter_dual.core.site_trips import DEPARTS_INSIDE, NEVER_ENTERS, OPEN_GATE, SiteTripTable

__all__ = [
    "LOADING_VERSION",
    "LoadingRun",
    "measure_trip_table",
    "run_loading",
    "write_routes",
    "write_scaled_demand",
]

#: Bumped with any change to the scaling, the SUMO options or the measurement: cached runs are keyed by it.
#: 3: the runs drive the metered network (every meter green all the time: the plant's network without
#: control), not the network as imported.
LOADING_VERSION = 3


def write_routes(demand: SiteDemand, path: Path, *, split_edges: dict[str, str] | None = None) -> int:
    """Write a demand draw as one route file; returns its vehicles.

    ``split_edges``: {edge: the piece added after it} of a network whose edges were split (the
    meters'); every explicit route then drives the added piece after the edge.
    """
    root = ET.Element("routes")
    root.extend(demand.shared + demand.vehicles)
    for route in root.iter("route") if split_edges else ():
        edges = route.get("edges", "").split()
        route.set("edges", " ".join(e for edge in edges for e in (edge, split_edges.get(edge)) if e))
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)
    return len(demand.vehicles)


def write_scaled_demand(
    site: ImportedSite, scale: float, seed: int, path: Path, *, split_edges: dict[str, str] | None = None
) -> int:
    """Write the site's demand at ``scale`` for replication ``seed`` (see :func:`write_routes`)."""
    return write_routes(site_demand(site, scale, seed), path, split_edges=split_edges)


@dataclass(frozen=True)
class LoadingRun:
    """One loading run's measurements; series are per cycle, ``time_s`` their ends [s].

    ``accumulation_veh`` and ``production_veh_km_h``: Edie's over the region. ``inflow_veh_h``:
    vehicles entering the region (through a gate or departing inside); ``outflow_veh_h``:
    leaving it (onto an outside edge or arriving). ``gate_inflow_veh_h``: per metered gate, in
    site order; ``gate_vehicles``: mean vehicles on each metered gate's edge (its queue and
    moving traffic). ``trip_length_km``: mean distance a vehicle drove inside the region per visit.
    ``accumulation_from_visits_veh``: the accumulation again, from each visit's entry and exit
    times (independent of edgeData: a cross-check of Edie's).
    """

    scale: float
    seed: int
    cycle_s: float
    time_s: list[float]
    accumulation_veh: list[float]
    production_veh_km_h: list[float]
    inflow_veh_h: list[float]
    outflow_veh_h: list[float]
    gate_inflow_veh_h: list[list[float]]
    gate_vehicles: list[list[float]]
    accumulation_from_visits_veh: list[float]
    trip_length_km: float
    tts_h: float
    vehicles: int
    arrived: int
    teleports: int
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def region_internal_edges(net: Any, region: set[str]) -> set[str]:
    """Internal edges (junction lanes) whose movement leads into a region edge: a vehicle on one is
    counted in the region, where it is."""
    out: set[str] = set()
    for edge in net.getEdges():
        if edge.getFunction() != "internal":
            continue
        nxt, seen = edge, 0
        while nxt.getFunction() == "internal" and seen < 5:
            targets = list(nxt.getOutgoing())
            if not targets:
                break
            nxt, seen = targets[0], seen + 1
        if nxt.getID() in region:
            out.add(edge.getID())
    return out


def _open_meters(network: MeteredNetwork, cycle_s: float) -> str:
    """Every meter's programme green on all its links (the plant without control)."""
    logics = [
        f'  <tlLogic id="{meter}" type="static" programID="pd_open" offset="0">'
        f'<phase duration="{cycle_s:g}" state="{"G" * len(links)}"/></tlLogic>'
        for meter, links in zip(network.meters, network.car_lanes)
    ]
    return "<additional>\n" + "\n".join(logics) + "\n</additional>\n"


def _write_inputs(site: ImportedSite, folder: Path, demand: SiteDemand, cycle_s: float) -> MeteredNetwork:
    """The metered network (built once, cached), its open meters, the region's edgeData and the
    demand draw with every route through the meters' pieces."""
    network = build_metered_network(site)
    begin = site.demand_window_s[0]
    (folder / "edgedata.add.xml").write_text(
        f'<additional><edgeData id="region" period="{cycle_s:g}" begin="{begin:g}" file="edgedata.xml" '
        'withInternal="true" excludeEmpty="true"/></additional>\n'
    )
    (folder / "meters.add.xml").write_text(_open_meters(network, cycle_s))
    split = {g.edge: released for g, released in zip(site.metered_gates, network.released_edges)}
    write_routes(demand, folder / "demand.rou.xml", split_edges=split)
    return network


def _sumo_args(
    site: ImportedSite, network: MeteredNetwork, scale: float, seed: int, cycle_s: float, end_s: float
) -> list[str]:
    begin = site.demand_window_s[0]
    return [
        str(sumo_binary("sumo")), "-n", str(network.net), "-r", "demand.rou.xml",
        "-a", "edgedata.add.xml,meters.add.xml",
        "-b", f"{begin:g}", "-e", f"{end_s:g}", "--seed", str(draw_seed(site, scale, seed, "sumo") % (2**31 - 1)),
        "--vehroute-output", "vehroutes.xml", "--vehroute-output.exit-times", "true",
        "--vehroute-output.last-route", "true", "--vehroute-output.write-unfinished", "true",
        "--tripinfo-output", "tripinfo.xml", "--tripinfo-output.write-unfinished", "true",
        "--statistic-output", "statistics.xml", "--time-to-teleport", "300", "--ignore-route-errors", "true",
        "--xml-validation", "never", "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
        *site.sumo_args,
    ]  # fmt: skip


def run_loading(
    site: ImportedSite, scale: float, seed: int, *, cycle_s: float = 96.0, extra_s: float = 3 * 3600.0
) -> LoadingRun:
    """One loading run: the demand at ``scale``, simulated from the window's start until every
    vehicle has left or ``extra_s`` past the window's end; RuntimeError with SUMO's message."""
    with _simulated(site, scale, seed, cycle_s, extra_s) as run:
        gates = [g.edge for g in site.metered_gates]
        edie = _edie(run.folder / "edgedata.xml", [set(run.network.counted_edges)], gates, cycle_s)
        region = set(site.region_edges)
        flows = _region_flows(run.folder / "vehroutes.xml", region, list(run.network.released_edges), run, edie)
        return _loading_run(run, edie, 0, flows, site)


@dataclass
class _Simulated:
    """A finished loading run's folder and what made it."""

    folder: Path
    network: MeteredNetwork
    net: Any
    vehicles: int
    begin_s: float
    scale: float
    seed: int
    cycle_s: float
    start: float
    tts_h: float  # the whole network's, from tripinfo (read once per run)
    arrived: int
    teleports: int


@contextmanager
def _simulated(site: ImportedSite, scale: float, seed: int, cycle_s: float, extra_s: float) -> Iterator[_Simulated]:
    """Run SUMO on the scaled demand in a temporary folder and hand its outputs over."""
    import sumolib

    if not cycle_s > 0:
        raise ValueError(f"cycle_s must be > 0 s; got {cycle_s!r}")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="perimeter-dual-loading-") as tmp:
        folder = Path(tmp)
        demand = site_demand(site, scale, seed)
        network = _write_inputs(site, folder, demand, cycle_s)
        net = sumolib.net.readNet(str(network.net))
        args = _sumo_args(site, network, scale, seed, cycle_s, site.demand_window_s[1] + extra_s)
        proc = subprocess.run(args, cwd=folder, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(
                f"SUMO failed in the loading run (scale {scale:g}, seed {seed}): {proc.stderr.strip()[-400:]}"
            )
        tts_h, arrived = _tts(folder / "tripinfo.xml")
        teleports = _teleports(folder / "statistics.xml")
        vehicles, begin = len(demand.vehicles), site.demand_window_s[0]
        yield _Simulated(folder, network, net, vehicles, begin, scale, seed, cycle_s, start, tts_h, arrived, teleports)


def _loading_run(
    run: _Simulated, edie: dict[str, list], r: int, flows: dict[str, Any], site: ImportedSite
) -> LoadingRun:
    """Region ``r``'s :class:`LoadingRun` from the run's measurements."""
    accumulation = edie["accumulation"][r]
    n = _last_busy_interval(accumulation, edie["starts"], site.demand_window_s[1]) + 1
    return LoadingRun(
        scale=float(run.scale),
        seed=run.seed,
        cycle_s=run.cycle_s,
        time_s=[t + run.cycle_s for t in edie["starts"][:n]],
        accumulation_veh=accumulation[:n],
        production_veh_km_h=edie["production"][r][:n],
        inflow_veh_h=flows["inflow"][:n],
        outflow_veh_h=flows["outflow"][:n],
        gate_inflow_veh_h=flows["gates"][:n],
        gate_vehicles=edie["gates"][:n],
        accumulation_from_visits_veh=flows["accumulation"][:n],
        trip_length_km=flows["trip_length_km"],
        tts_h=run.tts_h,
        vehicles=run.vehicles,
        arrived=run.arrived,
        teleports=run.teleports,
        wall_s=time.perf_counter() - run.start,
    )


def measure_trip_table(site: ImportedSite, seed: int, *, extra_s: float = 3 * 3600.0) -> SiteTripTable:
    """The site's trip table (:class:`perimeter_dual.core.site_trips.SiteTripTable`) from one bare
    SUMO run of its own demand (scale 1: every vehicle once, under its own id), replication ``seed``."""
    with tempfile.TemporaryDirectory(prefix="perimeter-dual-trips-") as tmp:
        folder = Path(tmp)
        draw = site_demand(site, 1.0, seed)
        network = _write_inputs(site, folder, draw, 3600.0)
        args = _sumo_args(site, network, 1.0, seed, 3600.0, site.demand_window_s[1] + extra_s)
        proc = subprocess.run(args, cwd=folder, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"SUMO failed in the trip-table run (seed {seed}): {proc.stderr.strip()[-400:]}")
        scheduled = {
            elem.get("id", ""): site.demand_window_s[0] + float(t) for elem, t in zip(draw.vehicles, draw.depart_s)
        }
        rows = _trip_rows(folder / "vehroutes.xml", site, network, scheduled)
    ids = site_vehicle_ids(site)
    entry = np.full(len(ids), NEVER_ENTERS, dtype=np.int64)
    approach, after = np.zeros(len(ids)), np.zeros(len(ids))
    for k, vid in enumerate(ids):
        if vid in rows:
            entry[k], approach[k], after[k] = rows[vid]
    return SiteTripTable(vehicle_ids=ids, entry=entry, approach_s=approach, after_s=after, seed=seed)


def _trip_rows(
    path: Path, site: ImportedSite, network: MeteredNetwork, scheduled: dict[str, float]
) -> dict[str, tuple[int, float, float]]:
    """Per vehicle of a vehroute output: (entry code, approach [s], after [s]) of its first region visit."""
    region = set(site.region_edges)
    gates = {edge: k for k, edge in enumerate(network.released_edges)}
    rows: dict[str, tuple[int, float, float]] = {}
    for _, elem in ET.iterparse(path):
        if elem.tag != "vehicle":
            continue
        route, vid = elem.find("route"), elem.get("id", "")
        if route is None or route.get("exitTimes") is None or vid not in scheduled:
            elem.clear()
            continue
        exits = [float(t) for t in route.get("exitTimes", "").split()]
        edges = route.get("edges", "").split()[: len(exits)]
        depart = float(elem.get("depart", "nan"))
        elem.clear()
        if not exits:
            continue
        start = scheduled[vid]
        first = next((i for i, e in enumerate(edges) if e in region), None)
        if first is None:
            rows[vid] = (NEVER_ENTERS, max(exits[-1] - start, 0.0), 0.0)
            continue
        last = first
        while last + 1 < len(edges) and edges[last + 1] in region:
            last += 1
        entered = depart if first == 0 else exits[first - 1]
        code = DEPARTS_INSIDE if first == 0 else gates.get(edges[first - 1], OPEN_GATE)
        rows[vid] = (code, max(entered - start, 0.0), max(exits[-1] - exits[last], 0.0))
    return rows


def _last_busy_interval(accumulation: list[float], starts: list[float], window_end_s: float) -> int:
    """The last interval before the window's end or with vehicles in the region (the run's tail of
    empty intervals is dropped)."""
    busy = [k for k, (n, t) in enumerate(zip(accumulation, starts)) if n > 0 or t < window_end_s]
    return busy[-1] if busy else len(accumulation) - 1


def _edie(path: Path, counted: list[set[str]], gates: list[str], cycle_s: float) -> dict[str, list]:
    """Per interval: Edie's accumulation and production over each set of ``counted`` edges (one
    list per set), and the vehicles on each gate."""
    starts: list[float] = []
    accumulation: list[list[float]] = [[] for _ in counted]
    production: list[list[float]] = [[] for _ in counted]
    on_gates: list[list[float]] = []
    index = {g: k for k, g in enumerate(gates)}
    for _, elem in ET.iterparse(path):
        if elem.tag != "interval":
            continue
        time_spent, distance = [0.0] * len(counted), [0.0] * len(counted)
        gate_s = [0.0] * len(gates)
        for edge in elem.iter("edge"):
            eid, sampled = edge.get("id", ""), float(edge.get("sampledSeconds", "0"))
            for r, edges in enumerate(counted):
                if eid in edges:
                    time_spent[r] += sampled
                    distance[r] += sampled * float(edge.get("speed", "0"))
            if eid in index:
                gate_s[index[eid]] = sampled / cycle_s
        period = float(elem.get("end", "0")) - float(elem.get("begin", "0"))
        starts.append(float(elem.get("begin", "0")))
        for r in range(len(counted)):
            accumulation[r].append(time_spent[r] / period)
            production[r].append(distance[r] / period * 3.6)  # veh-m/s -> veh-km/h
        on_gates.append(gate_s)
        elem.clear()
    return {"starts": starts, "accumulation": accumulation, "production": production, "gates": on_gates}


def _region_flows(
    path: Path, region: set[str], entries: list[str], run: _Simulated, edie: dict[str, list]
) -> dict[str, Any]:
    """Entries and exits of ``region`` per interval [veh/h] (per edge of ``entries``: a metered
    gate enters by its meter's piece) and the mean distance per visit [km]."""
    starts, cycle_s, net = edie["starts"], run.cycle_s, run.net
    gates = {edge: k for k, edge in enumerate(entries)}
    begin = starts[0] if starts else run.begin_s
    n = max(len(starts), 1)
    inflow, outflow, present_s = np.zeros(n), np.zeros(n), np.zeros(n)
    gate_in = np.zeros((n, len(gates)))
    length = {eid: net.getEdge(eid).getLength() for eid in region}
    visits, driven_m = 0, 0.0

    def slot(t: float) -> int:
        return min(max(int((t - begin) // cycle_s), 0), n - 1)

    for _, elem in ET.iterparse(path):
        if elem.tag != "vehicle":
            continue
        route = elem.find("route")
        if route is None or route.get("exitTimes") is None:
            elem.clear()
            continue
        edges, exits = route.get("edges", "").split(), [float(t) for t in route.get("exitTimes", "").split()]
        depart = float(elem.get("depart", "nan"))
        elem.clear()
        for i, (edge, t_exit) in enumerate(zip(edges, exits)):
            inside, before = edge in region, i > 0 and edges[i - 1] in region
            if inside and not before:
                t_in = depart if i == 0 else exits[i - 1]
                inflow[slot(t_in)] += 1
                visit_start = t_in
                visits += 1
                if i > 0 and edges[i - 1] in gates:
                    gate_in[slot(t_in), gates[edges[i - 1]]] += 1
            if inside:
                driven_m += length[edge]
                if i == len(edges) - 1 or edges[i + 1] not in region:
                    outflow[slot(t_exit)] += 1
                    _add_presence(present_s, visit_start, t_exit, begin, cycle_s)
    per_h = 3600.0 / cycle_s
    return {
        "inflow": list(inflow * per_h),
        "outflow": list(outflow * per_h),
        "gates": (gate_in * per_h).tolist(),
        "trip_length_km": driven_m / visits / 1000.0 if visits else float("nan"),
        "accumulation": list(present_s / cycle_s),
    }


def _add_presence(present_s: np.ndarray, t_in: float, t_out: float, begin: float, cycle_s: float) -> None:
    """Add one visit's time in the region [s] to the intervals it overlaps."""
    first = max(int((t_in - begin) // cycle_s), 0)
    last = min(int((t_out - begin) // cycle_s), len(present_s) - 1)
    for k in range(first, last + 1):
        lo, hi = begin + k * cycle_s, begin + (k + 1) * cycle_s
        present_s[k] += max(0.0, min(hi, t_out) - max(lo, t_in))


def _tts(path: Path) -> tuple[float, int]:
    """TTS [h] (time in the network plus waiting to enter, unfinished trips included) and arrivals."""
    total, arrived = 0.0, 0
    for _, elem in ET.iterparse(path):
        if elem.tag == "tripinfo":
            total += float(elem.get("duration", "0")) + float(elem.get("departDelay", "0"))
            arrived += elem.get("arrival", "-1") not in ("-1", "-1.00")
            elem.clear()
    return total / 3600.0, arrived


def _teleports(path: Path) -> int:
    elem = ET.parse(path).getroot().find("teleports")
    return int(float(elem.get("total", "0"))) if elem is not None else 0


def run_key(site: ImportedSite, scale: float, seed: int, cycle_s: float) -> str:
    """What a cached loading run is keyed by (hex, 16 chars)."""
    payload = {
        "site": site.fingerprint(),
        "scale": float(scale),
        "seed": seed,
        "cycle_s": float(cycle_s),
        "loading_version": LOADING_VERSION,
        "sumo": sumo_version(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
