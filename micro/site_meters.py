"""Meters on an imported network: a traffic light across each metered gate, built by netconvert.

Each metered gate is split at :data:`~perimeter_dual.core.site.METER_POSITION` of its length
(``netconvert -s NET -e splits --tls.set``): the upstream piece keeps the gate's id, so trips
that start or end on it are unchanged, and holds the meter's queue (which spills back onto the
edges upstream, as a real queue does); the downstream piece is ``<gate>.meter``. The meter's
signal has one link per lane of the gate; lanes a car may not use (a sidewalk, a bike lane)
stay green. The network's own signals and programmes are kept as they are, but for the signal
programmes the site was imported with (``network import --signals``), merged in by netconvert:
each is then the programme its signal runs.

With a partition's boundaries (issue 35: ``boundary_edges``, the region edges with a connection
into another region), each boundary edge is split and metered the same way: its upstream piece
keeps the id (and its region), the downstream piece ``<edge>.meter`` lies in the same region. A
boundary edge shorter than :data:`MIN_METER_GATE_M` cannot hold a meter and stays open (named in
``open_boundary_edges``). A boundary meter holds every vehicle on its edge, those that stay in
the sending region too: the edge's own junction decides where a vehicle turns.

The metered network is cached by the site's fingerprint, the boundary edges, the layout version
and SUMO's version, and written atomically, as :mod:`micro.network` does for the study grid.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from micro.sumo_tools import cache_root, run_tool, sumo_version
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.site import METER_POSITION

__all__ = ["METER_SUFFIX", "MIN_METER_GATE_M", "MeteredNetwork", "build_metered_network", "meter_link_states"]

#: The downstream piece of a metered gate is named ``<gate><METER_SUFFIX>``.
METER_SUFFIX = ".meter"
#: A gate shorter than this cannot be split for a meter [m] (both pieces would be too short).
MIN_METER_GATE_M = 10.0
_LAYOUT_VERSION = "3"


@dataclass(frozen=True)
class MeteredNetwork:
    """The site's network with its meters: ``meters`` (signal ids, in metered-gate order),
    ``released_edges`` (each gate's downstream piece) and ``car_lanes`` (per meter, for each of
    its signal links the car-lane index it controls, or -1 for a lane cars may not use);
    ``counted_edges``: the region's edges and the junction lanes that lead into it (where the
    plant counts the accumulation), read from the network once and cached with it."""

    net: Path
    meters: tuple[str, ...]
    released_edges: tuple[str, ...]
    car_lanes: tuple[tuple[int, ...], ...]
    counted_edges: tuple[str, ...]
    boundary_meters: tuple[str, ...] = ()
    boundary_edges: tuple[str, ...] = ()
    boundary_car_lanes: tuple[tuple[int, ...], ...] = ()
    open_boundary_edges: tuple[str, ...] = ()
    region_counted_edges: tuple[tuple[str, ...], ...] = ()

    @property
    def boundary_released_edges(self) -> tuple[str, ...]:
        """Each metered boundary edge's downstream piece (where its releases are counted)."""
        return tuple(f"{e}{METER_SUFFIX}" for e in self.boundary_edges)


def _cache_key(site: ImportedSite, regions: list[list[str]], boundary_edges: list[str]) -> str:
    payload = {"site": site.fingerprint(), "layout": _LAYOUT_VERSION, "sumo": sumo_version(), "at": METER_POSITION}
    if regions:
        payload |= {"regions": regions, "boundaries": boundary_edges}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _split_line(edge: str, length_m: float, meter: str) -> str:
    return (
        f'  <edge id="{edge}"><split pos="{length_m * METER_POSITION:.2f}" id="{meter}" '
        f'idBefore="{edge}" idAfter="{edge}{METER_SUFFIX}"/></edge>'
    )


def _splits(site: ImportedSite) -> tuple[list[str], list[str]]:
    lines, meters = [], []
    for k, gate in enumerate(site.metered_gates):
        if gate.length_m < MIN_METER_GATE_M:
            raise ValueError(
                f"gate {gate.edge} is {gate.length_m:.1f} m long, under the {MIN_METER_GATE_M:g} m a meter needs; "
                "import the site again with it left open"
            )
        meters.append(f"pd_meter_{k}")
        lines.append(_split_line(gate.edge, gate.length_m, meters[-1]))
    return lines, meters


def _boundary_splits(site: ImportedSite, boundary_edges: list[str]) -> tuple[list[str], list[str], list[str]]:
    """The split lines, meter ids and edges of the boundary edges long enough for a meter."""
    import sumolib

    if not boundary_edges:
        return [], [], []
    net = sumolib.net.readNet(str(site.network_path))
    lines, meters, metered = [], [], []
    for edge in boundary_edges:
        length = net.getEdge(edge).getLength()
        if length >= MIN_METER_GATE_M:
            meters.append(f"pd_bmeter_{len(meters)}")
            metered.append(edge)
            lines.append(_split_line(edge, length, meters[-1]))
    return lines, meters, metered


