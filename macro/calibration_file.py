"""Reading and writing the calibration file: the fitted region model of one network.

The file is JSON::

    {"format": "perimeter-dual-calibration", "format_version": 1,
     "network_fingerprint": "...", "scenario": {...},
     "region_model": {...RegionModel.to_dict()...},
     "fit": {...quality, held-out error...}, "versions": {...}}

A calibration holds for every scenario with the same network fingerprint (geometry and
signals; demand and control bounds may differ). Anything else is refused with a message that
says what is wrong: a corrupted or truncated file never becomes a wrong plant. Every region
model in the file (and the scenario it names, whose network fingerprint must be the file's) is
checked against the schema of :mod:`macro.calibration_schema` where the file is read: one line
naming the file, the field, what was found and what is allowed.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from macro.calibration_schema import check_region_model, check_scenario_fingerprint
from macro.ntm import RegionModel, default_region_model
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site_trips import OutsideFactor, SiteTripTable
from perimeter_dual.core.store import atomic_write_bytes

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_FORMAT_VERSION",
    "DEFAULT_CALIBRATION",
    "PLACEHOLDER",
    "ResolvedCalibration",
    "SiteTrips",
    "load_region_model",
    "placeholder_region_model",
    "read_calibration",
    "resolve",
    "write_calibration",
]

#: The default scenario's calibration, produced by `perimeter-dual calibrate --mode micro` and
#: shipped with the package (see README); ``--calibration shipped`` names it.
SHIPPED_CALIBRATION = Path(__file__).parent / "data" / "calibration_default.json"

#: The calibration everything uses when none is named (the CLI, ``compare``, ``train``, a
#: ``RunSpec`` whose calibration is None): the shipped one where it fits the scenario's
#: network, else the placeholder model.
DEFAULT_CALIBRATION = "default"
#: The uncalibrated placeholder model (:func:`macro.ntm.default_region_model`), by name.
PLACEHOLDER = "placeholder"
#: The calibrations given by name; anything else is a file's path.
CALIBRATION_NAMES = (DEFAULT_CALIBRATION, "shipped", PLACEHOLDER)

CALIBRATION_FORMAT = "perimeter-dual-calibration"
#: 2: the file holds the calibration's ``ensemble`` (region models refitted on bootstrap
#: resamples of the fitting seeds). A version-1 file is read as one without an ensemble.
#: 3: a region model may hold a ``hysteresis`` (its unloading branch, :class:`macro.ntm.Hysteresis`);
#: a version-1 or -2 file holds none and is read as it was written.
#: 4: a calibration of an imported site holds ``site_trips``: its trip table and outside factor
#: (:mod:`perimeter_dual.core.site_trips`); a grid's holds none, as before.
CALIBRATION_FORMAT_VERSION = 4
_READABLE_VERSIONS = (1, 2, 3, 4)


def write_calibration(
    path: str | Path,
    scenario: Scenario,
    model: RegionModel,
    *,
    fit: dict[str, Any],
    versions: dict[str, str],
    ensemble: list[dict[str, Any]] | None = None,
    site_trips: SiteTrips | None = None,
) -> Path:
    """Write a calibration file atomically (temporary file, then rename). ``ensemble``: one
    ``{"region_model": ..., ...}`` per member (:class:`calibration.ensemble.EnsembleMember`).
    ``site_trips``: an imported site's trip table and outside factor (required there)."""
    path = Path(path)
    if isinstance(scenario.site, ImportedSite) and site_trips is None:
        raise ValueError("a calibration of an imported site needs its site_trips (trip table and outside factor)")
    doc = {
        "format": CALIBRATION_FORMAT,
        "format_version": CALIBRATION_FORMAT_VERSION,
        "network_fingerprint": scenario.site.fingerprint(),
        "scenario": scenario.to_dict(),
        "region_model": model.to_dict(),
        "ensemble": list(ensemble or []),
        "fit": fit,
        "versions": versions,
    }
    if site_trips is not None:
        doc["site_trips"] = site_trips.to_dict()
    atomic_write_bytes(path, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode())
    return path


