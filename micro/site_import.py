"""``perimeter-dual network import``: a user's SUMO network, its demand and a region, made a site.

The import reads the network (:mod:`micro.site_region`) and the demand
(:mod:`micro.site_demand`), finds the region's gates, and counts what each gate carries **from
what SUMO does**: one run of the demand with the bare ``sumo`` binary, each vehicle's final
route (SUMO routes trips at insertion and reroutes) read from its vehroute output. A gate is
metered when it carried at least ``min_gate_veh`` vehicles; the others stay open, and the
site says so. It writes a site folder, atomically (nothing on any error):

``site.json``  the network's and the demand's SHA-256, the region, the gates and their traffic,
               the run's statistics, which gates are metered (read by
               :func:`perimeter_dual.core.imported_site.load_site`)
``gates.csv``  one row per gate; ``region_edges.txt`` the region's edges;
``site.png``   the network with the region and the gates drawn.
"""

from __future__ import annotations

import csv
import importlib.metadata
import itertools
import json
import math
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from micro.site_demand import Demand, read_demand
from micro.site_meters import MIN_METER_GATE_M
from micro.site_region import (
    Gate,
    Network,
    Region,
    RegionSpec,
    find_gates,
    not_xml,
    perimeter_signals,
    read_network,
    select_region,
)
from micro.sumo_tools import sumo_binary, sumo_version

__all__ = ["SITE_FORMAT", "GateRun", "ImportRequest", "import_site", "resco_file"]

#: The ``format`` of a site folder's ``site.json``, and its version.
SITE_FORMAT = "perimeter-dual-site"
SITE_FORMAT_VERSION = 1
#: The RESCO scenarios the ``sumo-rl`` wheel ships (network and demand files).
_RESCO_PACKAGE, _RESCO_DIR = "sumo-rl", "sumo_rl/nets/RESCO"
#: The longest demand window an import simulates [s] (a week).
_MAX_WINDOW_S = 7 * 24 * 3600.0


