"""The calibration file's schema: every field of a region model checked where the file is read.

A region model's numbers reach the plant, the MPC and the PI set-point: a ``true`` where a
number belongs, a string ``"4711.17"``, a NaN knot or a negative capacity must never become a
plant. :func:`check_region_model` walks a region model's JSON object and raises a ValueError
naming the field (with its index), what was found and what is allowed; the caller adds the
file. The dataclasses (:class:`macro.ntm.RegionModel`, the MFD forms, :class:`macro.ntm.Hysteresis`)
check the relations between fields (onset below jam, branches that do not overlap) once the
types and ranges here hold.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["check_region_model", "check_scenario_fingerprint"]

#: A field's rule: (lower bound, lower bound included, optional, may be null).
_Rule = tuple[float | None, bool, bool, bool]

_ANY: _Rule = (None, False, False, False)
_POSITIVE: _Rule = (0.0, False, False, False)
_NON_NEGATIVE: _Rule = (0.0, True, False, False)

#: The region model's numeric fields (besides ``mfd`` and ``hysteresis``).
_REGION_FIELDS: dict[str, _Rule] = {
    "trip_length_km": _POSITIVE,
    "jam_accumulation_veh": _POSITIVE,
    "receiving_onset_veh": _POSITIVE,
    "entry_capacity_veh_h": _POSITIVE,
    "inner_entry_capacity_veh_h": (0.0, False, True, False),
    "inner_receiving_onset_veh": (0.0, False, True, True),
    "inner_jam_accumulation_veh": (0.0, False, True, True),
}
#: Each MFD form's scalar fields (the piecewise form's knots are checked apart).
_MFD_FIELDS: dict[str, dict[str, _Rule]] = {
    "cubic": {"a1": _POSITIVE, "a2": _ANY, "a3": _ANY, "floor_veh_h": (0.0, True, True, False)},
    "trapezoid": {
        "free_flow_slope_per_h": _POSITIVE,
        "capacity": _POSITIVE,
        "jam_accumulation_veh": _POSITIVE,
        "congested_slope_per_h": _POSITIVE,
        "smoothing_veh_h": (0.0, False, True, False),
        "floor_veh_h": (0.0, True, True, False),
    },
    "piecewise": {"smoothing_veh": (0.0, True, True, False)},
}
_KNOTS = ("accumulation_knots_veh", "completion_knots_veh_h")
_HYSTERESIS_FIELDS: dict[str, _Rule] = {
    "shallow_gain": (-1.0, False, False, False),
    "deep_loss": _ANY,
    "shallow_peak_veh": _POSITIVE,
    "deep_peak_veh": _POSITIVE,
    "width_veh": (0.0, False, True, False),
    "memory_s": (0.0, False, True, True),
}


def _allowed(rule: _Rule) -> str:
    low, included, _, nullable = rule
    text = "a finite number" if low is None else f"a finite number {'>=' if included else '>'} {low:g}"
    return f"{text} or null" if nullable else text


def _refuse(path: str, found: Any, allowed: str) -> None:
    shown = "NaN" if isinstance(found, float) and math.isnan(found) else repr(found)
    raise ValueError(f"{path} is {shown}; allowed: {allowed}")


def _is_number(value: Any) -> bool:
    """A real, finite JSON number: not a bool, not a string, not NaN or infinite."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_number(path: str, value: Any, rule: _Rule) -> None:
    low, included, _, nullable = rule
    if value is None and nullable:
        return
    if not _is_number(value) or (low is not None and (value < low or (value == low and not included))):
        _refuse(path, value, _allowed(rule))


def _check_fields(path: str, doc: dict[str, Any], rules: dict[str, _Rule], others: tuple[str, ...]) -> None:
    """``doc``'s fields against ``rules``: required ones present, no unknown ones, each in range."""
    unknown = sorted(set(doc) - set(rules) - set(others))
    if unknown:
        raise ValueError(f"{path} has unknown field(s) {unknown}; allowed: {sorted([*rules, *others])}")
    for name, rule in rules.items():
        if name in doc:
            _check_number(f"{path}.{name}", doc[name], rule)
        elif not rule[2]:
            raise ValueError(f"{path}.{name} is missing; allowed: {_allowed(rule)}")


