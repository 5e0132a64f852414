"""The demand of an imported site: its trips, scaled by a seeded draw — written once, for every plant.

At scale ``s`` each vehicle of the site's route files is kept ``floor(s)`` times and once more
with probability ``s - floor(s)`` (thinning below 1, duplication above), drawn from a generator
seeded by the site's fingerprint, the scale and the replication seed: each (site, scale, seed)
is its own reproducible draw, and equal sites give equal draws. A flow is expanded into its
vehicles first (evenly spaced, as SUMO spaces a flow with ``number``, ``period`` or
``vehsPerHour``), so that the trips the plants count are exactly the vehicles SUMO loads.

:func:`site_trips` gives the draw as :class:`~perimeter_dual.core.demand.Trips` (departures
relative to the start of the site's demand window; ``kind`` exogenous when a trip starts outside
the region), the form :func:`~perimeter_dual.core.demand.sample_trips` returns for any site.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np

from perimeter_dual.core.imported_site import ImportedSite

__all__ = ["SiteDemand", "draw_seed", "expanded_flow", "site_demand", "site_trips", "site_vehicle_ids"]

_COPIED = ("vType", "vTypeDistribution", "route", "routeDistribution")
#: OD classes of :data:`perimeter_dual.core.demand.OD_CLASSES`: 1 outside the region, 2 inside it.
_OD_CODE = {(False, False): 0, (False, True): 1, (True, False): 2, (True, True): 3}


def draw_seed(site: ImportedSite, scale: float, seed: int, stream: str) -> int:
    """A 64-bit seed for one stream of draws of (site, scale, seed); ValueError for a seed that is
    not a non-negative integer (``"1"``, ``1.5``, ``True`` or ``-1`` would each be a draw of its own,
    or the draw of another seed, in silence), as on the grid."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer; got {seed!r}")
    text = f"{site.fingerprint()}|{stream}|{float(scale)!r}|{int(seed)}"
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


@dataclass(frozen=True)
class SiteDemand:
    """One replication's vehicles: the XML elements SUMO reads (types and routes, then vehicles in
    departure order) and, per vehicle, its departure [s after the window's start], its OD class and
    ``source``, the index of the site's vehicle it copies (in the order the site's files list them,
    flows expanded: :func:`site_vehicle_ids`)."""

    shared: tuple[ET.Element, ...]
    vehicles: tuple[ET.Element, ...]
    depart_s: np.ndarray
    od_class: np.ndarray
    source: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@functools.lru_cache(maxsize=4)
def _read(site: ImportedSite) -> tuple[tuple[ET.Element, ...], tuple[ET.Element, ...], dict[str, list[str]]]:
    """The site's files once: shared elements, vehicle elements (flows expanded), named routes."""
    shared: list[ET.Element] = []
    vehicles: list[ET.Element] = []
    routes: dict[str, list[str]] = {}
    for path in site.demand_paths:
        for elem in ET.parse(path).getroot():
            if elem.tag in _COPIED:
                shared.append(elem)
                if elem.tag == "route" and elem.get("id"):
                    routes[elem.get("id", "")] = elem.get("edges", "").split()
            elif elem.tag in ("trip", "vehicle"):
                vehicles.append(elem)
            elif elem.tag == "flow":
                vehicles += expanded_flow(elem)
    return tuple(shared), tuple(vehicles), routes


def _flow_number(flow: ET.Element, where: str) -> tuple[float, float, int]:
    """A flow's begin [s], spacing [s] and vehicles (``number``, ``period`` or ``vehsPerHour``);
    ValueError naming the flow for a form the package does not read or a rate of zero."""
    try:
        begin = float(flow.get("begin", "0"))
        end = float(flow.get("end", str(begin + 3600.0)))
        if flow.get("number") is not None:
            n = int(float(flow.get("number", "0")))
            return begin, (end - begin) / n if n > 0 else 0.0, max(n, 0)
        if flow.get("period") is not None and not flow.get("period", "").startswith("exp("):
            period = float(flow.get("period", "0"))
        elif flow.get("vehsPerHour") is not None:
            rate = float(flow.get("vehsPerHour", "0"))
            period = 3600.0 / rate if rate > 0 else 0.0
        else:
            period = 0.0
    except ValueError:
        raise ValueError(f"{where}: begin, end, number, period and vehsPerHour must be numbers [s, veh/h]") from None
    if not (math.isfinite(begin) and math.isfinite(end) and end >= begin and math.isfinite(period) and period > 0):
        raise ValueError(
            f"{where}: the package reads flows with a finite begin <= end and a number, a period > 0 s or a "
            f"vehsPerHour > 0; got {dict(flow.attrib)}"
        )
    return begin, period, math.floor((end - begin) / period + 1e-9)