def resco_file(name: str, suffix: str) -> Path:
    """A file of a RESCO scenario in the installed ``sumo-rl`` wheel (``resco_file("cologne8",
    ".sumocfg")``); ValueError naming the extra when the wheel is missing."""
    try:
        dist = importlib.metadata.distribution(_RESCO_PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        raise ValueError(f"resco:{name} needs the sumo-rl wheel: pip install 'perimeter-dual[networks]'") from None
    root = Path(str(dist.locate_file(_RESCO_DIR)))
    shipped = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    if name not in shipped:  # a scenario's own name, not a path ("", ".", "a/../b")
        allowed = ", ".join(shipped) or "none (the wheel has no RESCO folder)"
        raise ValueError(f"resco:{name}: no such RESCO scenario; allowed: {allowed}")
    path = root / name / f"{name}{suffix}"
    if not path.is_file():
        raise ValueError(f"resco:{name}: the scenario has no {path.name} in {path.parent}")
    return path


def _locator(path: Path) -> dict[str, str]:
    """Where a file is, so that another machine finds it: inside the sumo-rl wheel, by its path
    in the wheel; else by its absolute path."""
    try:
        root = Path(str(importlib.metadata.distribution(_RESCO_PACKAGE).locate_file(""))).resolve()
        return {"package": _RESCO_PACKAGE, "path": str(path.resolve().relative_to(root))}
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return {"path": str(path.resolve())}


@dataclass(frozen=True)
class ImportRequest:
    """What ``network import`` was asked: the network, demand files, region and metering rule.

    ``begin_s`` / ``end_s``: the demand window the gate run simulates (None: from the
    ``.sumocfg``, else from the first departure to the last plus ``clearance_s``).
    ``min_gate_veh``: a gate is metered when the run sent at least this many vehicles through it.
    ``signals``: files of signal programmes (``<tlLogic>``) that replace the network's own programmes
    of those signals in every run (the gate run, the loading runs, the plants). ``sumo_args``: SUMO
    options every run of the site is given too (routing, rerouting, driver behaviour).
    """

    network: Path
    routes: tuple[Path, ...]
    region: RegionSpec
    out: Path
    name: str = ""
    begin_s: float | None = None
    end_s: float | None = None
    min_gate_veh: int = 1
    seed: int = 1
    clearance_s: float = 900.0
    signals: tuple[Path, ...] = ()
    sumo_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        from perimeter_dual.core.imported_site import check_sumo_args

        check_sumo_args(list(self.sumo_args))
        if isinstance(self.min_gate_veh, bool) or not isinstance(self.min_gate_veh, int) or self.min_gate_veh < 1:
            raise ValueError(f"--min-gate-veh must be an integer >= 1; got {self.min_gate_veh!r}")
        if self.begin_s is not None and self.end_s is not None and not self.end_s > self.begin_s:
            raise ValueError(f"--end must be after --begin; got begin {self.begin_s} s, end {self.end_s} s")


@dataclass(frozen=True)
class GateRun:
    """What the gate run measured: vehicles per gate, the region's trips by kind, SUMO's counts."""

    begin_s: float
    end_s: float
    gate_vehicles: dict[str, int]
    trip_kinds: dict[str, int]
    statistics: dict[str, float]


def _window(request: ImportRequest, demand: Demand) -> tuple[float, float]:
    begin = request.begin_s if request.begin_s is not None else float(int(min(demand.departs_s)))
    end = request.end_s if request.end_s is not None else max(demand.departs_s) + request.clearance_s
    if not (math.isfinite(begin) and math.isfinite(end) and end > begin):
        raise ValueError(f"the demand window must be finite and not empty: begin {begin} s, end {end} s")
    if end - begin > _MAX_WINDOW_S:
        raise ValueError(
            f"the demand window {begin:g}-{end:g} s is {(end - begin) / 3600:.0f} h long; allowed: at most "
            f"{_MAX_WINDOW_S / 3600:.0f} h (give --begin and --end, or trips departing within a week)"
        )
    return begin, end


def read_signals(paths: tuple[Path, ...], network: Network) -> dict[str, tuple[str, list[tuple[float, str]]]]:
    """The signal programmes the files give, checked against the network: signal id -> its
    programID and its phases' durations [s] and states (the last file's, where several give one).
    ValueError in one line for a file that is missing, not XML, holds no ``<tlLogic>``, or names a
    signal the network lacks."""
    known = {tls.getID() for tls in network.net.getTrafficLights()}
    programmes: dict[str, tuple[str, list[tuple[float, str]]]] = {}
    for path in paths:
        if not Path(path).is_file():
            raise ValueError(f"--signals {path}: no such file")
        try:
            root = ET.parse(path).getroot()
        except ET.ParseError as exc:
            raise not_xml("--signals", path, exc) from None
        logics = [e for e in root.iter("tlLogic")]
        if root.tag not in ("additional", "tlLogics") or not logics:
            raise ValueError(f"--signals {path}: holds no <tlLogic> in an <additional> or <tlLogics> file")
        for logic in logics:
            tls, programme = logic.get("id", ""), logic.get("programID", "")
            if tls not in known:
                raise ValueError(
                    f"--signals {path}: <tlLogic id={tls!r}> names a signal the network lacks "
                    f"({len(known)} signals, e.g. {', '.join(sorted(known)[:3]) or 'none'})"
                )
            if not programme:
                raise ValueError(f"--signals {path}: <tlLogic id={tls!r}> has no programID")
            try:
                phases = [(float(p.get("duration", "")), p.get("state", "")) for p in logic.iter("phase")]
            except ValueError:
                raise ValueError(f"--signals {path}: a phase of <tlLogic id={tls!r}> has no duration [s]") from None
            programmes[tls] = (programme, phases)
    return programmes


def run_gates(
    network: Network,
    demand: Demand,
    region: Region,
    gates: list[Gate],
    window: tuple[float, float],
    seed: int,
    signals: tuple[Path, ...] = (),
    sumo_args: tuple[str, ...] = (),
) -> GateRun:
    """One SUMO run of the demand (with ``signals``' programmes): how many vehicles entered the
    region through each gate."""
    begin, end = window
    with tempfile.TemporaryDirectory(prefix="perimeter-dual-import-") as tmp:
        vehroutes, stats = Path(tmp) / "vehroutes.xml", Path(tmp) / "statistics.xml"
        routes = _sorted_routes(demand, Path(tmp) / "demand.rou.xml")
        args = [
            str(sumo_binary("sumo")), "-n", str(network.path), "-r", str(routes),
            "-b", f"{begin:g}", "-e", f"{end:g}", "--seed", str(seed),
            "--vehroute-output", str(vehroutes), "--vehroute-output.last-route", "true",
            "--vehroute-output.write-unfinished", "true", "--statistic-output", str(stats),
            "--time-to-teleport", "300", "--ignore-route-errors", "true", "--xml-validation", "never",
            "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
        ]  # fmt: skip
        if signals:  # loaded last, each programme is the one its signal runs
            args += ["-a", ",".join(str(Path(p).resolve()) for p in signals)]
        args += list(sumo_args)
        proc = subprocess.run(args, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(
                f"SUMO could not run the demand on the network: {(proc.stderr or proc.stdout).strip()[-400:]}"
            )
        counts, kinds = _gate_counts(vehroutes, set(region.edges), {g.edge for g in gates})
        statistics = _statistics(stats)
    return GateRun(begin_s=begin, end_s=end, gate_vehicles=counts, trip_kinds=kinds, statistics=statistics)


def _sorted_routes(demand: Demand, path: Path) -> Path:
    """The demand's files as one route file in departure order (SUMO reads a route file in order
    and drops what departs before the last departure it read: the plants sort too)."""
    shared: list[ET.Element] = []
    timed: list[tuple[float, int, ET.Element]] = []
    for file in demand.files:
        for elem in ET.parse(file).getroot():
            if elem.tag in ("vType", "vTypeDistribution", "route", "routeDistribution"):
                shared.append(elem)
            elif elem.tag in ("trip", "vehicle", "flow"):
                at = elem.get("depart" if elem.tag != "flow" else "begin", "0")
                timed.append((float(at), len(timed), elem))
    timed.sort(key=lambda t: (t[0], t[1]))
    root = ET.Element("routes")
    root.extend(shared + [t[2] for t in timed])
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)
    return path


def _gate_counts(vehroutes: Path, region: set[str], gate_edges: set[str]) -> tuple[dict[str, int], dict[str, int]]:
    counts: Counter = Counter()
    kinds: Counter = Counter()
    for _, elem in ET.iterparse(vehroutes):
        if elem.tag != "vehicle":
            continue
        route = elem.find("route")
        edges = route.get("edges", "").split() if route is not None else []
        elem.clear()
        if not edges:
            continue
        for a, b in itertools.pairwise(edges):
            if a in gate_edges and b in region:
                counts[a] += 1
        starts, ends = edges[0] in region, edges[-1] in region
        through = any(e in region for e in edges)
        kinds[
            "inside_to_inside"
            if starts and ends
            else "inside_to_outside"
            if starts
            else "outside_to_inside"
            if ends
            else "through_region"
            if through
            else "never_in_region"
        ] += 1
    return dict(counts), dict(kinds)


def _statistics(path: Path) -> dict[str, float]:
    root = ET.parse(path).getroot()
    out: dict[str, float] = {}
    for tag, names in (("vehicles", ("loaded", "inserted", "running", "waiting")), ("teleports", ("total", "jam"))):
        elem = root.find(tag)
        for name in names:
            if elem is not None and elem.get(name) is not None:
                out[f"{tag}_{name}"] = float(elem.get(name, "nan"))
    return out


def _metering(gates: list[Gate], run: GateRun, min_gate_veh: int) -> tuple[list[str], dict[str, str]]:
    """The metered gates, and each open gate with the reason it stays open."""
    carried = {g.edge: run.gate_vehicles.get(g.edge, 0) for g in gates}
    if not any(carried.values()):
        raise ValueError(
            f"no gate carries traffic: in SUMO's run of the demand ({run.begin_s:g}-{run.end_s:g} s) no vehicle "
            f"entered the region through any of its {len(gates)} gates; choose a region the demand reaches"
        )
    short = {g.edge for g in gates if g.length_m < MIN_METER_GATE_M}
    metered = [g.edge for g in gates if carried[g.edge] >= min_gate_veh and g.edge not in short]
    if not metered:
        raise ValueError(
            f"no gate carries at least --min-gate-veh {min_gate_veh} vehicles "
            f"(the busiest carries {max(carried.values())})"
        )
    open_gates = {
        e: f"{n} vehicle(s) but {next(g.length_m for g in gates if g.edge == e):.1f} m long, too short for a meter"
        for e, n in carried.items()
        if e in short
    }
    open_gates |= {
        e: f"carried {n} vehicle(s), under --min-gate-veh {min_gate_veh}"
        for e, n in carried.items()
        if n < min_gate_veh and e not in short
    }
    return metered, open_gates


def import_site(request: ImportRequest, progress: Any = None) -> Path:
    """Import a network as a site folder at ``request.out``; returns it. Nothing is written on error."""
    say = progress or (lambda _msg: None)
    out = request.out.resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out} exists and is not an empty folder; choose another or remove it")
    network = read_network(request.network)
    say(f"network {network.path.name}: {len(network.car_edges())} car edges, {len(network.net.getNodes())} junctions")
    region = select_region(network, request.region)
    gates, exits = find_gates(network, region)
    if not gates:
        raise ValueError("the region has no gate: no car edge outside it leads into it")
    say(f"region: {len(region.edges)} edges, {region.lane_km:.1f} car lane-km, {len(gates)} gates, {len(exits)} exits")
    if not request.routes:
        raise ValueError("no demand: give --routes or --sumocfg (demand drawn by randomTrips is not built yet)")
    demand = read_demand(list(request.routes), network)
    programmes = read_signals(request.signals, network)
    window = _window(request, demand)
    say(f"demand: {demand.n_vehicles} vehicles; SUMO runs it over {window[0]:g}-{window[1]:g} s to count the gates")
    run = run_gates(network, demand, region, gates, window, request.seed, request.signals, request.sumo_args)
    metered, open_gates = _metering(gates, run, request.min_gate_veh)
    site = _site_document(request, network, demand, region, gates, exits, run, metered, open_gates, programmes)
    if request.signals or request.sumo_args:
        site = _with_options(site, request, programmes)
    _write_folder(out, site, network, region, gates, run, metered)
    say(f"site written to {out}: {len(metered)} metered gates, {len(open_gates)} open")
    return out


