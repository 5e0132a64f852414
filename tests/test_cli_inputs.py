"""Bad paths and bad files at the command line: one clear line on stderr, exit status 2, no traceback."""

from __future__ import annotations

import json
import time
import zipfile

import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

from perimeter_dual.cli import EXIT_ERROR, main
from perimeter_dual.rl.policy_io import FORMAT_VERSION, METADATA_MEMBER


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "taken"
    path.write_text("not a folder\n")
    return path


def _one_line(capsys, *needles):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("perimeter-dual: error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err


@pytest.mark.parametrize(
    "argv",
    [
        ["compare", "--plants", "macro", "--controllers", "npc", "--state-designs"],
        ["sweep", "demand_scale", "--controllers", "npc", "--seeds", "1"],
        ["train", "--episodes", "1", "--no-progress"],
    ],
)
def test_out_that_is_a_file(argv, a_file, capsys):
    assert main([*argv, "--out", str(a_file)]) == EXIT_ERROR
    _one_line(capsys, f"--out {a_file}: is a file")


def test_out_that_cannot_be_created(a_file, capsys):
    assert main(["sweep", "peakedness", "--seeds", "1", "--out", str(a_file / "below")]) == EXIT_ERROR
    _one_line(capsys, "cannot be created")


def test_train_stop_after_must_be_positive(tmp_path, capsys):
    assert main(["train", "--stop-after", "0", "--out", str(tmp_path / "run"), "--no-progress"]) == EXIT_ERROR
    _one_line(capsys, "--stop-after must be an integer >= 1")


def test_calibrate_refuses_before_any_run(tmp_path, capsys):
    start = time.perf_counter()
    assert main(["calibrate", "--out", str(tmp_path)]) == EXIT_ERROR
    _one_line(capsys, "is a folder")
    assert main(["calibrate", "--mode", "meso", "--out", str(tmp_path / "cal.json")]) == EXIT_ERROR
    _one_line(capsys, "--mode meso", "does not measure production")
    assert time.perf_counter() - start < 5.0  # no SUMO run started
    assert not (tmp_path / "cal-runs").exists()


def _policy_zip(path, metadata):
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr(METADATA_MEMBER, json.dumps(metadata))
    return path


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"not a zip", "not a zip archive"),
        ({"format": FORMAT_VERSION, "state": "6d"}, "lacks the field"),
        ([1, 2], "must hold a JSON object"),
    ],
)
def test_a_policy_file_that_is_not_one(tmp_path, capsys, content, needle):
    path = tmp_path / "policy.zip"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        _policy_zip(path, content)
    assert main(["evaluate", "--controller", "ppo", "--policy", str(path), "--seeds", "1"]) == EXIT_ERROR
    _one_line(capsys, str(path), needle)


def test_a_demand_too_large_to_allocate(capsys):
    """Refused by the scenario with its bound, before any allocation (it was a MemoryError)."""
    assert main(["evaluate", "--plant", "macro", "--controller", "npc", "--seeds", "1", "--demand-scale", "1e9"]) == 2
    _one_line(capsys, "Scenario.demand_scale must be at most 9.2 on this site")


def test_train_address_needs_the_ray_executor(tmp_path, capsys):
    argv = ["train", "--plant", "micro", "--address", "auto", "--no-progress", "--out", str(tmp_path / "run")]
    assert main(argv) == EXIT_ERROR
    _one_line(capsys, "--address", "--executor ray")
