"""A site imported from a user's SUMO network: the folder ``perimeter-dual network import`` writes.

:func:`load_site` reads ``site.json`` and checks it before anything uses it: its format, its
fingerprint (an edited region or gate list no longer matches), and the SHA-256 of the network
and demand files it was made from (a network changed since import is refused: import it again).
:class:`ImportedSite` then answers what every site answers — gates, the region's length and
storage, the gates' sides, a fingerprint — from the region's edges and the metered gates.

Nothing here runs SUMO; files inside an installed wheel (the RESCO scenarios of ``sumo-rl``) are
found by their path in the wheel, so a site folder moves between machines.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from perimeter_dual.core.site import METER_POSITION, VEHICLE_SPACING_AT_JAM_M

__all__ = [
    "MIN_METER_WEIGHT",
    "PACKAGE_SUMO_OPTIONS",
    "SITE_FILE",
    "ImportedSite",
    "SiteGate",
    "check_sumo_args",
    "document_sha256",
    "file_sha256",
    "load_site",
    "site_fingerprint",
]

#: The smallest weight a metered gate's rate bounds take, as a share of the mean gate's traffic (a
#: gate that carried almost nothing in the import's run still gets a usable meter).
MIN_METER_WEIGHT = 0.1
#: The file of a site folder that describes it.
SITE_FILE = "site.json"
_FORMAT, _FORMAT_VERSION = "perimeter-dual-site", 1
_KEYS = {
    "format",
    "format_version",
    "name",
    "network",
    "demand",
    "region",
    "gates",
    "metering",
    "perimeter_signals",
    "gate_run",
    "versions",
    "fingerprint",
    "document_sha256",
}
#: Keys a site file holds only where the import was given them (``signals``: the signal programmes
#: that replace the network's own).
_OPTIONAL_KEYS = {"signals", "sumo_args"}
#: SUMO options the package's runs set themselves (network, demand, window, seed, outputs, the step
#: and the teleport rule): a site's own SUMO options may not name them.
PACKAGE_SUMO_OPTIONS = frozenset(
    {
        "-c", "--configuration-file", "-n", "--net-file", "-r", "--route-files", "-a", "--additional-files",
        "-b", "--begin", "-e", "--end", "--seed", "--random", "--step-length", "--time-to-teleport",
        "--mesosim", "--tripinfo-output", "--vehroute-output", "--summary-output", "--statistic-output",
        "--edgedata-output", "--fcd-output", "--save-state.times", "--load-state",
    }
)  # fmt: skip


def check_sumo_args(args: Any) -> tuple[str, ...]:
    """A site's own SUMO options (e.g. routing and rerouting: ``--device.rerouting.probability 1``),
    checked: a list of strings, options starting with ``-``, none that the package sets itself
    (:data:`PACKAGE_SUMO_OPTIONS`); ValueError in one line."""
    if not isinstance(args, (list, tuple)) or not all(isinstance(a, str) and a for a in args):
        raise ValueError(f"--sumo-args must be SUMO options as strings; got {args!r}")
    if args and not args[0].startswith("-"):
        raise ValueError(f"--sumo-args must start with an option (-x or --name); got {args[0]!r}")
    taken = sorted({a.split("=", 1)[0] for a in args if a.startswith("-")} & PACKAGE_SUMO_OPTIONS)
    if taken:
        raise ValueError(
            f"--sumo-args {' '.join(taken)}: the package sets it in every run of a site; allowed: other SUMO options"
        )
    return tuple(args)


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def site_fingerprint(doc: dict[str, Any]) -> str:
    """A hash of what makes a site (hex, 16 chars): the network's and the demand's bytes, the
    region's edges, the metered gates and the signal programmes given. A calibration is made for
    one fingerprint."""
    identity = {
        "format_version": doc["format_version"],
        "network": doc["network"]["sha256"],
        "demand": sorted(doc["demand"]["sha256"]),
        "window_s": [doc["gate_run"]["begin_s"], doc["gate_run"]["end_s"]],
        "region": sorted(doc["region"]["edges"]),
        "metered": list(doc["metering"]["metered"]),
    }
    if "signals" in doc:  # absent from a site imported without them: its fingerprint stays what it was
        identity["signals"] = list(doc["signals"]["sha256"])
    if "sumo_args" in doc:
        identity["sumo_args"] = list(doc["sumo_args"])
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def document_sha256(doc: dict[str, Any]) -> str:
    """The SHA-256 of a site document's canonical JSON without its own ``document_sha256``: any
    edit of any field (a lane count, a length, a demand count) changes it."""
    body = {k: v for k, v in doc.items() if k != "document_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@dataclass(frozen=True)
class SiteGate:
    """One gate of an imported site (see :class:`micro.site_region.Gate`), with the vehicles the
    import's SUMO run sent through it and whether it is metered."""

    edge: str
    lanes: int
    length_m: float
    side: str
    signal: str
    vehicles: int
    metered: bool