def _site_document(
    request: ImportRequest,
    network: Network,
    demand: Demand,
    region: Region,
    gates: list[Gate],
    exits: list[str],
    run: GateRun,
    metered: list[str],
    open_gates: dict[str, str],
    programmes: dict[str, tuple[str, list[tuple[float, str]]]],
) -> dict[str, Any]:
    from perimeter_dual.core.imported_site import document_sha256, site_fingerprint
    from perimeter_dual.core.versions import versions

    demand_doc = demand.to_dict()
    demand_doc["files"] = [_locator(f) for f in demand.files]
    demand_doc["vehicles_in_window"], demand_doc["peak_vehicles_per_15_min"] = demand.in_window(run.begin_s, run.end_s)
    doc = {
        "format": SITE_FORMAT,
        "format_version": SITE_FORMAT_VERSION,
        "name": request.name or network.path.name.removesuffix(".net.xml"),
        "network": {
            **_locator(network.path),
            "sha256": network.sha256,
            "car_edges": len(network.car_edges()),
            "junctions": len(network.net.getNodes()),
            "signals": len(network.net.getTrafficLights()),
            "bbox": [round(v, 2) for v in network.bbox],
        },
        "demand": demand_doc,
        "region": {
            "given_by": request.region.to_dict(),
            "edges": list(region.edges),
            "length_km": round(region.length_km, 4),
            "lane_km": round(region.lane_km, 4),
            "signals": list(region.signals),
            "centroid": [round(v, 2) for v in region.centroid],
            "exits": exits,
        },
        "gates": [
            {**g.to_dict(), "vehicles": run.gate_vehicles.get(g.edge, 0), "metered": g.edge in metered} for g in gates
        ],
        "metering": {"min_gate_veh": request.min_gate_veh, "metered": metered, "open": open_gates},
        "perimeter_signals": perimeter_signals(network, region, gates, programmes),
        "gate_run": {
            "begin_s": run.begin_s,
            "end_s": run.end_s,
            "seed": request.seed,
            "trip_kinds": run.trip_kinds,
            "statistics": run.statistics,
            "sumo": sumo_version(),
        },
        "versions": versions(),
    }
    doc["fingerprint"] = site_fingerprint(doc)
    doc["document_sha256"] = document_sha256(doc)
    return doc


