"""Loading runs of a site's partition (issue 35): one SUMO run of the site's loading
(:mod:`micro.site_loading`: its metered network with every meter green, its demand at a scale)
measured in every region at once, and every trip's region-level journey.

Per region: Edie's accumulation and production over its edges and the junction lanes leading
into it, its entries (through the boundaries from the other regions, then its outer gates), its
exits, the distance driven per visit. Per trip: when and where it first entered a region (an
outer gate, or departing inside), and the region it was in last: the partition's OD table.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from micro.site_loading import (
    LoadingRun,
    _edie,
    _loading_run,
    _region_flows,
    _simulated,
    region_internal_edges,
)
from perimeter_dual.core.imported_site import ImportedSite

__all__ = ["PartitionRun", "RegionTrip", "run_loading_partition"]

#: ``RegionTrip.gate`` of a trip that departed inside a region.
DEPARTED_INSIDE = -1


@dataclass(frozen=True)
class RegionTrip:
    """One trip at the level of regions: ``entered_s`` when it first entered one, ``origin`` that
    region, ``gate`` the outer gate it came through (its index in the partition's outer gates, in
    region order; :data:`DEPARTED_INSIDE` when it departed inside), ``destination`` the region it
    was in last."""

    entered_s: float
    origin: int
    gate: int
    destination: int


@dataclass(frozen=True)
class PartitionRun:
    """One loading run of a partition: a :class:`~micro.site_loading.LoadingRun` per region
    (its gates: the boundary edges into it, then its outer gates) and the trips."""

    regions: tuple[LoadingRun, ...]
    trips: tuple[RegionTrip, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "regions": [r.to_dict() for r in self.regions],
            "trips": [[t.entered_s, t.origin, t.gate, t.destination] for t in self.trips],
        }

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> PartitionRun:
        return cls(
            tuple(LoadingRun(**r) for r in doc["regions"]),
            tuple(RegionTrip(float(a), int(b), int(c), int(d)) for a, b, c, d in doc["trips"]),
        )


def outer_gate_order(partition: Any) -> list[str]:
    """The partition's outer gate edges in region order (the macro plant's gate order)."""
    return [g for gates in partition.outer_gates for g in gates]


def run_loading_partition(
    site: ImportedSite, partition: Any, scale: float, seed: int, *, cycle_s: float = 96.0, extra_s: float = 3 * 3600.0
) -> PartitionRun:
    """One loading run measured in each region of ``partition`` (a
    :class:`micro.site_partition.SitePartition`) and its trips' region-level journeys."""
    with _simulated(site, scale, seed, cycle_s, extra_s) as run:
        regions = [set(r.edges) for r in partition.regions]
        counted = [r | region_internal_edges(run.net, r) for r in regions]
        edie = _edie(run.folder / "edgedata.xml", counted, [], cycle_s)
        released = dict(zip((g.edge for g in site.metered_gates), run.network.released_edges))
        runs = []
        for r, region in enumerate(regions):
            entries = [e for i, h, edges in partition.boundaries if h == r for e in edges]
            entries += [released.get(g, g) for g in partition.outer_gates[r]]
            flows = _region_flows(run.folder / "vehroutes.xml", region, entries, run, edie)
            runs.append(_loading_run(run, edie, r, flows, site))
        gates = {released.get(g, g): k for k, g in enumerate(outer_gate_order(partition))}
        trips = _region_trips(run.folder / "vehroutes.xml", regions, gates)
        return PartitionRun(tuple(runs), tuple(trips))


def _region_trips(path: Path, regions: list[set[str]], gates: dict[str, int]) -> list[RegionTrip]:
    """Every vehicle that entered a region: its first entry (time, region, gate) and last region."""
    where = {e: r for r, edges in enumerate(regions) for e in edges}
    trips = []
    for _, elem in ET.iterparse(path):
        if elem.tag != "vehicle":
            continue
        route = elem.find("route")
        depart = float(elem.get("depart", "nan"))
        edges = [] if route is None else route.get("edges", "").split()
        exits = [] if route is None or route.get("exitTimes") is None else route.get("exitTimes", "").split()
        elem.clear()
        visited = [(i, where[e]) for i, e in enumerate(edges[: len(exits)]) if e in where]
        if not visited:
            continue
        first, origin = visited[0]
        entered = depart if first == 0 else float(exits[first - 1])
        gate = gates.get(edges[first - 1], DEPARTED_INSIDE) if first > 0 else DEPARTED_INSIDE
        trips.append(RegionTrip(entered, origin, gate, visited[-1][1]))
    return trips
