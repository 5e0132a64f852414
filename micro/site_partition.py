"""Regions of an imported site: its protected region split into k regions (issue 35).

Each region is given as the site's regions are (a box, a GeoJSON polygon or an edge list: the
site region's edges it holds), or as the *rest* of the site's region. The partition is refused,
in one line, when regions overlap, when a region is not connected (its edges fall in separate
pieces of the road graph), when the site's region holds too few edges for that many regions, or
when a region has no entrance. Its interfaces are the controlled ones: the **boundaries**
between regions (the edges of region i with a connection into region h) and the **outer
gates** (the site's gates, by the region they enter). Routes between regions are the fewest
region hops over the boundaries.

The partition is keyed by its site's fingerprint and its regions' edges (:meth:`fingerprint`):
a calibration of another partition is refused where it is read.
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from micro.site_region import CAR_CLASS, Network, RegionSpec, read_network, select_region
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.site import VEHICLE_SPACING_AT_JAM_M

__all__ = [
    "MIN_EDGES_PER_REGION",
    "PARTITION_FORMAT",
    "REST",
    "SitePartition",
    "SubRegion",
    "partition_site",
    "read_partition",
]

#: The fewest car edges a region may hold (fewer cannot make an MFD).
MIN_EDGES_PER_REGION = 4
PARTITION_FORMAT = 1
#: The word that gives a region as the rest of the site's region.
REST = "rest"


@dataclass(frozen=True)
class SubRegion:
    """One region of a partition: its name, its car edges (sorted), their length and car lane length [km]."""

    name: str
    edges: tuple[str, ...]
    length_km: float
    lane_km: float

    @property
    def storage_veh(self) -> float:
        """Vehicles its car lanes hold at jam [veh]."""
        return self.lane_km * 1000.0 / VEHICLE_SPACING_AT_JAM_M


@dataclass(frozen=True)
class SitePartition:
    """The regions of a site and their interfaces.

    ``boundaries``: (i, h, edges): the edges of region i with a connection into region h.
    ``outer_gates``: per region, the site's gate edges that enter it. ``next_region[i][j]``:
    the region a trip in i bound for j enters next (-1: no route through the regions).
    """

    site_fingerprint: str
    regions: tuple[SubRegion, ...]
    boundaries: tuple[tuple[int, int, tuple[str, ...]], ...]
    outer_gates: tuple[tuple[str, ...], ...]
    next_region: tuple[tuple[int, ...], ...]

    @property
    def k(self) -> int:
        return len(self.regions)

    def fingerprint(self) -> str:
        """SHA-256 of the site's fingerprint and every region's name and edges."""
        doc = {"site": self.site_fingerprint, "regions": [[r.name, list(r.edges)] for r in self.regions]}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": PARTITION_FORMAT,
            "site_fingerprint": self.site_fingerprint,
            "fingerprint": self.fingerprint(),
            "regions": [
                {"name": r.name, "edges": list(r.edges), "length_km": r.length_km, "lane_km": r.lane_km}
                for r in self.regions
            ],
            "boundaries": [{"from": i, "to": h, "edges": list(e)} for i, h, e in self.boundaries],
            "outer_gates": [list(g) for g in self.outer_gates],
            "next_region": [list(row) for row in self.next_region],
        }

    @classmethod
    def from_dict(cls, doc: Any, site: ImportedSite, where: str = "partition") -> SitePartition:
        """The partition ``doc`` holds, for ``site``; one line for another site, an edit or a bad field."""
        if not isinstance(doc, dict) or doc.get("format") != PARTITION_FORMAT:
            raise ValueError(
                f"{where}: not a partition of format {PARTITION_FORMAT} (write it with `regions partition`)"
            )
        if doc.get("site_fingerprint") != site.fingerprint():
            raise ValueError(
                f"{where}: a partition of another site (fingerprint {str(doc.get('site_fingerprint'))[:12]})"
            )
        try:
            regions = tuple(
                SubRegion(str(r["name"]), tuple(r["edges"]), float(r["length_km"]), float(r["lane_km"]))
                for r in doc["regions"]
            )
            partition = cls(
                site_fingerprint=doc["site_fingerprint"],
                regions=regions,
                boundaries=tuple((int(b["from"]), int(b["to"]), tuple(b["edges"])) for b in doc["boundaries"]),
                outer_gates=tuple(tuple(g) for g in doc["outer_gates"]),
                next_region=tuple(tuple(int(h) for h in row) for row in doc["next_region"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where}: a field is missing or of the wrong type ({exc})") from None
        if partition.fingerprint() != doc.get("fingerprint"):
            raise ValueError(f"{where}: its regions were edited (the fingerprint does not match them)")
        return partition


def _region_edges(network: Network, site: ImportedSite, name: str, spec: RegionSpec) -> set[str]:
    chosen = set(select_region(network, spec).edges) & set(site.region_edges)
    if not chosen:
        raise ValueError(f"region {name!r} holds none of the site's region edges")
    return chosen


def _components(network: Network, edges: set[str]) -> dict[str, str]:
    """Each edge's connected piece of ``edges`` in the road graph (a representative node id)."""
    parent: dict[str, str] = {}

    def find(x: str) -> str:
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for eid in edges:
        edge = network.net.getEdge(eid)
        a, b = find(edge.getFromNode().getID()), find(edge.getToNode().getID())
        parent[a] = b
    return {eid: find(network.net.getEdge(eid).getFromNode().getID()) for eid in edges}


