"""A sweep's outputs say what made them and belong to their base scenario (issue 33, row 12)."""

from __future__ import annotations

import json

import pytest

from perimeter_dual.cli import main
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.experiments.sweeps import sweep

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, demand_scale=0.25)


def test_a_sweep_of_another_base_scenario_is_refused_not_overwritten(tmp_path):
    args = {"plant": "macro", "parameter": "peakedness", "values": [1, 2], "controllers": ["npc"], "seeds": [1]}
    sweep(tmp_path, scenario=SMALL, calibration="placeholder", **args)
    written = tmp_path / "sweep_peakedness_macro.json"
    first = written.read_bytes()
    stored = json.loads(first)
    assert stored["base_scenario_fingerprint"] == SMALL.fingerprint()
    assert Scenario.from_dict(stored["base_scenario"]) == SMALL
    assert stored["seeds"] == [1] and stored["controllers"] == ["npc"] and stored["calibration"] == "placeholder"
    assert SMALL.fingerprint() in (tmp_path / "sweep_peakedness_macro.md").read_text()
    other = SMALL.replace(demand_scale=0.3)
    with pytest.raises(ValueError, match="holds the sweep of another base scenario"):
        sweep(tmp_path, scenario=other, calibration="placeholder", **args)
    assert written.read_bytes() == first
    # the same base again: rewritten from the stored runs
    sweep(tmp_path, scenario=SMALL, calibration="placeholder", **{**args, "seeds": [1, 2]})
    assert json.loads(written.read_text())["seeds"] == [1, 2]


def test_the_cli_says_so_in_one_line(tmp_path, capsys):
    argv = ["sweep", "peakedness", "--values", "1", "2", "--seeds", "1", "--controllers", "npc", "--out", str(tmp_path)]
    assert main([*argv, "--calibration", "placeholder", "--demand-scale", "0.2"]) == 0
    assert main([*argv, "--calibration", "placeholder", "--demand-scale", "0.3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("perimeter-dual: error: ") and "another base scenario" in err[-1]
