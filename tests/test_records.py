"""Typed episode records: JSON only at the edges, every field checked where a record is read."""

from __future__ import annotations

import json
import math

import pytest

from perimeter_dual.core import Scenario
from perimeter_dual.core.records import EpisodeRecord, TimeSeries
from perimeter_dual.core.store import ResultStore, atomic_write_json, record_sha256, strict_json
from perimeter_dual.core.types import EpisodeStatus
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)


def _through_json(record: EpisodeRecord) -> EpisodeRecord:
    text = json.dumps(strict_json(record.to_json()), allow_nan=False)
    return EpisodeRecord.from_json(json.loads(text))


def test_a_record_survives_strict_json():
    pi, npc = run_specs([RunSpec("macro", "pi", 1, SMALL.to_dict()), RunSpec("macro", "npc", 1, SMALL.to_dict())])
    assert isinstance(pi, EpisodeRecord) and pi.status is EpisodeStatus.COMPLETED
    assert _through_json(pi) == pi
    again = _through_json(npc)  # NPC commands no rate: NaN in the series, null in the file
    assert all(math.isnan(v) for v in again.series.metering_rate_veh_h)
    assert again.series.accumulation_veh == npc.series.accumulation_veh
    assert again.without_series() == npc.without_series()


def test_a_failed_record_has_no_tts_and_says_why():
    record = EpisodeRecord.failed("micro", "pi", 3, "SUMO died", key="abc")
    assert record.status == "failed" and math.isnan(record.tts_h) and not record.is_complete
    assert not record.is_incomplete and record.message == "SUMO died"
    assert _through_json(record).key == "abc"


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"status": "ok"}, "status must be one of running, completed"),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"seed": "1"}, "seed must be a number"),
        ({"tts_h": "fast"}, "tts_h must be a number or null"),
        ({"plant": 3}, "plant must be a string"),
        ({"series": {"time_s": "0"}}, "series.time_s must be a list"),
        ({"series": {"time_s": [0.0, 96.0], "accumulation_veh": [1.0]}}, "lengths differ"),
        ({"teleports_by_kind": {"jam": -2}}, "teleports_by_kind.jam must be a non-negative integer"),
        ({"scenario": [1]}, "scenario must be an object"),
    ],
)
def test_a_bad_field_is_named(change, needle):
    doc = {"plant": "macro", "controller": "pi", "seed": 1, "status": "completed", "tts_h": 10.0, **change}
    with pytest.raises(ValueError, match=needle):
        EpisodeRecord.from_json(doc)


def test_a_record_missing_a_field_is_refused():
    with pytest.raises(ValueError, match=r"needs the field\(s\) \['tts_h'\]"):
        EpisodeRecord.from_json({"plant": "macro", "controller": "pi", "seed": 1, "status": "completed"})
    with pytest.raises(ValueError, match="must be a JSON object"):
        EpisodeRecord.from_json([1, 2])
    with pytest.raises(ValueError, match="series must be an object"):
        TimeSeries.from_json([1.0])


def test_a_stored_record_with_a_bad_field_is_named_and_run_again(tmp_path, capsys):
    spec = RunSpec("macro", "npc", 1, SMALL.to_dict())
    store = ResultStore(tmp_path)
    [good] = run_specs([spec], store=store)
    path = store.path_for(spec.store_spec())
    bad = {**good.to_json(), "status": "done"}
    atomic_write_json(path, {"spec": spec.store_spec(), "record": bad, "record_sha256": record_sha256(bad)})
    capsys.readouterr()
    [again] = run_specs([spec], store=store)
    err = capsys.readouterr().err
    assert path.name in err and "status must be one of" in err and "runs again" in err
    assert again.tts_h == good.tts_h
    assert EpisodeRecord.from_json(store.get(spec.store_spec())).status == "completed"  # replaced