def _check_knots(path: str, mfd: dict[str, Any]) -> None:
    """The piecewise MFD's knots: as many N as G, >= 2 finite numbers from (0, 0), N increasing strictly, G >= 0."""
    lists = {}
    for name in _KNOTS:
        values = mfd.get(name)
        if not isinstance(values, list) or len(values) < 2:
            _refuse(f"{path}.{name}", values, "a list of at least 2 finite numbers, starting at 0")
        for i, v in enumerate(values):
            _check_number(f"{path}.{name}[{i}]", v, _NON_NEGATIVE)
        if values[0] != 0:
            _refuse(f"{path}.{name}[0]", values[0], "0 (the curve starts at the origin)")
        lists[name] = values
    knots, completion = (lists[name] for name in _KNOTS)
    if len(knots) != len(completion):
        raise ValueError(
            f"{path}: {len(knots)} accumulation knots and {len(completion)} completion knots; allowed: as many of each"
        )
    for i in range(1, len(knots)):
        if not knots[i] > knots[i - 1]:
            _refuse(f"{path}.{_KNOTS[0]}[{i}]", knots[i], f"a number above the knot before it ({knots[i - 1]!r})")


def _check_mfd(path: str, mfd: Any) -> None:
    if not isinstance(mfd, dict):
        _refuse(path, mfd, f"an object with a 'form' of {sorted(_MFD_FIELDS)}")
    form = mfd.get("form")
    if not isinstance(form, str) or form not in _MFD_FIELDS:
        _refuse(f"{path}.form", form, f"one of {sorted(_MFD_FIELDS)}")
    others = ("form", *_KNOTS) if form == "piecewise" else ("form",)
    _check_fields(path, mfd, _MFD_FIELDS[form], others)
    if form == "piecewise":
        _check_knots(path, mfd)


def check_region_model(doc: Any, path: str = "region_model") -> None:
    """Check a region model's JSON object field by field; ValueError naming the first field
    (``path`` and its own dotted name, with indices) that is missing, unknown, not a real finite
    number (a bool or a string is none) or out of range."""
    if not isinstance(doc, dict):
        _refuse(path, doc, "an object (a region model)")
    _check_fields(path, doc, _REGION_FIELDS, ("mfd", "provenance", "hysteresis"))
    if "mfd" not in doc:
        raise ValueError(f"{path}.mfd is missing; allowed: an MFD object")
    _check_mfd(f"{path}.mfd", doc["mfd"])
    if "provenance" in doc and not isinstance(doc["provenance"], str):
        _refuse(f"{path}.provenance", doc["provenance"], "a string")
    hysteresis = doc.get("hysteresis")
    if hysteresis is not None:
        if not isinstance(hysteresis, dict):
            _refuse(f"{path}.hysteresis", hysteresis, "an object or null")
        _check_fields(f"{path}.hysteresis", hysteresis, _HYSTERESIS_FIELDS, ())


def check_scenario_fingerprint(doc: dict[str, Any]) -> None:
    """The file's ``scenario`` is a valid scenario whose network fingerprint is the file's
    ``network_fingerprint`` (a file edited to claim another network is refused)."""
    from perimeter_dual.core.scenario import Scenario

    fingerprint = doc["network_fingerprint"]
    if not isinstance(fingerprint, str):
        _refuse("network_fingerprint", fingerprint, "a string (the scenario's network fingerprint)")
    site = doc["scenario"].get("site") if isinstance(doc["scenario"], dict) else None
    if isinstance(site, dict):  # an imported site: named by its fingerprint (its folder may have moved)
        if site.get("fingerprint") != fingerprint:
            raise ValueError(
                f"network_fingerprint is {fingerprint!r}, but the file's scenario names site fingerprint "
                f"{site.get('fingerprint')!r}; allowed: the fingerprint of the site it was fitted on"
            )
        return
    try:
        scenario = Scenario.from_dict(doc["scenario"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"scenario: {exc}") from None
    if scenario.site.fingerprint() != fingerprint:
        raise ValueError(
            f"network_fingerprint is {fingerprint!r}, but the file's scenario has network fingerprint "
            f"{scenario.site.fingerprint()!r}; allowed: the fingerprint of the scenario it was fitted on"
        )