def calibration_path(name: str | Path) -> Path:
    """A calibration path; the name "shipped" is the calibration that ships with the package."""
    if str(name) == "shipped":
        if not SHIPPED_CALIBRATION.is_file():
            raise ValueError(f"this installation ships no calibration file ({SHIPPED_CALIBRATION} is missing)")
        return SHIPPED_CALIBRATION
    return Path(name)


def read_calibration(path: str | Path) -> dict[str, Any]:
    """Read and check a calibration file's structure; raises ValueError naming the problem."""
    path = calibration_path(path)
    text, sha256 = _read(path)
    return _check_document(text, sha256, path)


#: The fields a calibration file holds (:func:`write_calibration`'s; "ensemble" from version 2).
_TOP_LEVEL_FIELDS = (
    "format",
    "format_version",
    "network_fingerprint",
    "scenario",
    "region_model",
    "ensemble",
    "fit",
    "versions",
    "site_trips",
)


class _DuplicateKey(Exception):
    """A JSON object that names one key twice (``json`` would keep the last in silence)."""


def _refuse_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _check_document(text: str, sha256: str, path: Path | str = "") -> dict[str, Any]:
    where = f"calibration file {path}" if path else f"calibration (sha256 {sha256[:12]})"
    try:
        doc = json.loads(text, object_pairs_hook=_refuse_duplicate_keys)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not valid JSON (corrupted or truncated?): {exc}") from None
    except _DuplicateKey as exc:
        raise ValueError(
            f"{where}: the key {exc.args[0]!r} appears twice in one object; allowed: each key once"
        ) from None
    if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"{where}: 'format' must be {CALIBRATION_FORMAT!r}")
    unknown = sorted(set(doc) - set(_TOP_LEVEL_FIELDS))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; allowed: {list(_TOP_LEVEL_FIELDS)}")
    if doc.get("format_version") not in _READABLE_VERSIONS:
        raise ValueError(
            f"{where}: format_version {doc.get('format_version')!r} is not supported "
            f"(this package reads versions {list(_READABLE_VERSIONS)}); rerun `perimeter-dual calibrate`"
        )
    for key in ("network_fingerprint", "scenario", "region_model"):
        if key not in doc:
            raise ValueError(f"{where}: missing field {key!r}")
    if doc["format_version"] == 1:  # migrated: made before ensembles
        doc = {**doc, "ensemble": []}
    ensemble = doc.get("ensemble")
    if not isinstance(ensemble, list) or not all(isinstance(m, dict) and "region_model" in m for m in ensemble):
        raise ValueError(f"{where}: 'ensemble' must be a list of {{'region_model': ...}} objects")
    try:  # the schema: every field of every region model, and the network it was fitted on
        check_scenario_fingerprint(doc)
        check_region_model(doc["region_model"])
        for k, member in enumerate(ensemble):
            check_region_model(member["region_model"], f"ensemble[{k}].region_model")
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return doc


@dataclass(frozen=True)
class ResolvedCalibration:
    """A calibration resolved once: its name as given ("default", "shipped", "placeholder" or a
    path), the file it read (None: the placeholder), the SHA-256 of that file's bytes
    ("placeholder" for the placeholder model) and the region model."""

    name: str
    path: Path | None
    sha256: str
    model: RegionModel
    ensemble: tuple[RegionModel, ...] = ()
    site_trips: SiteTrips | None = None

    def ensemble_models(self) -> tuple[RegionModel, ...]:
        """The calibration's ensemble; ValueError saying how to get one when it has none."""
        if not self.ensemble:
            what = "the placeholder model" if self.path is None else f"calibration {self.path}"
            raise ValueError(
                f"{what} holds no ensemble of region models (made before ensembles, or with "
                "--ensemble-members 0); rerun `perimeter-dual calibrate` to train across one"
            )
        return self.ensemble