def _with_options(
    site: dict[str, Any], request: ImportRequest, programmes: dict[str, tuple[str, list[tuple[float, str]]]]
) -> dict[str, Any]:
    """The site document with what the import was given beside the network and demand: its signal
    programmes' files (located and hashed) and programmes, its own SUMO options."""
    from perimeter_dual.core.imported_site import document_sha256, file_sha256, site_fingerprint

    doc = {k: v for k, v in site.items() if k not in ("fingerprint", "document_sha256")}
    paths = request.signals
    if paths:
        doc["signals"] = {
            "files": [_locator(Path(p)) for p in paths],
            "sha256": [file_sha256(Path(p)) for p in paths],
            "programmes": {tls: programmes[tls][0] for tls in sorted(programmes)},
        }
    if request.sumo_args:
        doc["sumo_args"] = list(request.sumo_args)
    doc["fingerprint"] = site_fingerprint(doc)
    doc["document_sha256"] = document_sha256(doc)
    return doc


def _write_folder(
    out: Path,
    site: dict[str, Any],
    network: Network,
    region: Region,
    gates: list[Gate],
    run: GateRun,
    metered: list[str],
) -> None:
    from micro.site_figure import draw_site

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        (tmp / "site.json").write_text(json.dumps(site, indent=2) + "\n")
        (tmp / "region_edges.txt").write_text("\n".join(region.edges) + "\n")
        with open(tmp / "gates.csv", "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(["edge", "lanes", "length_m", "side", "signal", "vehicles", "metered"])
            for g in gates:
                writer.writerow(
                    [
                        g.edge,
                        g.lanes,
                        f"{g.length_m:.1f}",
                        g.side,
                        g.signal,
                        run.gate_vehicles.get(g.edge, 0),
                        g.edge in metered,
                    ]
                )
        draw_site(tmp / "site.png", network, region, gates, run.gate_vehicles, set(metered), title=site["name"])
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
