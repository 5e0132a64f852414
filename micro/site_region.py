"""A SUMO network brought by a user: read it, choose its protected region, find the region's gates.

The region is the set of car edges whose two end nodes lie inside a box or a polygon (network
coordinates), or a list of edge ids. A **gate** is a car edge outside the region with a
connection into one of its edges: every vehicle that enters the region crosses one. A gate that
ends at an existing traffic light is *signal-ended* (its inbound green could be the meter).

Everything here reads the network with ``sumolib`` and writes nothing; bad input raises
ValueError with one line naming what was given and what is allowed.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from perimeter_dual.core.imported_site import file_sha256

__all__ = [
    "CAR_CLASS",
    "Gate",
    "Network",
    "Region",
    "RegionSpec",
    "file_sha256",
    "find_gates",
    "gzipped",
    "not_xml",
    "perimeter_signals",
    "read_network",
    "select_region",
]

#: The vehicle class a region's edges and gates must allow (SUMO's passenger car).
CAR_CLASS = "passenger"


@dataclass(frozen=True)
class Network:
    """A SUMO network as read: its path, hash, ``sumolib`` object and extent [m]."""

    path: Path
    sha256: str
    net: Any  # sumolib.net.Net
    bbox: tuple[float, float, float, float]

    def car_edges(self) -> list[Any]:
        """Every non-internal edge a passenger car may drive on."""
        return [e for e in self.net.getEdges() if e.getFunction() != "internal" and e.allows(CAR_CLASS)]


def gzipped(path: Path | str) -> bool:
    """Whether the file at ``path`` is gzip-compressed (its first two bytes)."""
    with open(path, "rb") as handle:
        return handle.read(2) == b"\x1f\x8b"


def not_xml(what: str, path: Path | str, exc: Exception) -> ValueError:
    """The one line for a file ``what`` names that did not parse as XML: a gzipped one is said so
    (SUMO reads ``.gz`` files, the import reads plain XML)."""
    if gzipped(path):
        return ValueError(f"{what} {path} is gzipped: decompress it first (gunzip -k {Path(path).name}); allowed: XML")
    return ValueError(f"{what} {path} is not XML: {exc}")


def read_network(path: Path | str) -> Network:
    """The SUMO network in ``path``; ValueError if it is missing or not a SUMO ``.net.xml``."""
    import sumolib

    path = Path(path).resolve()
    if not path.is_file():
        raise ValueError(f"network {path}: no such file")
    try:
        root = next(ET.iterparse(path, events=("start",)))[1].tag
    except (ET.ParseError, StopIteration) as exc:
        if gzipped(path):
            raise not_xml("network", path, exc) from None
        raise ValueError(f"network {path} is not a SUMO network: it is not XML ({exc})") from exc
    if root != "net":
        raise ValueError(f"network {path} is not a SUMO network: its root element is <{root}>, a network's is <net>")
    try:
        net = sumolib.net.readNet(str(path), withPrograms=True)
    except Exception as exc:  # sumolib raises what its parser meets (KeyError on a bare <net/>, ...)
        raise ValueError(
            f"network {path} is not a SUMO network sumolib can read ({type(exc).__name__}: {exc})"
        ) from None
    (x0, y0), (x1, y1) = net.getBBoxXY()
    network = Network(path=path, sha256=file_sha256(path), net=net, bbox=(x0, y0, x1, y1))
    if not network.car_edges():
        raise ValueError(f"network {path} has no edge that a passenger car may use")
    return network


# -- the region ---------------------------------------------------------------------------
@dataclass(frozen=True)
class RegionSpec:
    """How the region was given: exactly one of a box, a polygon file or an edge-list file."""

    bbox: tuple[float, float, float, float] | None = None
    polygon: Path | None = None
    edges: Path | None = None

    def __post_init__(self) -> None:
        given = [name for name in ("bbox", "polygon", "edges") if getattr(self, name) is not None]
        if len(given) != 1:
            raise ValueError(f"a region is given by exactly one of --bbox, --polygon, --edges; got {given or 'none'}")
        if self.bbox is not None:
            x0, y0, x1, y1 = self.bbox
            if not (all(math.isfinite(v) for v in self.bbox) and x0 < x1 and y0 < y1):
                raise ValueError(
                    f"--bbox must be X0 Y0 X1 Y1 with X0 < X1 and Y0 < Y1 (network coordinates); got {self.bbox}"
                )

    def to_dict(self) -> dict[str, Any]:
        if self.bbox is not None:
            return {"bbox": list(self.bbox)}
        if self.polygon is not None:
            return {"polygon": str(self.polygon), "sha256": file_sha256(self.polygon)}
        assert self.edges is not None
        return {"edges": str(self.edges), "sha256": file_sha256(self.edges)}


@dataclass(frozen=True)
class Region:
    """The protected region: its car edges (sorted), total length and car lane length [km]."""

    spec: RegionSpec
    edges: tuple[str, ...]
    length_km: float
    lane_km: float
    signals: tuple[str, ...]
    centroid: tuple[float, float]
    outline: tuple[tuple[float, float], ...]


def _point_in_polygon(x: float, y: float, ring: list[tuple[float, float]]) -> bool:
    """Ray casting: whether (x, y) lies inside the closed ring (a point on the boundary may fall
    either way; a box is tested exactly by :func:`select_region`)."""
    inside = False
    n = len(ring)
    for k in range(n):
        (xa, ya), (xb, yb) = ring[k], ring[(k + 1) % n]
        if (ya > y) != (yb > y):
            x_cross = xa + (y - ya) * (xb - xa) / (yb - ya)
            if x <= x_cross:
                inside = not inside
    return inside


def _polygon_rings(path: Path, network: Network) -> list[list[tuple[float, float]]]:
    """The outer rings of a GeoJSON Polygon / MultiPolygon (bare, Feature or FeatureCollection),
    in network coordinates (lon/lat converted where the network has a projection)."""
    if not path.is_file():
        raise ValueError(f"--polygon {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--polygon {path} is not GeoJSON: {exc}") from exc
    geometries = _geometries(data)
    rings = []
    for geometry in geometries:
        kind, coords = geometry.get("type"), geometry.get("coordinates")
        polygons = [coords] if kind == "Polygon" else coords if kind == "MultiPolygon" else None
        if polygons is None:
            raise ValueError(f"--polygon {path}: a geometry of type {kind!r}; allowed: Polygon, MultiPolygon")
        rings += [_ring(polygon, path) for polygon in polygons]
    if not rings:
        raise ValueError(f"--polygon {path}: no Polygon or MultiPolygon geometry found")
    return [_to_network_xy(ring, network, path) for ring in rings]


def _ring(polygon: Any, path: Path) -> list[tuple[float, float]]:
    """A polygon's outer ring as finite (x, y) points; ValueError for holes, too few points or a
    point that is not two finite numbers."""
    if not isinstance(polygon, list) or not polygon:
        raise ValueError(f"--polygon {path}: a polygon's coordinates must be a list of rings; got {polygon!r:.60}")
    if len(polygon) > 1:
        raise ValueError(f"--polygon {path}: a polygon with holes is not read; give its outer ring only")
    ring = []
    for point in polygon[0] if isinstance(polygon[0], list) else [polygon[0]]:
        ok = isinstance(point, list) and len(point) >= 2
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in point[:2])
        if not ok:
            raise ValueError(f"--polygon {path}: a point must be two finite numbers [x, y]; got {point!r:.60}")
        ring.append((float(point[0]), float(point[1])))
    if len(ring) < 3:
        raise ValueError(f"--polygon {path}: a polygon needs at least 3 points; got {len(ring)}")
    crossing = _first_crossing(ring)
    if crossing is not None:
        first, second = (f"{k} ([{a[0]:g}, {a[1]:g}] to [{b[0]:g}, {b[1]:g}])" for k, a, b in crossing)
        raise ValueError(
            f"--polygon {path}: the ring crosses itself: its edge {first} meets its edge {second}; "
            "allowed: a simple ring, whose edges meet only their neighbours at their shared points"
        )
    return ring


def _orientation(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> int:
    """The sign of the turn a -> b -> c: 1 left, -1 right, 0 collinear."""
    cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    return (cross > 0) - (cross < 0)


def _on_segment(a: tuple[float, float], b: tuple[float, float], p: tuple[float, float]) -> bool:
    """Whether p, collinear with a and b, lies on the closed segment a-b."""
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


Point = tuple[float, float]


def _segments_meet(p1: Point, p2: Point, q1: Point, q2: Point) -> bool:
    """Whether the closed segments p1-p2 and q1-q2 have a point in common."""
    o1, o2 = _orientation(p1, p2, q1), _orientation(p1, p2, q2)
    o3, o4 = _orientation(q1, q2, p1), _orientation(q1, q2, p2)
    if o1 != o2 and o3 != o4 and 0 not in (o1, o2, o3, o4):
        return True
    touching = ((o1, p1, p2, q1), (o2, p1, p2, q2), (o3, q1, q2, p1), (o4, q1, q2, p2))
    return any(o == 0 and _on_segment(a, b, c) for o, a, b, c in touching)


def _first_crossing(ring: list[Point]) -> tuple[tuple[int, Point, Point], tuple[int, Point, Point]] | None:
    """The first pair of the ring's edges (edge k: from point k to point k + 1 of the ring as given,
    the last closing the ring) that meet anywhere but at the point two neighbours share, or that
    fold back onto each other, each as (k, its start, its end); None for a simple ring. A repeated
    closing point and a point repeated at once are no edges."""
    kept = [k for k in range(len(ring)) if k == 0 or ring[k] != ring[k - 1]]
    if len(kept) > 1 and ring[kept[-1]] == ring[kept[0]]:
        kept.pop()
    n = len(kept)
    if n < 3:
        return None
    edges = [(ring[kept[k]], ring[kept[(k + 1) % n]]) for k in range(n)]
    boxes = [(min(a[0], b[0]), max(a[0], b[0]), min(a[1], b[1]), max(a[1], b[1])) for a, b in edges]
    for i in range(n):
        (a, b), c = edges[i], edges[(i + 1) % n][1]
        if _orientation(a, b, c) == 0 and (b[0] - a[0]) * (c[0] - b[0]) + (b[1] - a[1]) * (c[1] - b[1]) < 0:
            return (kept[i], a, b), (kept[(i + 1) % n], b, c)  # the next edge folds back along this one
        x0, x1, y0, y1 = boxes[i]
        for j in range(i + 2, n - 1 if i == 0 else n):  # edge 0 and edge n - 1 share point 0
            u0, u1, v0, v1 = boxes[j]
            if u0 <= x1 and x0 <= u1 and v0 <= y1 and y0 <= v1 and _segments_meet(a, b, *edges[j]):
                return (kept[i], a, b), (kept[j], *edges[j])
    return None


def _geometries(data: Any) -> list[dict[str, Any]]:
    if not isinstance(data, dict):
        return []
    if data.get("type") == "FeatureCollection":
        return [g for f in data.get("features", []) for g in _geometries(f)]
    if data.get("type") == "Feature":
        return _geometries(data.get("geometry"))
    return [data] if "coordinates" in data else []


def _to_network_xy(ring: list[tuple[float, float]], network: Network, path: Path) -> list[tuple[float, float]]:
    """Lon/lat points are converted when the network is georeferenced and every point lies
    outside the network's own extent but inside [-180, 180] x [-90, 90]; else kept as x, y."""
    x0, y0, x1, y1 = network.bbox
    in_extent = any(x0 <= x <= x1 and y0 <= y <= y1 for x, y in ring)
    lon_lat = all(-180 <= x <= 180 and -90 <= y <= 90 for x, y in ring)
    if in_extent or not lon_lat or not network.net.hasGeoProj():
        return ring
    try:
        return [tuple(network.net.convertLonLat2XY(x, y)) for x, y in ring]
    except Exception as exc:  # sumolib needs pyproj for it
        raise ValueError(f"--polygon {path}: lon/lat points need pyproj to convert ({exc}); give network x, y") from exc