def resolve(name: str | Path | None, scenario: Scenario) -> ResolvedCalibration:
    """Resolve a calibration name for ``scenario`` (None: :data:`DEFAULT_CALIBRATION`).

    "default": the shipped calibration when it fits the scenario's network, else the
    placeholder; "shipped": the shipped file (refused on another network); "placeholder": the
    uncalibrated model; anything else is a calibration file's path. The file is read once and
    parsed once per content (its hash) in a process.
    """
    name = DEFAULT_CALIBRATION if name is None else str(name)
    if name == DEFAULT_CALIBRATION:
        fits = SHIPPED_CALIBRATION.is_file() and (
            _document(SHIPPED_CALIBRATION)["network_fingerprint"] == scenario.site.fingerprint()
        )
        name_to_load = "shipped" if fits else PLACEHOLDER
    else:
        name_to_load = name
    if name_to_load == PLACEHOLDER:
        model = placeholder_region_model(scenario)
        scaled = model != default_region_model()  # another site's placeholder keys apart from the study's
        return ResolvedCalibration(name, None, PLACEHOLDER + ("-site-scaled" if scaled else ""), model)
    path = calibration_path(name_to_load)
    text, sha256 = _read(path)
    doc = _document(path, text, sha256)
    model = _region_model(doc, path, scenario)
    trips = _site_trips(doc, path, scenario)
    return ResolvedCalibration(name, path, sha256, model, _ensemble(doc, path, scenario), trips)


#: The region storage the placeholder model was set for: the study's 5x5 grid, 20.4 km of
#: two-lane links at 7.5 m per vehicle [veh].
PLACEHOLDER_STORAGE_VEH = 5440.0
#: The lanes of the feeders its entry capacity is for.
PLACEHOLDER_FEEDER_LANES = 2


def placeholder_region_model(scenario: Scenario) -> RegionModel:
    """The uncalibrated placeholder (:func:`macro.ntm.default_region_model`, set for the study's
    grid) on the scenario's site: on another site its accumulations (critical, receiving onset,
    jam) and its trip completion scale with the site's region storage (production per lane-km
    kept; the trip length kept), and the feeders' entry capacity with their lanes. A first
    guess that keeps the model inside what the site's links hold; still not a calibration."""
    model = default_region_model()
    storage, lanes = scenario.site.region_storage_veh, scenario.site.feeder_lanes
    if storage == PLACEHOLDER_STORAGE_VEH and lanes == PLACEHOLDER_FEEDER_LANES:
        return model
    factor = storage / PLACEHOLDER_STORAGE_VEH
    return replace(
        model,
        mfd=model.mfd.scaled(factor, factor),
        jam_accumulation_veh=model.jam_accumulation_veh * factor,
        receiving_onset_veh=model.receiving_onset_veh * factor,
        entry_capacity_veh_h=model.entry_capacity_veh_h * lanes / PLACEHOLDER_FEEDER_LANES,
        provenance=(
            f"{model.provenance}; scaled to this site by its region storage ({storage:g} veh: x{factor:.4g}), "
            f"feeders of {lanes} lane(s)"
        ),
    )


def _read(path: Path) -> tuple[str, str]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"calibration file {path}: cannot be read ({exc.strerror})") from None
    try:
        return data.decode("utf-8"), hashlib.sha256(data).hexdigest()
    except UnicodeDecodeError:
        raise ValueError(f"calibration file {path}: not UTF-8 text (corrupted?)") from None


def _document(path: Path, text: str | None = None, sha256: str | None = None) -> dict[str, Any]:
    """The checked document of the calibration file at ``path`` (its text and hash when already read)."""
    if text is None or sha256 is None:
        text, sha256 = _read(path)
    try:
        return _parse(text, sha256)
    except ValueError:
        return _check_document(text, sha256, path)  # raises again, naming the file


@functools.lru_cache(maxsize=16)
def _parse(text: str, sha256: str) -> dict[str, Any]:
    """A calibration document checked for structure (cached by content: one parse per file version)."""
    return _check_document(text, sha256)


