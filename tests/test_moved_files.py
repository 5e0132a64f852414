"""A moved folder or file reports nothing stale (issue 33, row 10): a run is read by the content
it was run with; a file rewritten in place still makes its runs stale."""

from __future__ import annotations

import json
import shutil

from macro.calibration_file import SHIPPED_CALIBRATION
from perimeter_dual.cli import main
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.experiments.compare import Profile, compare, load_comparison

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, demand_scale=0.25)
PROFILE = Profile("tiny", (1, 2), ())


def test_report_from_another_folder_or_after_a_move_tabulates_every_run(tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    (work / "cal").mkdir(parents=True)
    shutil.copy(SHIPPED_CALIBRATION, work / "cal" / "c.json")
    doc = json.loads((work / "cal" / "c.json").read_text())
    doc["scenario"], doc["network_fingerprint"] = SMALL.to_dict(), SMALL.site.fingerprint()
    (work / "cal" / "c.json").write_text(json.dumps(doc))
    monkeypatch.chdir(work)
    compare(
        "rel", scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE, calibration="cal/c.json"
    )
    monkeypatch.chdir(tmp_path)  # the relative path now names nothing
    stored = load_comparison(work / "rel")
    assert stored.left_out == 0 and len(stored.records) == 4
    assert any("no longer at the path they name" in n for n in stored.notes)
    assert main(["report", str(work / "rel")]) == 0
    capsys.readouterr()
    # the file moved away: the same
    monkeypatch.chdir(work)
    (work / "cal" / "c.json").rename(work / "c-moved.json")
    assert load_comparison("rel").left_out == 0
    # another content at the recorded path: stale, as before (every run's key holds its calibration)
    doc["region_model"]["trip_length_km"] = doc["region_model"]["trip_length_km"] * 1.1
    (work / "cal" / "c.json").write_text(json.dumps(doc))
    stored = load_comparison("rel")
    assert stored.left_out == 4 and any("stale" in n and "file_sha256.calibration" in n for n in stored.notes)
