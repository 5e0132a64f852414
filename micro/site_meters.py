"""Meters on an imported network: a traffic light across each metered gate, built by netconvert.

Each metered gate is split at :data:`~perimeter_dual.core.site.METER_POSITION` of its length
(``netconvert -s NET -e splits --tls.set``): the upstream piece keeps the gate's id, so trips
that start or end on it are unchanged, and holds the meter's queue (which spills back onto the
edges upstream, as a real queue does); the downstream piece is ``<gate>.meter``. The meter's
signal has one link per lane of the gate; lanes a car may not use (a sidewalk, a bike lane)
stay green. The network's own signals and programmes are kept as they are, but for the signal
programmes the site was imported with (``network import --signals``), merged in by netconvert:
each is then the programme its signal runs.

The metered network is cached by the site's fingerprint, the layout version and SUMO's version,
and written atomically, as :mod:`micro.network` does for the study grid.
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
_LAYOUT_VERSION = "2"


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


def _cache_key(site: ImportedSite) -> str:
    payload = {"site": site.fingerprint(), "layout": _LAYOUT_VERSION, "sumo": sumo_version(), "at": METER_POSITION}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _splits(site: ImportedSite) -> tuple[str, list[str]]:
    lines, meters = ["<edges>"], []
    for k, gate in enumerate(site.metered_gates):
        if gate.length_m < MIN_METER_GATE_M:
            raise ValueError(
                f"gate {gate.edge} is {gate.length_m:.1f} m long, under the {MIN_METER_GATE_M:g} m a meter needs; "
                "import the site again with it left open"
            )
        meters.append(f"pd_meter_{k}")
        lines.append(
            f'  <edge id="{gate.edge}"><split pos="{gate.length_m * METER_POSITION:.2f}" id="{meters[-1]}" '
            f'idBefore="{gate.edge}" idAfter="{gate.edge}{METER_SUFFIX}"/></edge>'
        )
    lines.append("</edges>")
    return "\n".join(lines) + "\n", meters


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
    return {"car_lanes": car_lanes, "counted_edges": sorted(region | region_internal_edges(net, region))}


def build_metered_network(site: ImportedSite, *, cache_dir: Path | None = None) -> MeteredNetwork:
    """The site's network with a meter on every metered gate (built once, then read from the cache)."""
    root = Path(cache_dir) if cache_dir is not None else cache_root()
    directory = root / f"site-{_cache_key(site)}"
    net_path = directory / "metered.net.xml"
    splits, meters = _splits(site)
    released = tuple(f"{g.edge}{METER_SUFFIX}" for g in site.metered_gates)
    if not (directory / "layout.json").is_file():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix="build-site-", dir=root))
        try:
            (tmp / "splits.edg.xml").write_text(splits)
            args = ["-s", str(site.network_path), "-e", "splits.edg.xml", "--tls.set", ",".join(meters)]
            if site.signal_paths:  # the site's programmes, merged into the network: each the one its signal runs
                args += ["-i", ",".join(str(p) for p in site.signal_paths)]
            run_tool("netconvert", [*args, "-o", "metered.net.xml", "--no-warnings", "true"], cwd=tmp)
            layout = _layout(tmp / "metered.net.xml", meters, set(site.region_edges))
            (tmp / "layout.json").write_text(json.dumps(layout))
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
    )


def meter_link_states(state: str, car_lanes: tuple[int, ...]) -> str:
    """A meter phase over the gate's car lanes (``state``, as :func:`micro.meters.meter_phases`
    writes it) as the signal's link states: a link of a lane cars may not use stays green."""
    return "".join("G" if lane < 0 else state[lane] for lane in car_lanes)
