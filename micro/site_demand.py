"""The demand a user brings with their network: SUMO route or trip files, or a ``.sumocfg``.

What is read: ``<trip>``, ``<vehicle>`` (with an inline route or a route id), ``<flow>`` and
``<vType>``; persons and containers are counted and reported as unused. Every edge a trip or
route names must be in the network (else one line with the count and the first). Nothing
here runs SUMO or writes a file.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from micro.site_region import Network, not_xml
from perimeter_dual.core.imported_site import file_sha256
from perimeter_dual.core.site_demand import expanded_flow

__all__ = ["Demand", "read_demand", "read_sumocfg"]

_UNUSED = ("person", "personFlow", "container", "containerFlow")


@dataclass(frozen=True)
class SumoConfig:
    """What a ``.sumocfg`` names: its network, route files and time window [s] (None: not set)."""

    path: Path
    net: Path | None
    routes: tuple[Path, ...]
    begin_s: float | None
    end_s: float | None
    #: settings that change nothing the site's runs simulate (outputs, reports, GUI, TraCI, the
    #: seed: each run draws its own), not read; as ``<name value='...'>``
    ignored: tuple[str, ...] = ()


#: What network import reads of a .sumocfg (``scale`` only at 1, SUMO's default).
_READ = frozenset({"net-file", "n", "route-files", "r", "begin", "b", "end", "e", "scale"})
#: Sections whose settings change nothing a run simulates (each run draws its own seed).
_IDLE_SECTIONS = frozenset({"output", "report", "gui_only", "communication", "random_number"})
#: The same settings where a .sumocfg lists them outside their sections.
_IDLE_NAMES = frozenset(
    {"verbose", "print-options", "no-warnings", "W", "no-step-log", "step-log.period", "duration-log.disable",
     "duration-log.statistics", "log", "l", "message-log", "error-log", "xml-validation", "xml-validation.net",
     "xml-validation.routes", "remote-port", "num-clients", "seed", "random", "gui-settings-file", "start",
     "quit-on-end", "delay", "window-size", "window-pos", "precision", "precision.geo", "human-readable-time",
     "write-license", "output-prefix", "configuration-file", "c", "save-configuration", "save-template"}
)  # fmt: skip


def _settings(root: ET.Element) -> list[tuple[str, str, str]]:
    """(section, name, value) of every setting of a configuration (section "" where it stands alone)."""
    out = []
    for child in root:
        if child.get("value") is not None:
            out.append(("", child.tag, child.get("value", "")))
        for elem in child:
            if elem.get("value") is not None:
                out.append((child.tag, elem.tag, elem.get("value", "")))
    return out


def read_sumocfg(path: Path | str) -> SumoConfig:
    """The network, routes and begin/end of a SUMO configuration file (paths resolved against it)."""
    path = Path(path).resolve()
    if not path.is_file():
        raise ValueError(f"--sumocfg {path}: no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise not_xml("--sumocfg", path, exc) from None
    if root.tag not in ("configuration", "sumoConfiguration"):
        raise ValueError(
            f"--sumocfg {path}: its root element is <{root.tag}>, a SUMO configuration's is <configuration>"
        )

    def value(*names: str) -> str | None:
        for name in names:
            for elem in root.iter(name):
                if elem.get("value") is not None:
                    return elem.get("value")
        return None

    def seconds(*names: str) -> float | None:
        text = value(*names)
        try:
            return None if text is None else _finite(text)
        except ValueError:
            raise ValueError(
                f"--sumocfg {path}: <{names[0]} value={text!r}>; allowed: a finite number of seconds"
            ) from None

    scale = value("scale")
    if scale is not None and _number_or_none(scale) != 1.0:  # SUMO's default scale, 1, changes nothing
        raise ValueError(
            f"--sumocfg {path}: <scale value={scale!r}> is not read by network import; "
            "remove it and give the scale to the runs as --demand-scale"
        )
    unread, idle = [], []
    for section, name, text in _settings(root):
        if name in _READ:
            continue
        idle_setting = section in _IDLE_SECTIONS or name in _IDLE_NAMES or "output" in name
        (idle if idle_setting else unread).append(f"<{name} value={text!r}>")
    if unread:
        raise ValueError(
            f"--sumocfg {path}: {', '.join(unread)} not carried over by network import (it reads the network, the "
            "route files, begin and end); give SUMO options with --sumo-args and signal programmes with --signals, "
            "or remove them"
        )
    net = value("net-file", "n")
    routes = value("route-files", "r") or ""
    return SumoConfig(
        path=path,
        net=(path.parent / net).resolve() if net else None,
        routes=tuple((path.parent / r.strip()).resolve() for r in routes.split(",") if r.strip()),
        begin_s=seconds("begin", "b"),
        end_s=seconds("end", "e"),
        ignored=tuple(idle),
    )


def _finite(text: str) -> float:
    number = float(text)
    if not math.isfinite(number):
        raise ValueError(text)
    return number


def _number_or_none(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


@dataclass
class Demand:
    """The trips of one or more route files, as read (before SUMO routes them).

    ``departs_s``: departure time of every vehicle a file defines (a flow's expanded); ``kinds``:
    vehicles per element kind; ``vtypes``: vehicle types by class; ``unused``: persons and
    containers (not simulated by the package's plants).
    """

    files: tuple[Path, ...]
    sha256: tuple[str, ...]
    departs_s: list[float] = field(default_factory=list)
    kinds: Counter = field(default_factory=Counter)
    vtypes: dict[str, str] = field(default_factory=dict)
    unused: Counter = field(default_factory=Counter)

    @property
    def n_vehicles(self) -> int:
        return len(self.departs_s)

    def in_window(self, begin_s: float, end_s: float) -> tuple[int, int]:
        """Vehicles departing in [begin, end], and the most in any 15 minutes of it (from begin)."""
        departs = [d for d in self.departs_s if begin_s <= d <= end_s]
        bins = Counter(int((d - begin_s) // 900.0) for d in departs)
        return len(departs), max(bins.values(), default=0)

    def to_dict(self) -> dict[str, Any]:
        classes = Counter(self.vtypes.values())
        return {
            "files": [str(f) for f in self.files],
            "sha256": list(self.sha256),
            "vehicles": self.n_vehicles,
            "by_element": dict(sorted(self.kinds.items())),
            "first_depart_s": min(self.departs_s) if self.departs_s else None,
            "last_depart_s": max(self.departs_s) if self.departs_s else None,
            "vehicle_types": len(self.vtypes),
            "vehicle_types_by_class": dict(sorted(classes.items())),
            "unused": dict(sorted(self.unused.items())),
        }


def read_demand(files: list[Path], network: Network) -> Demand:
    """The demand of ``files``; ValueError for a missing file, a file that is not a route file,
    no vehicle at all, or trips and routes naming edges the network lacks."""
    paths = tuple(Path(f).resolve() for f in files)
    for p in paths:
        if not p.is_file():
            raise ValueError(f"--routes {p}: no such file")
    demand = Demand(files=paths, sha256=tuple(file_sha256(p) for p in paths))
    missing: list[str] = []
    routes: dict[str, list[str]] = {}
    for p in paths:
        _read_file(p, network, demand, routes, missing)
    if missing:
        raise ValueError(
            f"the demand names {len(missing)} edge(s) the network {network.path.name} lacks (first: {missing[0]}); "
            "a demand must be made for this network"
        )
    if not demand.departs_s:
        raise ValueError(f"the demand {', '.join(p.name for p in paths)} holds no vehicle, trip or flow")
    return demand


def _read_file(path: Path, network: Network, demand: Demand, routes: dict[str, list[str]], missing: list[str]) -> None:
    try:
        events = ET.iterparse(path, events=("start", "end"))
        _, root = next(events)
        if root.tag not in ("routes", "additional"):
            raise ValueError(f"--routes {path}: its root element is <{root.tag}>, a route file's is <routes>")
        for event, elem in events:
            if event == "end":
                _read_element(elem, path, network, demand, routes, missing)
                if elem.tag in ("trip", "vehicle", "flow", "person"):
                    elem.clear()
    except ET.ParseError as exc:
        raise not_xml("--routes", path, exc) from None


def _check_edges(edges: list[str], where: str, network: Network, missing: list[str]) -> None:
    for e in edges:
        if e and not network.net.hasEdge(e):
            missing.append(f"{where} names {e!r}")


def _read_element(
    elem: ET.Element, path: Path, network: Network, demand: Demand, routes: dict[str, list[str]], missing: list[str]
) -> None:
    tag = elem.tag
    if tag == "vType":
        demand.vtypes[elem.get("id", "")] = elem.get("vClass", "passenger")
    elif tag == "route" and elem.get("id"):
        routes[elem.get("id", "")] = elem.get("edges", "").split()
        _check_edges(routes[elem.get("id", "")], f"route {elem.get('id')!r} in {path.name}", network, missing)
    elif tag in ("trip", "vehicle"):
        where = f"{tag} {elem.get('id')!r} in {path.name}"
        _check_edges([elem.get("from", ""), elem.get("to", ""), *elem.get("via", "").split()], where, network, missing)
        inline = elem.find("route")
        if inline is not None:
            _check_edges(inline.get("edges", "").split(), where, network, missing)
        demand.departs_s.append(_depart(elem.get("depart", "0"), where))
        demand.kinds[tag] += 1
    elif tag == "flow":
        where = f"flow {elem.get('id')!r} in {path.name}"
        _check_edges([elem.get("from", ""), elem.get("to", ""), *elem.get("via", "").split()], where, network, missing)
        departs = [float(v.get("depart", "0")) for v in expanded_flow(elem, where)]
        demand.departs_s += departs
        demand.kinds["flow"] += len(departs)
    elif tag in _UNUSED:
        demand.unused[tag] += 1


def _depart(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ValueError(f"{where}: depart={text!r}; the package reads finite numeric departure times [s]")
    return value
