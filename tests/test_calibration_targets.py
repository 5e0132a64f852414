"""The sim-to-sim targets a calibration is judged by: each measure and its verdict."""

from __future__ import annotations

import math

import pytest

from calibration.targets import TARGETS, KindFidelity, target_verdicts, targets_markdown


def _kind(kind, sumo, macro, queue=(100.0, 100.0), backlog=(50.0, 50.0)):
    return KindFidelity(kind, tuple(sumo), tuple(macro), queue[0], queue[1], backlog[0], backlog[1])


def test_measures_of_one_run_kind():
    f = _kind("pi", sumo=[100.0, 200.0], macro=[120.0, 190.0], queue=(1000.0, 700.0), backlog=(300.0, 450.0))
    assert f.mean_error == pytest.approx(310.0 / 300.0 - 1.0)
    assert f.worst_run_error == pytest.approx(0.20)  # the run of largest magnitude, sign kept
    assert _kind("npc", [100.0, 100.0], [85.0, 110.0]).worst_run_error == pytest.approx(-0.15)
    assert f.peak_queue_error == pytest.approx(-0.30)
    assert f.peak_backlog_error == pytest.approx(0.50)


def test_verdicts_judge_each_target_on_its_kinds():
    fidelity = {
        "npc": _kind("npc", [100.0, 100.0], [96.0, 118.0]),  # mean +7 % (missed), worst +18 % (met)
        "fixed 150 veh/h": _kind("fixed 150 veh/h", [100.0], [104.0]),
        "fixed 300 veh/h": _kind("fixed 300 veh/h", [100.0], [112.0]),
        "pi": _kind("pi", [100.0], [103.0], queue=(1000.0, 780.0), backlog=(300.0, 300.0)),
    }
    rows = {(v["target"], v["kind"]): v for v in target_verdicts(fidelity)}
    assert rows[("NPC mean TTS", "npc")]["met"] is False
    assert rows[("NPC worst run TTS", "npc")]["met"] is True
    # every fixed rate is its own kind, judged on its own
    assert rows[("fixed-rate mean TTS", "fixed 150 veh/h")]["met"] is True
    assert rows[("fixed-rate mean TTS", "fixed 300 veh/h")]["met"] is False
    assert rows[("fixed-rate worst run TTS", "fixed 300 veh/h")]["measured"] == pytest.approx(0.12)
    assert rows[("PI peak meter queue", "pi")]["met"] is True  # -22 % within 25 %
    assert rows[("PI peak inner backlog", "pi")]["measured"] == pytest.approx(0.0)
    assert {t for t, _ in rows} == {t for t, *_ in TARGETS}


def test_an_unknown_measure_is_said_not_met_nor_passed():
    """No fixed-rate runs, SUMO records without the backlog series, a SUMO peak of zero: the
    verdict says it was not measured."""
    fidelity = {
        "npc": _kind("npc", [100.0], [101.0]),
        "pi": _kind("pi", [100.0], [101.0], queue=(0.0, 30.0), backlog=(math.nan, 40.0)),
    }
    rows = {(v["target"], v["kind"]): v for v in target_verdicts(fidelity)}
    assert rows[("PI peak meter queue", "pi")] == {
        "target": "PI peak meter queue",
        "kind": "pi",
        "measured": None,
        "limit": 0.25,
        "met": None,
    }
    assert rows[("PI mean TTS", "pi")]["met"] is True
    assert rows[("fixed-rate mean TTS", "fixed")]["met"] is None
    table = targets_markdown(list(rows.values()))
    assert "| PI peak inner backlog | pi | not measured | within 25% | - |" in table
    assert "| NPC mean TTS | npc | +1.0% | within 5% | yes |" in table