def _edge_list(path: Path, network: Network) -> list[str]:
    if not path.is_file():
        raise ValueError(f"--edges {path}: no such file")
    # "#" starts a comment at a line's start or after a space: SUMO's ids hold none, but "#" is
    # common inside them (netconvert's "-136436468#0" for an OSM way cut into pieces)
    ids = [re.split(r"(?:^|\s)#", line, maxsplit=1)[0].strip() for line in path.read_text().splitlines()]
    ids = [i for i in ids if i]
    unknown = [i for i in ids if not network.net.hasEdge(i)]
    if unknown:
        raise ValueError(f"--edges {path}: {len(unknown)} edge(s) the network lacks (first: {unknown[0]!r})")
    not_car = [i for i in ids if not network.net.getEdge(i).allows(CAR_CLASS)]
    if not_car:
        raise ValueError(f"--edges {path}: {len(not_car)} edge(s) a passenger car may not use (first: {not_car[0]!r})")
    return ids


def select_region(network: Network, spec: RegionSpec) -> Region:
    """The car edges of the region ``spec`` gives; ValueError for an empty region, a region that is
    the whole network, or a box or polygon that lies outside the network."""
    x0, y0, x1, y1 = network.bbox
    extent = f"the network spans x {x0:.0f} .. {x1:.0f}, y {y0:.0f} .. {y1:.0f}"
    if spec.edges is not None:
        ids = _edge_list(spec.edges, network)
        rings = [_edge_hull(network, ids)]
    else:
        if spec.bbox is not None:
            bx0, by0, bx1, by1 = spec.bbox
            rings = [[(bx0, by0), (bx1, by0), (bx1, by1), (bx0, by1)]]
        else:
            assert spec.polygon is not None
            rings = _polygon_rings(spec.polygon, network)
        points = [p for ring in rings for p in ring]
        px0, px1 = min(p[0] for p in points), max(p[0] for p in points)
        py0, py1 = min(p[1] for p in points), max(p[1] for p in points)
        if px1 < x0 or px0 > x1 or py1 < y0 or py0 > y1:
            raise ValueError(
                f"the region (x {px0:.0f} .. {px1:.0f}, y {py0:.0f} .. {py1:.0f}) lies outside the network: {extent}"
            )

        def inside(node: Any) -> bool:
            x, y = node.getCoord()[:2]
            if spec.bbox is not None:  # a box holds its boundary
                return bx0 <= x <= bx1 and by0 <= y <= by1
            return any(_point_in_polygon(x, y, ring) for ring in rings)

        ids = [e.getID() for e in network.car_edges() if inside(e.getFromNode()) and inside(e.getToNode())]
    return _region_of(network, spec, sorted(set(ids)), rings, extent)


