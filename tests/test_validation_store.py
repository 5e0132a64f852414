"""Issue 33, rows 7-9: a store that checks what it reads, and a manifest of the right shape.

A run file whose record no longer matches what the file claims (its key, its spec's seed,
controller and scenario, the record's SHA-256 as written; or, where the SHA-256 was rewritten
with the edit, a TTS that is not inside + outside), or that has no SHA-256 at all (the second
probe, row 1), is named and rerun by ``compare``, left out by ``report``, never tabulated. A
damaged store (a run file that is a folder, ``runs/`` that is a file, a NaN or null TTS beside
"completed", a manifest run without its key) and a manifest of the wrong shape are one line,
never a traceback.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from perimeter_dual.cli import main
from perimeter_dual.core import Scenario
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import record_sha256
from perimeter_dual.experiments.compare import Profile, compare, load_comparison

ROOT = Path(__file__).resolve().parents[1]
SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)
PROFILE = Profile("test", macro_seeds=(1, 2, 3), sumo_seeds=())


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """A comparison folder of npc and pi on macro seeds 1-3, as compare writes it."""
    out = tmp_path_factory.mktemp("stored") / "cmp"
    compare(out, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE)
    return out


@pytest.fixture
def folder(stored, tmp_path):
    copy = tmp_path / "cmp"
    shutil.copytree(stored, copy)
    return copy


def _pi_seed_2(folder):
    """The run file of pi on seed 2 and its document."""
    for path in sorted((folder / "store" / "runs").glob("*.json")):
        doc = json.loads(path.read_text())
        if doc["record"]["controller"] == "pi" and doc["record"]["seed"] == 2:
            return path, doc
    raise AssertionError("no pi seed 2 run")


def _edit(folder, field, value, *, sha="stale"):
    """Edit pi seed 2's record; its SHA-256 left ``"stale"``, taken out (``"none"``) or ``"rewritten"``."""
    path, doc = _pi_seed_2(folder)
    doc["record"][field] = value
    if sha == "none":
        doc.pop("record_sha256")
    elif sha == "rewritten":
        doc["record_sha256"] = record_sha256(doc["record"])
    path.write_text(json.dumps(doc))
    return path