def _pieces(network: Network, edges: set[str], site_piece: dict[str, str]) -> list[int]:
    """Sizes (in edges) of the pieces of ``edges`` that break a connected piece of the site's
    region apart (a piece the site's region has on its own is not one), largest first; one
    entry when the region is connected."""
    pieces: dict[str, list[str]] = {}
    for eid, root in _components(network, edges).items():
        pieces.setdefault(root, []).append(eid)
    by_site: dict[str, list[int]] = {}
    for members in pieces.values():
        by_site.setdefault(site_piece[members[0]], []).append(len(members))
    split = [sizes for sizes in by_site.values() if len(sizes) > 1]
    return sorted(split[0], reverse=True) if split else [len(edges)]


def _check_regions(site: ImportedSite, names: list[str], chosen: list[set[str]], network: Network) -> None:
    k, held = len(names), len(site.region_edges)
    if len(set(names)) != k:
        raise ValueError(f"region names must be distinct; got {names}")
    if k * MIN_EDGES_PER_REGION > held:
        raise ValueError(
            f"{k} regions need at least {MIN_EDGES_PER_REGION} edges each; the site's region holds {held} edges"
        )
    for a in range(k):
        for b in range(a + 1, k):
            shared = chosen[a] & chosen[b]
            if shared:
                raise ValueError(
                    f"regions {names[a]!r} and {names[b]!r} overlap: {len(shared)} edge(s) in both "
                    f"(e.g. {sorted(shared)[0]}); give regions that share no edge"
                )
    left = set(site.region_edges) - set().union(*chosen)
    if left:
        raise ValueError(
            f"{len(left)} of the site's region edges are in no region (e.g. {sorted(left)[0]}): give regions that "
            f"cover the site's region, or name one region {REST!r}"
        )
    site_piece = _components(network, set(site.region_edges))
    for name, edges in zip(names, chosen):
        if len(edges) < MIN_EDGES_PER_REGION:
            raise ValueError(f"region {name!r} holds {len(edges)} edge(s); a region needs {MIN_EDGES_PER_REGION}")
        pieces = _pieces(network, edges, site_piece)
        if len(pieces) > 1:
            raise ValueError(
                f"region {name!r} is not connected: {len(pieces)} of its pieces lie in one connected piece of the "
                f"site's region (of {', '.join(map(str, pieces[:5]))} edges); move the boundary so that each "
                "region is one piece"
            )