def _edge_hull(network: Network, ids: list[str]) -> list[tuple[float, float]]:
    """The bounding box of the edges' end nodes, as the outline of a region given by its edges."""
    points = [
        n.getCoord()[:2]
        for i in ids
        for n in (network.net.getEdge(i).getFromNode(), network.net.getEdge(i).getToNode())
    ]
    if not points:
        return []
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    return [(min(xs), min(ys)), (max(xs), min(ys)), (max(xs), max(ys)), (min(xs), max(ys))]


def _region_of(network: Network, spec: RegionSpec, ids: list[str], rings: list, extent: str) -> Region:
    n_car = len(network.car_edges())
    if not ids:
        raise ValueError(f"the region holds no car edge (an edge is in it when both its end nodes are); {extent}")
    if len(ids) == n_car:
        raise ValueError(
            f"the region holds every car edge of the network ({n_car}): it needs edges outside it, whose traffic "
            "enters through its gates"
        )
    edges = [network.net.getEdge(i) for i in ids]
    lane_km = sum(e.getLength() * sum(1 for lane in e.getLanes() if lane.allows(CAR_CLASS)) for e in edges) / 1000.0
    nodes = {n for e in edges for n in (e.getFromNode(), e.getToNode())}
    signals = sorted(
        n.getID() for n in nodes if n.getType().startswith("traffic_light") and _all_ends_inside(n, set(ids))
    )
    xy = [n.getCoord()[:2] for n in nodes]
    centroid = (sum(p[0] for p in xy) / len(xy), sum(p[1] for p in xy) / len(xy))
    return Region(
        spec=spec,
        edges=tuple(ids),
        length_km=sum(e.getLength() for e in edges) / 1000.0,
        lane_km=lane_km,
        signals=tuple(signals),
        centroid=centroid,
        outline=tuple(tuple(p) for p in rings[0]) if rings else (),
    )