def _region_counted(net: object, regions: list[list[str]], metered_boundaries: set[str]) -> list[list[str]]:
    """Per region: its edges, the downstream pieces of its metered boundary edges and the
    junction lanes that lead into them."""
    from micro.site_loading import region_internal_edges

    out = []
    for edges in regions:
        region = set(edges) | {f"{e}{METER_SUFFIX}" for e in edges if e in metered_boundaries}
        out.append(sorted(region | region_internal_edges(net, region)))
    return out


def _layout(net_path: Path, meters: list[str], region: set[str]) -> dict[str, list]:
    """Per meter, its links' car-lane indices; and the edges the accumulation counts."""
    import sumolib

    from micro.site_loading import region_internal_edges

    net = sumolib.net.readNet(str(net_path), withPrograms=True, withInternal=True)
    car_lanes = []
    for meter in meters:
        connections = net.getTLS(meter).getConnections()
        car = sorted({lane.getIndex() for lane, _out, _index in connections if lane.allows("passenger")})
        links = {index: car.index(lane.getIndex()) if lane.getIndex() in car else -1 for lane, _o, index in connections}
        car_lanes.append([links[i] for i in range(max(links) + 1)])
    return {"car_lanes": car_lanes, "counted_edges": sorted(region | region_internal_edges(net, region)), "net": net}


def _build(site: ImportedSite, tmp: Path, regions: list[list[str]], boundary_edges: list[str]) -> dict[str, list]:
    """Build the metered network in ``tmp`` and return its layout."""
    lines, meters = _splits(site)
    b_lines, b_meters, b_edges = _boundary_splits(site, boundary_edges)
    (tmp / "splits.edg.xml").write_text("\n".join(["<edges>", *lines, *b_lines, "</edges>"]) + "\n")
    args = ["-s", str(site.network_path), "-e", "splits.edg.xml", "--tls.set", ",".join(meters + b_meters)]
    if site.signal_paths:  # the site's programmes, merged into the network: each the one its signal runs
        args += ["-i", ",".join(str(p) for p in site.signal_paths)]
    run_tool("netconvert", [*args, "-o", "metered.net.xml", "--no-warnings", "true"], cwd=tmp)
    layout = _layout(tmp / "metered.net.xml", meters + b_meters, set(site.region_edges))
    net = layout.pop("net")
    layout["boundary_car_lanes"] = layout["car_lanes"][len(meters) :]
    layout["car_lanes"] = layout["car_lanes"][: len(meters)]
    layout |= {"boundary_meters": b_meters, "boundary_edges": b_edges}
    layout["open_boundary_edges"] = [e for e in boundary_edges if e not in set(b_edges)]
    layout["region_counted_edges"] = _region_counted(net, regions, set(b_edges))
    return layout


def build_metered_network(
    site: ImportedSite,
    *,
    cache_dir: Path | None = None,
    regions: list[list[str]] | None = None,
    boundary_edges: list[str] | None = None,
) -> MeteredNetwork:
    """The site's network with a meter on every metered gate (built once, then read from the
    cache); with a partition's ``regions`` (each its edges) and ``boundary_edges``, a meter on
    every boundary edge long enough too."""
    regions = [sorted(r) for r in regions or []]
    boundary_edges = sorted(set(boundary_edges or []))
    root = Path(cache_dir) if cache_dir is not None else cache_root()
    directory = root / f"site-{_cache_key(site, regions, boundary_edges)}"
    net_path = directory / "metered.net.xml"
    meters = [f"pd_meter_{k}" for k in range(len(site.metered_gates))]
    released = tuple(f"{g.edge}{METER_SUFFIX}" for g in site.metered_gates)
    if not (directory / "layout.json").is_file():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix="build-site-", dir=root))
        try:
            (tmp / "layout.json").write_text(json.dumps(_build(site, tmp, regions, boundary_edges)))
            try:
                os.replace(tmp, directory)
            except OSError:  # another process built it first: use theirs
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    layout = json.loads((directory / "layout.json").read_text())
    return MeteredNetwork(
        net=net_path,
        meters=tuple(meters),
        released_edges=released,
        car_lanes=tuple(tuple(links) for links in layout["car_lanes"]),
        counted_edges=tuple(layout["counted_edges"]),
        boundary_meters=tuple(layout["boundary_meters"]),
        boundary_edges=tuple(layout["boundary_edges"]),
        boundary_car_lanes=tuple(tuple(links) for links in layout["boundary_car_lanes"]),
        open_boundary_edges=tuple(layout["open_boundary_edges"]),
        region_counted_edges=tuple(tuple(edges) for edges in layout["region_counted_edges"]),
    )


def meter_link_states(state: str, car_lanes: tuple[int, ...]) -> str:
    """A meter phase over the gate's car lanes (``state``, as :func:`micro.meters.meter_phases`
    writes it) as the signal's link states: a link of a lane cars may not use stays green."""
    return "".join("G" if lane < 0 else state[lane] for lane in car_lanes)