def expanded_flow(flow: ET.Element, where: str = "") -> list[ET.Element]:
    """A flow's vehicles, evenly spaced (one counting rule for the import and the plants)."""
    begin, period, n = _flow_number(flow, where or f"flow {flow.get('id')!r}")
    tag = "vehicle" if flow.find("route") is not None or flow.get("route") else "trip"
    out = []
    for k in range(n):
        vehicle = ET.Element(tag, {a: v for a, v in flow.attrib.items() if a not in _FLOW_ONLY})
        vehicle.set("id", f"{flow.get('id')}.{k}")
        vehicle.set("depart", f"{begin + k * period:.2f}")
        vehicle.extend(copy.deepcopy(list(flow)))
        out.append(vehicle)
    return out


_FLOW_ONLY = ("begin", "end", "number", "period", "vehsPerHour", "probability", "id")


def _ends(elem: ET.Element, routes: dict[str, list[str]]) -> tuple[str, str]:
    """A vehicle's first and last edge (its trip's from/to, else its route's)."""
    if elem.get("from"):
        return elem.get("from", ""), elem.get("to", "")
    inline = elem.find("route")
    edges = inline.get("edges", "").split() if inline is not None else routes.get(elem.get("route", ""), [])
    return (edges[0], edges[-1]) if edges else ("", "")


def site_demand(site: ImportedSite, scale: float, seed: int) -> SiteDemand:
    """The site's demand at ``scale`` for replication ``seed`` (see the module's docstring)."""
    if not (isinstance(scale, (int, float)) and not isinstance(scale, bool) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"a demand scale must be a finite number > 0; got {scale!r}")
    shared, originals, routes = _read(site)
    rng = np.random.default_rng(draw_seed(site, scale, seed, "demand"))
    whole, fraction = math.floor(scale), scale - math.floor(scale)
    keep = whole + (rng.random(len(originals)) < fraction)
    region = set(site.region_edges)
    begin, window_end = site.demand_window_s
    drawn: list[tuple[float, int, ET.Element, int, int]] = []
    for k, (elem, copies) in enumerate(zip(originals, keep)):
        if not begin <= float(elem.get("depart", "0")) <= window_end:  # outside the window: not the site's demand
            continue
        start, end = _ends(elem, routes)
        code = _OD_CODE[(start in region, end in region)]
        for j in range(int(copies)):
            vehicle = copy.deepcopy(elem)
            if j:
                vehicle.set("id", f"{elem.get('id')}.x{j}")
            drawn.append((float(elem.get("depart", "0")), len(drawn), vehicle, code, k))
    drawn.sort(key=lambda d: (d[0], d[1]))
    return SiteDemand(
        shared=shared,
        vehicles=tuple(d[2] for d in drawn),
        depart_s=np.array([d[0] - begin for d in drawn], dtype=float),
        od_class=np.array([d[3] for d in drawn], dtype=np.int8),
        source=np.array([d[4] for d in drawn], dtype=np.int64),
    )


def site_vehicle_ids(site: ImportedSite) -> tuple[str, ...]:
    """The ids of the site's vehicles (flows expanded), in the order :attr:`SiteDemand.source` indexes."""
    return tuple(elem.get("id", "") for elem in _read(site)[1])


def site_trips(site: ImportedSite, scale: float, seed: int):
    """The draw as :class:`~perimeter_dual.core.demand.Trips`: exogenous when a trip starts outside
    the region. ``origin`` and ``destination`` are -1: which gate a trip enters by is SUMO's
    routing, not the demand's."""
    from perimeter_dual.core.demand import ENDOGENOUS, EXOGENOUS, Trips

    demand = site_demand(site, scale, seed)
    inside_start = (demand.od_class == 2) | (demand.od_class == 3)
    n = len(demand.depart_s)
    return Trips(
        depart_s=demand.depart_s,
        kind=np.where(inside_start, ENDOGENOUS, EXOGENOUS).astype(np.int8),
        origin=np.full(n, -1, dtype=np.int32),
        destination=np.full(n, -1, dtype=np.int32),
    )