@dataclass(frozen=True)
class ImportedSite:
    """A user's network, its region and its metered gates (gate order: ``site.json``'s)."""

    name: str
    directory: Path
    network_path: Path
    demand_paths: tuple[Path, ...]
    region_edges: tuple[str, ...]
    region_length_km: float
    region_lane_km: float
    gates: tuple[SiteGate, ...]
    demand_window_s: tuple[float, float]
    demand_vehicles: int
    demand_peak_per_15_min: int
    site_fingerprint: str
    signal_paths: tuple[Path, ...] = ()
    sumo_args: tuple[str, ...] = ()

    @property
    def demand_duration_s(self) -> float:
        """Length of the demand window [s] (departures may run a little past it)."""
        return self.demand_window_s[1] - self.demand_window_s[0]

    @property
    def metered_gates(self) -> tuple[SiteGate, ...]:
        return tuple(g for g in self.gates if g.metered)

    @property
    def n_feeders(self) -> int:
        """Metered gates (the controllers' action has one rate per metered gate)."""
        return len(self.metered_gates)

    @property
    def feeder_lanes(self) -> int:
        """The most car lanes of any metered gate."""
        return max(g.lanes for g in self.metered_gates)

    def feeder_sides(self) -> tuple[str, ...]:
        """The side of the region each metered gate enters from, in gate order."""
        return tuple(g.side for g in self.metered_gates)

    @property
    def meter_weights(self) -> tuple[float, ...]:
        """Each metered gate's share of the metered traffic, relative to the mean gate (mean 1): the
        vehicles the import's SUMO run sent through it, floored at :data:`MIN_METER_WEIGHT` of the
        mean gate's. A gate's rate bounds are the scenario's times its weight, and a total inflow is
        split by them: a gate that carries four times the mean traffic may pass four times the rate."""
        counts = [float(g.vehicles) for g in self.metered_gates]
        mean = sum(counts) / len(counts)
        if mean <= 0:
            return (1.0,) * len(counts)
        floored = [max(c, MIN_METER_WEIGHT * mean) for c in counts]
        scale = len(floored) / sum(floored)
        return tuple(c * scale for c in floored)

    @property
    def inner_link_length_km(self) -> float:
        """Total length of the region's edges [km] (denominator of its density)."""
        return self.region_length_km

    @property
    def inner_jam_density_veh_km(self) -> float:
        """Vehicles per km of the region's edges at jam [veh/km] (its mean car lanes x 1000 / jam spacing)."""
        return self.region_lane_km / self.region_length_km * 1000.0 / VEHICLE_SPACING_AT_JAM_M

    @property
    def region_storage_veh(self) -> float:
        """Vehicles the region's car lanes hold at jam [veh]."""
        return self.region_lane_km * 1000.0 / VEHICLE_SPACING_AT_JAM_M

    @property
    def feeder_link_length_km(self) -> float:
        """Total length of the metered gates [km]."""
        return sum(g.length_m for g in self.metered_gates) / 1000.0

    @property
    def feeder_storage_veh(self) -> float:
        """Vehicles a metered gate holds upstream of its meter at jam, on average over the gates [veh]."""
        gates = self.metered_gates
        return sum(METER_POSITION * g.length_m * g.lanes / VEHICLE_SPACING_AT_JAM_M for g in gates) / len(gates)

    def fingerprint(self) -> str:
        return self.site_fingerprint

    def to_dict(self) -> dict[str, Any]:
        """What a scenario records of its site: its kind, name, fingerprint and folder (the folder
        is where to find it again, not part of its identity; relative to the working folder where
        it lies under it, so that results committed with a repository find their site in any clone)."""
        try:
            folder = self.directory.relative_to(Path.cwd())
        except ValueError:
            folder = self.directory
        return {
            "kind": "imported",
            "name": self.name,
            "fingerprint": self.site_fingerprint,
            "directory": str(folder),
        }


