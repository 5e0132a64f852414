"""Trajectory fidelity: the gap between two episodes of the same trips, cycle by cycle (numbers by hand)."""

from __future__ import annotations

import math

import pytest

from perimeter_dual.core.fidelity import gap_cells, mean_gap, trajectory_gap
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.experiments.tables import trajectory_table


def _record(plant, accumulation, queue, backlog, completion_veh_h, *, seed=1, inside=10.0, outside=5.0):
    n = len(accumulation)
    series = {
        "time_s": [96.0 * (k + 1) for k in range(n)],
        "accumulation_veh": accumulation,
        "feeder_queue_veh": queue,
        "inner_backlog_veh": backlog,
        "completion_rate_veh_s": [g / 3600.0 for g in completion_veh_h],
    }
    return EpisodeRecord.from_json(
        {
            "plant": plant,
            "controller": "pi",
            "seed": seed,
            "status": "completed",
            "tts_h": inside + outside,
            "tts_inside_h": inside,
            "tts_outside_h": outside,
            "series": series,
        }
    )


def test_the_gap_of_two_episodes_worked_by_hand():
    micro = _record("micro", [10.0, 20.0, 30.0], [0.0, 5.0, 0.0], [1.0, 2.0, 0.0], [0.0, 360.0, 720.0])
    macro = _record("macro", [10.0, 10.0], [4.0, 1.0], [], [0.0, 0.0], inside=12.0)  # ends a cycle early
    gap = trajectory_gap(micro, macro)
    # macro padded with zeros: N differences 0, 10, 30 -> sqrt(1000 / 3)
    assert gap.accumulation_rmse_veh == pytest.approx(math.sqrt(1000 / 3))
    assert gap.peak_accumulation_veh == (30.0, 10.0)
    assert gap.peak_meter_queue_veh == (5.0, 4.0)
    assert gap.peak_inner_backlog_veh[0] == 2.0 and math.isnan(gap.peak_inner_backlog_veh[1])  # not kept
    assert gap.completion_rmse_veh_h == pytest.approx(math.sqrt((360.0**2 + 720.0**2) / 3))
    assert gap.tts_inside_h == (10.0, 12.0) and gap.tts_outside_h == (5.0, 5.0)
    cells = gap_cells(mean_gap([gap]))
    assert cells == ["18", "30 / 10", "5 / 4", "-", "465", "10 / 12", "5 / 5"]


def test_the_trajectory_table_pairs_seeds_run_on_both_plants():
    records = [
        _record("micro", [10.0, 20.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], seed=1),
        _record("macro", [10.0, 10.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], seed=1),
        _record("micro", [10.0, 40.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], seed=2),
        _record("macro", [10.0, 10.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], seed=3),  # no micro seed 3
    ]
    header, [row] = trajectory_table(records, ["npc", "pi"])
    assert header[:3] == ["controller", "seeds", "N RMSE [veh]"]
    assert row[:4] == ["pi", "1", "7", "20 / 10"]  # seed 1 only: differences 0, 10 -> sqrt(50)
    with pytest.raises(ValueError, match="different seeds"):
        trajectory_gap(records[0], records[3])