def _interfaces(
    network: Network, site: ImportedSite, chosen: list[set[str]]
) -> tuple[tuple[tuple[int, int, tuple[str, ...]], ...], tuple[tuple[str, ...], ...]]:
    where = {e: r for r, edges in enumerate(chosen) for e in edges}
    crossing: dict[tuple[int, int], set[str]] = {}
    for eid, i in where.items():
        for target in network.net.getEdge(eid).getOutgoing():
            h = where.get(target.getID())
            if h is not None and h != i:
                crossing.setdefault((i, h), set()).add(eid)
    outer: list[set[str]] = [set() for _ in chosen]
    for gate in site.gates:
        for target in network.net.getEdge(gate.edge).getOutgoing():
            if target.getID() in where:
                outer[where[target.getID()]].add(gate.edge)
    boundaries = tuple((i, h, tuple(sorted(e))) for (i, h), e in sorted(crossing.items()))
    return boundaries, tuple(tuple(sorted(g)) for g in outer)


def _routes(k: int, boundaries: Sequence[tuple[int, int, Any]]) -> tuple[tuple[int, ...], ...]:
    """next_region[i][j] by the fewest region hops (-1 where j cannot be reached from i)."""
    hops: dict[int, list[int]] = {i: [] for i in range(k)}
    for i, h, _ in boundaries:
        hops[i].append(h)
    table = []
    for i in range(k):
        first = {i: i}
        queue = deque([i])
        while queue:
            here = queue.popleft()
            for nxt in hops[here]:
                if nxt not in first:
                    first[nxt] = nxt if here == i else first[here]
                    queue.append(nxt)
        table.append(tuple(first.get(j, -1) for j in range(k)))
    return tuple(table)


def partition_site(site: ImportedSite, regions: Sequence[tuple[str, RegionSpec | str]]) -> SitePartition:
    """Split ``site``'s region into ``regions``: (name, a :class:`~micro.site_region.RegionSpec`
    or ``"rest"``), in order; ValueError with one line for a partition that cannot be (see the
    module docstring)."""
    if len(regions) < 2:
        raise ValueError(f"a partition needs at least 2 regions; got {len(regions)} (one region is the site itself)")
    rests = [name for name, spec in regions if spec == REST]
    if len(rests) > 1:
        raise ValueError(f"only one region can be the rest of the site's region; got {rests}")
    network = read_network(site.network_path)
    names = [str(name) for name, _ in regions]
    chosen: list[set[str]] = [set() if spec == REST else _region_edges(network, site, n, spec) for n, spec in regions]
    if rests:
        k = names.index(rests[0])
        chosen[k] = set(site.region_edges) - set().union(*chosen)
    _check_regions(site, names, chosen, network)
    boundaries, outer = _interfaces(network, site, chosen)
    for r, name in enumerate(names):
        if not outer[r] and not any(h == r for _, h, _ in boundaries):
            raise ValueError(f"region {name!r} has no entrance: no gate and no other region's edge leads into it")
    subregions = tuple(_subregion(network, name, edges) for name, edges in zip(names, chosen))
    return SitePartition(site.fingerprint(), subregions, boundaries, outer, _routes(len(names), boundaries))


def _subregion(network: Network, name: str, edges: set[str]) -> SubRegion:
    objs = [network.net.getEdge(e) for e in sorted(edges)]
    lane_km = sum(e.getLength() * sum(1 for lane in e.getLanes() if lane.allows(CAR_CLASS)) for e in objs) / 1000.0
    return SubRegion(name, tuple(sorted(edges)), sum(e.getLength() for e in objs) / 1000.0, lane_km)


def read_partition(path: Path | str, site: ImportedSite) -> SitePartition:
    """The partition in ``path`` (a ``partition.json`` or its folder), checked against ``site``."""
    path = Path(path)
    file = path / "partition.json" if path.is_dir() else path
    try:
        doc = json.loads(file.read_text())
    except FileNotFoundError:
        raise ValueError(f"{file}: no such partition file (write it with `perimeter-dual regions partition`)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{file}: not JSON ({exc.msg} at line {exc.lineno})") from None
    return SitePartition.from_dict(doc, site, where=str(file))