def _report(folder, capsys):
    capsys.readouterr()
    code = main(["report", str(folder)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    ("field", "value", "sha", "why"),
    [
        ("seed", 7, "stale", "record.seed is 7 but its spec says 2"),
        ("controller", "npc", "stale", "record.controller is 'npc' but its spec says 'pi'"),
        ("tts_h", 1.0, "stale", "record_sha256 differs"),
        ("tts_h", 1.0, "none", "the record has no record_sha256, so it cannot be trusted"),
        ("seed", 7, "rewritten", "record.seed is 7 but its spec says 2"),
        ("tts_h", 1.0, "rewritten", "tts_h is 1.0, not tts_inside_h + tts_outside_h"),
        ("tts_h", None, "rewritten", "tts_h is null/NaN; a completed episode has a finite TTS"),
        ("key", "0" * 20, "rewritten", "record.key is '00000000000000000000', not the file's key"),
    ],
)
def test_a_run_file_edited_by_hand_is_named_and_left_out_never_tabulated(folder, capsys, field, value, sha, why):
    path = _edit(folder, field, value, sha=sha)
    capsys.readouterr()
    stored = load_comparison(folder)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and path.name in err and why in err, err
    assert stored.left_out == 1 and "1 run(s) missing or unreadable, left out" in stored.notes[-1]
    assert "macro/pi/seed 2" in stored.notes[-1]
    assert len(stored.records) == 5 and not any(r.controller == "pi" and r.seed == 2 for r in stored.records)


def test_report_names_an_edited_run_and_exits_1(folder, capsys):
    path = _edit(folder, "seed", 7)
    code, out, err = _report(folder, capsys)
    assert code == 1 and f"{path}: record.seed is 7 but its spec says 2" in err
    assert "1 run(s) missing or unreadable, left out" in out and "| - |" in out  # pi seed 2: no TTS shown


def test_compare_runs_an_edited_run_again_and_replaces_its_file(folder, capsys):
    path = _edit(folder, "tts_h", 1.0)
    before = {r.key: r.tts_h for r in load_comparison(folder).records}
    capsys.readouterr()
    result = compare(folder, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE)
    assert result["simulated"] == 1 and "runs again" in capsys.readouterr().err
    pi2 = [r for r in result["records"] if r.controller == "pi" and r.seed == 2]
    assert pi2[0].tts_h > 1000 and json.loads(path.read_text())["record"]["tts_h"] == pi2[0].tts_h
    assert all(before[r.key] == r.tts_h for r in result["records"] if r.key in before)


def test_a_run_file_that_is_a_folder_is_one_line(folder, capsys):
    path, _ = _pi_seed_2(folder)
    path.unlink()
    path.mkdir()
    code, _, err = _report(folder, capsys)
    assert code == 2 and err.count("\n") == 1 and f"{path}: a folder where the run file belongs" in err
    with pytest.raises(ValueError, match="a folder where the run file belongs"):
        compare(folder, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE)
    assert path.is_dir()  # nothing deleted


def test_a_store_whose_runs_is_a_file_is_one_line(folder, capsys):
    runs = folder / "store" / "runs"
    shutil.rmtree(runs)
    runs.write_text("not a folder")
    code, _, err = _report(folder, capsys)
    assert code == 2 and err.count("\n") == 1 and f"{runs}: a file where the results store's folder belongs" in err
    with pytest.raises(ValueError, match="a file where the results store's folder belongs"):
        compare(folder, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE)


@pytest.mark.parametrize("value", [None, float("nan")])
def test_a_completed_record_without_a_finite_tts_is_refused(value):
    doc = {"plant": "macro", "controller": "pi", "seed": 1, "status": "completed", "tts_h": value}
    with pytest.raises(ValueError, match="tts_h is null/NaN; a completed episode has a finite TTS"):
        EpisodeRecord.from_json(doc)
    assert EpisodeRecord.from_json({**doc, "status": "failed"}).status == "failed"


def _manifest(folder, edit):
    path = folder / "manifest.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


PLANT_NAMES = "a list of distinct names from ['macro', 'micro', 'meso']"


@pytest.mark.parametrize(
    ("edit", "why"),
    [
        (lambda m: m["runs"][0].pop("key"), "runs[0] is ['spec']; allowed: an object with a 'key'"),
        (lambda m: m.update(controllers="pi"), "controllers is 'pi'; allowed: a list of distinct names"),
        (lambda m: m.update(plants="macro"), f"plants is 'macro'; allowed: {PLANT_NAMES}, at least one"),
        (lambda m: m.update(plants=[]), f"plants is []; allowed: {PLANT_NAMES}, at least one"),
        (lambda m: m.update(runs=[]), "runs is []; allowed: a non-empty list"),
        (lambda m: m["controllers"].append("foo"), "controllers[2] is 'foo'"),
        (lambda m: m["controllers"].append("mpc"), "mpc on macro has no run for seed(s) [1, 2, 3]"),
        (lambda m: m["runs"].pop(0), "has no run for seed(s) [1] that the other controllers have"),
        (lambda m: m.update(plants=["micro"]), "runs[0].spec.plant is 'macro'; allowed: one of the manifest's plants"),
        (lambda m: m.update(state_designs=["7d"]), "state_designs[0] is '7d'"),
        (lambda m: m.update(runs={}), "runs is 'dict'"),
        # the second probe, row 5: a profile is its seeds, not a free name
        (lambda m: m.pop("profile_seeds"), "missing field(s) ['profile_seeds']"),
        (lambda m: m.update(profile="quick"), "profile_seeds.macro is [1, 2, 3]; allowed: the 'quick' profile's macro"),
        (lambda m: m["profile_seeds"].update(macro=[1, 2]), "runs[2].spec.seed is 3; allowed: one of the profile's"),
        (lambda m: m["profile_seeds"]["macro"].append(4), "no run on macro has seed(s) [4] of profile_seeds.macro"),
        (lambda m: m["profile_seeds"].update(micro=[1]), "profile_seeds is ['macro', 'micro']; allowed: an object"),
        (lambda m: m["profile_seeds"].update(macro=[1, 1]), "profile_seeds.macro is [1, 1]; allowed: a non-empty"),
    ],
)
def test_a_manifest_of_the_wrong_shape_is_refused_in_one_line(folder, capsys, edit, why):
    _manifest(folder, edit)
    code, out, err = _report(folder, capsys)
    assert code == 2 and err.count("\n") == 1 and "manifest.json" in err and why in err, err
    assert out == ""


def test_every_committed_run_file_carries_its_record_sha256():
    """The requirement holds everywhere: no committed store predates the record's SHA-256."""
    runs = sorted((ROOT / "docs" / "results").rglob("runs/*.json"))
    assert runs and all("record_sha256" in json.loads(p.read_text()) for p in runs)
