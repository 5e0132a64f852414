"""Reading and writing the calibration file: the fitted region model of one network.

The file is JSON::

    {"format": "perimeter-dual-calibration", "format_version": 1,
     "network_fingerprint": "...", "scenario": {...},
     "region_model": {...RegionModel.to_dict()...},
     "fit": {...quality, held-out error...}, "versions": {...}}

A calibration holds for every scenario with the same network fingerprint (geometry and
signals; demand and control bounds may differ). Anything else is refused with a message that
says what is wrong: a corrupted or truncated file never becomes a wrong plant.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from macro.ntm import RegionModel
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import atomic_write_bytes

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_FORMAT_VERSION",
    "load_region_model",
    "read_calibration",
    "write_calibration",
]

#: The default scenario's calibration, produced by `perimeter-dual calibrate --mode micro` and
#: shipped with the package (see README); ``--calibration shipped`` names it.
SHIPPED_CALIBRATION = Path(__file__).parent / "data" / "calibration_default.json"

CALIBRATION_FORMAT = "perimeter-dual-calibration"
CALIBRATION_FORMAT_VERSION = 1


def write_calibration(
    path: str | Path,
    scenario: Scenario,
    model: RegionModel,
    *,
    fit: dict[str, Any],
    versions: dict[str, str],
) -> Path:
    """Write a calibration file atomically (temporary file, then rename)."""
    path = Path(path)
    doc = {
        "format": CALIBRATION_FORMAT,
        "format_version": CALIBRATION_FORMAT_VERSION,
        "network_fingerprint": scenario.network_fingerprint(),
        "scenario": scenario.to_dict(),
        "region_model": model.to_dict(),
        "fit": fit,
        "versions": versions,
    }
    atomic_write_bytes(path, (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode())
    return path


def resolve_calibration(name: str | Path) -> Path:
    """A calibration path; the name "shipped" is the calibration that ships with the package."""
    if str(name) == "shipped":
        if not SHIPPED_CALIBRATION.is_file():
            raise ValueError(f"this installation ships no calibration file ({SHIPPED_CALIBRATION} is missing)")
        return SHIPPED_CALIBRATION
    return Path(name)


def read_calibration(path: str | Path) -> dict[str, Any]:
    """Read and check a calibration file's structure; raises ValueError naming the problem."""
    path = resolve_calibration(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"calibration file {path}: cannot be read ({exc.strerror})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"calibration file {path}: not valid JSON (corrupted or truncated?): {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"calibration file {path}: 'format' must be {CALIBRATION_FORMAT!r}")
    if doc.get("format_version") != CALIBRATION_FORMAT_VERSION:
        raise ValueError(
            f"calibration file {path}: format_version {doc.get('format_version')!r} is not supported "
            f"(this package reads version {CALIBRATION_FORMAT_VERSION})"
        )
    for key in ("network_fingerprint", "scenario", "region_model"):
        if key not in doc:
            raise ValueError(f"calibration file {path}: missing field {key!r}")
    return doc


def load_region_model(path: str | Path, scenario: Scenario) -> RegionModel:
    """The region model of a calibration file, refused if it was fitted on another network."""
    doc = read_calibration(path)
    if doc["network_fingerprint"] != scenario.network_fingerprint():
        raise ValueError(
            f"calibration file {path} was fitted on network {doc['network_fingerprint']} "
            f"({_describe(doc['scenario'])}), not on this scenario's network "
            f"{scenario.network_fingerprint()} ({_describe(scenario.to_dict())}); run `perimeter-dual calibrate`"
        )
    try:
        return RegionModel.from_dict(doc["region_model"])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"calibration file {path}: invalid region_model: {exc}") from None


def _describe(scenario: dict[str, Any]) -> str:
    keys = ("grid_blocks", "link_length_m", "lanes_per_link", "n_inner_od_points")
    return ", ".join(f"{k}={scenario.get(k)}" for k in keys)