def _all_ends_inside(node: Any, region: set[str]) -> bool:
    """Whether some car edge of the region starts or ends at ``node`` (a node the region holds)."""
    return any(e.getID() in region for e in node.getIncoming() + node.getOutgoing())


# -- the gates ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Gate:
    """A car edge outside the region with a connection into it.

    ``lanes``: its car lanes; ``length_m``; ``side``: the compass side of the region it enters
    from (by its end node's bearing from the region's centroid); ``signal``: the id of the
    traffic light it ends at ("" when none); ``x``, ``y``: its end node [m].
    """

    edge: str
    lanes: int
    length_m: float
    side: str
    signal: str
    x: float
    y: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "edge": self.edge,
            "lanes": self.lanes,
            "length_m": round(self.length_m, 2),
            "side": self.side,
            "signal": self.signal,
            "x": round(self.x, 2),
            "y": round(self.y, 2),
        }


def _side_of_bearing(bearing: float) -> str:
    if 45.0 <= bearing < 135.0:
        return "north"
    if 135.0 <= bearing < 225.0:
        return "west"
    if 225.0 <= bearing < 315.0:
        return "south"
    return "east"


def find_gates(network: Network, region: Region) -> tuple[list[Gate], list[str]]:
    """The region's gates (sorted by edge id) and its exits (region edges with a connection out)."""
    inside = set(region.edges)
    gates: list[Gate] = []
    exits: set[str] = set()
    for edge in network.car_edges():
        targets = {e.getID() for e in edge.getOutgoing()}
        if edge.getID() in inside:
            if targets - inside:
                exits.add(edge.getID())
            continue
        if not targets & inside:
            continue
        node = edge.getToNode()
        x, y = node.getCoord()[:2]
        tls = edge.getTLS()
        signal = tls.getID() if tls is not None else ""
        gates.append(
            Gate(
                edge=edge.getID(),
                lanes=sum(1 for lane in edge.getLanes() if lane.allows(CAR_CLASS)),
                length_m=float(edge.getLength()),
                side=_side_of_bearing(math.degrees(math.atan2(y - region.centroid[1], x - region.centroid[0])) % 360.0),
                signal=signal,
                x=float(x),
                y=float(y),
            )
        )
    return sorted(gates, key=lambda g: g.edge), sorted(exits)


