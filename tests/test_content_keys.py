"""One calibration, one key (issue 33, row 11): a run is keyed by its calibration's content, never
by the name or path it was given, nor by the file's indentation."""

from __future__ import annotations

import json

from macro.calibration_file import SHIPPED_CALIBRATION
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.experiments.compare import Profile, compare
from perimeter_dual.experiments.factory import RunSpec

DEFAULT = Scenario()
SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, demand_scale=0.25)


def _key(calibration, scenario=DEFAULT):
    return RunSpec("macro", "pi", 1, scenario.to_dict(), calibration).key()


def test_the_default_however_named_or_indented_is_one_key(tmp_path):
    reindented = tmp_path / "shipped-reindented.json"
    reindented.write_text(json.dumps(json.loads(SHIPPED_CALIBRATION.read_text()), indent=1, sort_keys=True))
    keys = {_key(c) for c in (None, "default", "shipped", str(SHIPPED_CALIBRATION), str(reindented))}
    assert len(keys) == 1
    assert _key("placeholder") not in keys
    # on another network the default is the placeholder: the two names are one key there
    other = DEFAULT.replace(grid_blocks=2)
    assert _key(None, other) == _key("placeholder", other)


def test_another_file_is_keyed_by_its_content(tmp_path):
    doc = json.loads(SHIPPED_CALIBRATION.read_text())
    doc["region_model"]["trip_length_km"] *= 1.05
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    a.write_text(json.dumps(doc))
    b.write_text(json.dumps(doc, indent=4))
    doc["region_model"]["trip_length_km"] *= 1.05
    c.write_text(json.dumps(doc))
    assert _key(str(a)) == _key(str(b)) != _key(str(c))
    assert _key(str(a)) != _key(None)


def test_compare_does_not_rerun_the_default_under_another_name(tmp_path):
    profile = Profile("tiny", (1, 2), ())
    runs = {"scenario": DEFAULT.replace(demand_scale=0.25, demand_duration_s=1800.0, episode_cap_s=3600.0)}
    runs |= {"plants": ["macro"], "controllers": ["npc", "pi"], "profile": profile}
    assert compare(tmp_path, **runs)["simulated"] == 4
    assert compare(tmp_path, **runs, calibration="shipped")["simulated"] == 0
    assert compare(tmp_path, **runs, calibration=str(SHIPPED_CALIBRATION))["simulated"] == 0