def _locate(entry: dict[str, Any], what: str, folder: Path) -> Path:
    """The file a locator names: a path inside an installed wheel, or an absolute path."""
    if "package" in entry:
        try:
            root = Path(str(importlib.metadata.distribution(entry["package"]).locate_file("")))
        except importlib.metadata.PackageNotFoundError:
            raise ValueError(
                f"site {folder}: its {what} is in the {entry['package']} wheel, which is not installed"
            ) from None
        return root / entry["path"]
    return Path(entry["path"])


def _check_file(entry: dict[str, Any], sha256: str, what: str, folder: Path) -> Path:
    path = _locate(entry, what, folder)
    if not path.is_file():
        raise ValueError(f"site {folder}: its {what} {path} is missing")
    found = file_sha256(path)
    if found != sha256:
        raise ValueError(
            f"site {folder}: its {what} {path} changed since import (SHA-256 {found[:12]}..., the site was made for "
            f"{sha256[:12]}...); import it again"
        )
    return path


def _read_document(folder: Path) -> dict[str, Any]:
    path = folder / SITE_FILE
    if not path.is_file():
        raise ValueError(
            f"site {folder}: no {SITE_FILE} (a site folder is what `perimeter-dual network import` writes)"
        )
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"site {folder}: {SITE_FILE} is not JSON ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
        raise ValueError(f"site {folder}: {SITE_FILE} is not a site file (format must be {_FORMAT!r})")
    if doc.get("format_version") != _FORMAT_VERSION:
        raise ValueError(
            f"site {folder}: format_version {doc.get('format_version')!r}; this package reads {_FORMAT_VERSION}"
        )
    missing, unknown = sorted(_KEYS - set(doc)), sorted(set(doc) - _KEYS - _OPTIONAL_KEYS)
    if missing or unknown:
        raise ValueError(
            f"site {folder}: {SITE_FILE} lacks {missing} / has unknown {unknown}; allowed keys: {sorted(_KEYS)}"
        )
    if doc["document_sha256"] != document_sha256(doc) or site_fingerprint(doc) != doc["fingerprint"]:
        raise ValueError(
            f"site {folder}: {SITE_FILE} was edited since import (its content no longer gives its recorded "
            "SHA-256); import the network again"
        )
    return doc


def load_site(folder: Path | str) -> ImportedSite:
    """The site in ``folder``, checked (see the module's docstring); ValueError in one line."""
    folder = Path(folder).resolve()
    doc = _read_document(folder)
    try:
        return _site_of(doc, folder)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ValueError) and str(exc).startswith("site "):
            raise
        raise ValueError(
            f"site {folder}: {SITE_FILE} is not a site this package wrote ({exc!r}); import it again"
        ) from None


def _site_of(doc: dict[str, Any], folder: Path) -> ImportedSite:
    network = _check_file(doc["network"], doc["network"]["sha256"], "network", folder)
    demand = tuple(
        _check_file(entry, sha, "demand file", folder)
        for entry, sha in zip(doc["demand"]["files"], doc["demand"]["sha256"])
    )
    signals = doc.get("signals", {"files": [], "sha256": []})
    signal_paths = tuple(
        _check_file(entry, sha, "signal programme file", folder)
        for entry, sha in zip(signals["files"], signals["sha256"])
    )
    gates = tuple(
        SiteGate(
            edge=g["edge"],
            lanes=int(g["lanes"]),
            length_m=float(g["length_m"]),
            side=g["side"],
            signal=g["signal"],
            vehicles=int(g["vehicles"]),
            metered=bool(g["metered"]),
        )
        for g in doc["gates"]
    )
    if [g.edge for g in gates if g.metered] != list(doc["metering"]["metered"]):
        raise ValueError(f"site {folder}: its gates' metered flags disagree with metering.metered; import it again")
    return ImportedSite(
        name=str(doc["name"]),
        directory=folder,
        network_path=network,
        demand_paths=demand,
        region_edges=tuple(doc["region"]["edges"]),
        region_length_km=float(doc["region"]["length_km"]),
        region_lane_km=float(doc["region"]["lane_km"]),
        gates=gates,
        demand_window_s=(float(doc["gate_run"]["begin_s"]), float(doc["gate_run"]["end_s"])),
        demand_vehicles=int(doc["demand"]["vehicles_in_window"]),
        demand_peak_per_15_min=int(doc["demand"]["peak_vehicles_per_15_min"]),
        site_fingerprint=str(doc["fingerprint"]),
        signal_paths=signal_paths,
        sumo_args=check_sumo_args(doc.get("sumo_args", [])),
    )