def perimeter_signals(
    network: Network,
    region: Region,
    gates: list[Gate],
    loaded: dict[str, tuple[str, list[tuple[float, str]]]] | None = None,
) -> dict[str, dict[str, Any]]:
    """For each gate that ends at an existing signal: the inbound green of its programme (the
    share of the cycle in which some movement from the gate into the region has green), and the
    phases that give green inbound and outbound (region -> outside) at once (a perimeter signal
    cannot shorten those without holding the region's own exits). ``loaded``: programmes given
    at import (signal id -> programID and its phases' durations [s] and states), which replace
    the network's own."""
    inside = set(region.edges)
    out: dict[str, dict[str, Any]] = {}
    for gate in gates:
        if not gate.signal:
            continue
        tls = network.net.getTLS(gate.signal)
        links = tls.getConnections()
        inbound = {i for a, b, i in links if a.getEdge().getID() == gate.edge and b.getEdge().getID() in inside}
        outbound = {i for a, b, i in links if a.getEdge().getID() in inside and b.getEdge().getID() not in inside}
        programs = tls.getPrograms()
        if gate.signal in (loaded or {}):
            program_id, phases = loaded[gate.signal]
        elif programs:
            program_id = sorted(programs)[0]
            phases = [(float(p.duration), p.state) for p in programs[program_id].getPhases()]
        else:
            continue
        if not inbound:
            continue
        cycle = sum(duration for duration, _ in phases)

        def green(state: str, links_: set[int]) -> bool:
            return any(i < len(state) and state[i] in "Gg" for i in links_)

        inbound_s = sum(duration for duration, state in phases if green(state, inbound))
        both = [k for k, (_, state) in enumerate(phases) if green(state, inbound) and green(state, outbound)]
        out[gate.edge] = {
            "signal": gate.signal,
            "program": program_id,
            "cycle_s": cycle,
            "inbound_green_s": inbound_s,
            "inbound_green_share": inbound_s / cycle if cycle > 0 else float("nan"),
            "phases": len(phases),
            "phases_inbound_and_outbound": both,
        }
    return out
