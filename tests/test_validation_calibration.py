"""Issue 33, rows 5 and 6: a calibration file is checked against its schema where it is read.

A ``true`` or a string where a number belongs, a NaN knot, a negative capacity or a file that
claims another network is refused at load with one line naming the file, the field, what was
found and what is allowed; the shipped calibration passes unchanged.
"""

from __future__ import annotations

import json
import math

import pytest

from macro.calibration_file import SHIPPED_CALIBRATION, read_calibration, resolve
from perimeter_dual.cli import main
from perimeter_dual.core import Scenario


def _shipped() -> dict:
    return json.loads(SHIPPED_CALIBRATION.read_text())


def _write(tmp_path, doc) -> str:
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(doc))  # json writes NaN as the NaN token, as a hand edit would
    return str(path)


def _set(doc: dict, dotted: str, value) -> dict:
    *parents, last = dotted.split(".")
    node = doc
    for name in parents:
        node = node[name]
    if "[" in last:
        name, index = last[:-1].split("[")
        node[name][int(index)] = value
    else:
        node[last] = value
    return doc


def test_the_shipped_calibration_passes_the_schema_unchanged():
    doc = read_calibration("shipped")
    assert doc["region_model"]["mfd"]["form"] == "piecewise"
    assert resolve("shipped", Scenario()).path == SHIPPED_CALIBRATION


@pytest.mark.parametrize(
    ("field", "value", "found", "allowed"),
    [
        ("region_model.mfd.accumulation_knots_veh[1]", True, "True", "a finite number >= 0"),
        ("region_model.mfd.accumulation_knots_veh[10]", "4711.17", "'4711.17'", "a finite number >= 0"),
        ("region_model.mfd.accumulation_knots_veh[3]", math.nan, "NaN", "a finite number >= 0"),
        ("region_model.mfd.accumulation_knots_veh[3]", 100.0, "100.0", "above the knot before it"),
        ("region_model.mfd.completion_knots_veh_h[2]", -5.0, "-5.0", "a finite number >= 0"),
        ("region_model.mfd.completion_knots_veh_h[2]", math.inf, "inf", "a finite number >= 0"),
        ("region_model.mfd.smoothing_veh", True, "True", "a finite number >= 0"),
        ("region_model.inner_receiving_onset_veh", True, "True", "a finite number > 0 or null"),
        ("region_model.entry_capacity_veh_h", -1.0, "-1.0", "a finite number > 0"),
        ("region_model.trip_length_km", "1.1", "'1.1'", "a finite number > 0"),
    ],
)
def test_a_bad_field_is_refused_at_load_naming_file_field_found_and_allowed(tmp_path, field, value, found, allowed):
    path = _write(tmp_path, _set(_shipped(), field, value))
    with pytest.raises(ValueError) as info:
        resolve(path, Scenario())
    message = str(info.value)
    assert "\n" not in message
    assert path in message and field in message and found in message and allowed in message, message


def test_a_nan_knot_is_refused_by_the_cli_in_one_line_naming_the_file(tmp_path, capsys):
    path = _write(tmp_path, _set(_shipped(), "region_model.mfd.accumulation_knots_veh[3]", math.nan))
    code = main(["evaluate", "--plant", "macro", "--controller", "pi", "--seeds", "1", "--calibration", path])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert path in err and "accumulation_knots_veh[3] is NaN" in err and "metering" not in err


def test_an_ensemble_member_is_checked_too(tmp_path):
    doc = _shipped()
    member = json.loads(json.dumps(doc["region_model"]))
    member["mfd"]["completion_knots_veh_h"][4] = False
    doc.update(format_version=3, ensemble=[{"region_model": member}])
    with pytest.raises(ValueError, match=r"ensemble\[0\]\.region_model\.mfd\.completion_knots_veh_h\[4\] is False"):
        resolve(_write(tmp_path, doc), Scenario())


def test_a_file_that_claims_another_network_than_its_scenario_is_refused(tmp_path):
    doc = _shipped()
    doc["scenario"]["grid_blocks"] = 4  # the scenario edited, the fingerprint kept
    with pytest.raises(ValueError, match="network_fingerprint is 'e6ccd27c48a0a04e', but the file's scenario"):
        read_calibration(_write(tmp_path, doc))


def test_unknown_and_missing_fields_are_named(tmp_path):
    doc = _shipped()
    doc["region_model"]["jam_acumulation_veh"] = doc["region_model"].pop("jam_accumulation_veh")
    with pytest.raises(ValueError, match=r"region_model has unknown field\(s\) \['jam_acumulation_veh'\]"):
        resolve(_write(tmp_path, doc), Scenario())