def load_region_model(path: str | Path, scenario: Scenario) -> RegionModel:
    """The region model of a calibration file, refused if it was fitted on another network."""
    return resolve(path, scenario).model


def _region_model(doc: dict[str, Any], path: Path, scenario: Scenario) -> RegionModel:
    if doc["network_fingerprint"] != scenario.site.fingerprint():
        raise ValueError(
            f"calibration file {path} was fitted on network {doc['network_fingerprint']} "
            f"({_describe(doc['scenario'])}), not on this scenario's network "
            f"{scenario.site.fingerprint()} ({_describe(scenario.to_dict())}); run `perimeter-dual calibrate`"
        )
    try:
        model = RegionModel.from_dict(doc["region_model"])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"calibration file {path}: invalid region_model: {exc}") from None
    _check_storage(model, "region_model", path, scenario)
    return model


@dataclass(frozen=True)
class SiteTrips:
    """What an imported site's calibration adds to its region model: how its trips meet the region
    (the trip table) and the factor on their outside times by demand scale."""

    table: SiteTripTable
    outside: OutsideFactor

    def to_dict(self) -> dict[str, Any]:
        return {"trip_table": self.table.to_dict(), "outside_factor": self.outside.to_dict()}

    @classmethod
    def from_dict(cls, data: Any) -> SiteTrips:
        if not isinstance(data, dict) or set(data) != {"trip_table", "outside_factor"}:
            raise ValueError("'site_trips' must be an object of trip_table and outside_factor")
        return cls(SiteTripTable.from_dict(data["trip_table"]), OutsideFactor.from_dict(data["outside_factor"]))


def _site_trips(doc: dict[str, Any], path: Path, scenario: Scenario) -> SiteTrips | None:
    """The file's site trips, checked against the scenario's site (None on the grid)."""
    imported = isinstance(scenario.site, ImportedSite)
    if doc.get("site_trips") is None:
        if imported:
            raise ValueError(
                f"calibration file {path}: holds no site_trips, so it is no calibration of an imported site"
            )
        return None
    if not imported:
        raise ValueError(f"calibration file {path}: holds site_trips (an imported site's); this scenario is the grid")
    try:
        trips = SiteTrips.from_dict(doc["site_trips"])
        trips.table.check_site(scenario.site, f"calibration file {path}")
    except ValueError as exc:
        message = str(exc)
        raise ValueError(
            message if message.startswith("calibration file") else f"calibration file {path}: {message}"
        ) from None
    return trips


def _ensemble(doc: dict[str, Any], path: Path, scenario: Scenario) -> tuple[RegionModel, ...]:
    members = []
    for k, member in enumerate(doc["ensemble"]):
        try:
            members.append(RegionModel.from_dict(member["region_model"]))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"calibration file {path}: ensemble member {k}: invalid region_model: {exc}") from None
        _check_storage(members[-1], f"ensemble[{k}].region_model", path, scenario)
    return tuple(members)


def _check_storage(model: RegionModel, field: str, path: Path, scenario: Scenario) -> None:
    """A jam accumulation the site's links cannot hold is no calibration of it (the plant would
    let more vehicles in than fit)."""
    site = scenario.site
    for name in ("jam_accumulation_veh", "inner_jam_accumulation_veh"):
        jam = getattr(model, name)
        if jam is not None and jam > site.region_storage_veh:
            raise ValueError(
                f"calibration file {path}: {field}.{name} is {jam:g} veh; allowed: at most the site's region "
                f"storage {site.region_storage_veh:g} veh ({site.inner_link_length_km:g} km of links at "
                f"{site.inner_jam_density_veh_km:g} veh/km)"
            )


def _describe(scenario: dict[str, Any]) -> str:
    site = scenario.get("site")
    if isinstance(site, dict):
        return f"imported site {site.get('name')!r}"
    keys = ("grid_blocks", "link_length_m", "lanes_per_link", "n_inner_od_points")
    return ", ".join(f"{k}={scenario.get(k)}" for k in keys)
