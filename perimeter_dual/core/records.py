"""What one episode leaves behind, typed: its time series and its record.

The runner makes an :class:`EpisodeRecord`; the executor, the results store, the tables, the
figures and the CLI pass it on as it is. JSON exists only at the edges: :meth:`EpisodeRecord.to_json`
where a record is written (a run file, ``--json``, ``results.json``) and
:meth:`EpisodeRecord.from_json` where one is read back, which checks every field and names the
one that is wrong.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from perimeter_dual.core.fairness import FeederFairness
from perimeter_dual.core.types import EpisodeStatus, Observation

__all__ = ["EpisodeRecord", "TimeSeries"]


@dataclass(frozen=True)
class TimeSeries:
    """One value per control cycle, observed at the end of the cycle (time_s is that end).

    ``metering_rate_veh_h`` is the mean commanded rate per meter (NaN = no restriction).
    ``completion_rate_veh_s`` is trips completed in the cycle divided by the cycle length.
    ``feeder_queue_veh``: the vehicles waiting at all meters together; ``inner_backlog_veh``: the
    inner-origin trips waiting to be inserted (:attr:`Observation.inner_backlog_veh`; empty in
    records stored before it was kept). ``meter_queue_veh``: the queue at each meter, one list of
    n_feeders values per cycle (empty in records stored before it was kept).
    """

    time_s: list[float] = field(default_factory=list)
    accumulation_veh: list[float] = field(default_factory=list)
    inner_density_veh_km: list[float] = field(default_factory=list)
    feeder_density_veh_km: list[float] = field(default_factory=list)
    feeder_queue_veh: list[float] = field(default_factory=list)
    completion_rate_veh_s: list[float] = field(default_factory=list)
    production_veh_km_h: list[float] = field(default_factory=list)
    metering_rate_veh_h: list[float] = field(default_factory=list)
    inner_backlog_veh: list[float] = field(default_factory=list)
    meter_queue_veh: list[list[float]] = field(default_factory=list)

    def append(self, obs: Observation, action: np.ndarray | None, cycle_s: float) -> None:
        self.time_s.append(float(obs.time_s))
        self.accumulation_veh.append(float(obs.accumulation_veh))
        self.inner_density_veh_km.append(float(obs.inner_density_veh_km))
        self.feeder_density_veh_km.append(float(obs.feeder_density_veh_km))
        self.feeder_queue_veh.append(obs.feeder_queue_total_veh)
        self.completion_rate_veh_s.append(float(obs.trips_completed_veh) / cycle_s)
        self.production_veh_km_h.append(float(obs.production_veh_km_h))
        self.metering_rate_veh_h.append(float("nan") if action is None else float(np.mean(action)))
        self.inner_backlog_veh.append(float(obs.inner_backlog_veh))
        self.meter_queue_veh.append([float(q) for q in np.asarray(obs.feeder_queue_veh, dtype=float)])

    def to_dict(self) -> dict[str, list[float]]:
        return asdict(self)

    @classmethod
    def from_json(cls, doc: object) -> TimeSeries:
        """The series of a JSON object (null is NaN); ValueError naming the field that is wrong."""
        if not isinstance(doc, Mapping):
            raise ValueError(f"series must be an object of lists; got {type(doc).__name__}")
        columns = {}
        for f in fields(cls):
            values = doc.get(f.name, [])
            if not isinstance(values, list):
                raise ValueError(f"series.{f.name} must be a list of numbers; got {type(values).__name__}")
            if f.name == "meter_queue_veh":
                columns[f.name] = [_numbers(f"series.{f.name}[{i}]", row) for i, row in enumerate(values)]
            else:
                columns[f.name] = [_number(f"series.{f.name}", v) for v in values]
        if len({len(v) for v in columns.values() if v}) > 1:
            raise ValueError("series: every column must have one value per control cycle (lengths differ)")
        return cls(**columns)


def _number(name: str, value: object) -> float:
    """A float from JSON: null is NaN (strict JSON writes NaN as null); anything else not a number is refused."""
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number or null; got {value!r}")
    return float(value)


def _numbers(name: str, value: object) -> list[float]:
    if not isinstance(value, list):
        raise ValueError(f"{name} must be a list of numbers (one per meter); got {type(value).__name__}")
    return [_number(name, v) for v in value]


def _text(name: str, value: object, *, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string{' or null' if optional else ''}; got {value!r}")
    return value


def _object(name: str, value: object) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be an object; got {type(value).__name__}")
    return dict(value)


def _count(name: str, value: object) -> int:
    number = _number(name, value)
    if not (math.isfinite(number) and number >= 0 and number == int(number)):
        raise ValueError(f"{name} must be a non-negative integer; got {value!r}")
    return int(number)


def _counts(name: str, value: object) -> dict[str, int]:
    return {k: _count(f"{name}.{k}", v) for k, v in _object(name, value).items()}


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode's result: who ran where, how it ended, its TTS split, and its provenance.

    TTS in vehicle-hours [h]: ``tts_h`` = ``tts_inside_h`` + ``tts_outside_h`` (NaN for a failed
    episode; a lower bound unless ``status`` is completed). ``teleports``: SUMO teleports (their
    kinds in ``teleports_by_kind``). ``max_accumulation_veh``: the peak of the series.
    ``series``: per control cycle (None when the record was stored without it).
    ``feeder_fairness``: who waited, per feeder (:class:`~perimeter_dual.core.fairness.FeederFairness`
    as a dict; empty in records stored before it was kept).

    What the experiment adds: ``key`` (the results store's key of the run), ``calibration`` (as
    the run named it), ``controller_options`` and, for PPO, the policy's ``state_design``.
    """

    plant: str
    controller: str
    seed: int
    status: EpisodeStatus
    tts_h: float
    tts_inside_h: float
    tts_outside_h: float
    trips_generated: float
    trips_completed: float
    teleports: int = 0
    message: str = ""
    teleports_by_kind: dict[str, int] = field(default_factory=dict)
    simulated_s: float = math.nan
    clipped_actions: int = 0
    max_accumulation_veh: float = math.nan
    wall_s: float = math.nan
    scenario: dict[str, Any] = field(default_factory=dict)
    controller_info: dict[str, Any] = field(default_factory=dict)
    plant_extra: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    series: TimeSeries | None = None
    key: str | None = None
    calibration: str | None = None
    controller_options: dict[str, Any] = field(default_factory=dict)
    state_design: str | None = None
    feeder_fairness: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "status", EpisodeStatus.parse(self.status))

    @property
    def fairness(self) -> FeederFairness | None:
        """The episode's :class:`FeederFairness` (None when the record has none)."""
        return FeederFairness.from_dict(self.feeder_fairness) if self.feeder_fairness else None

    @property
    def is_complete(self) -> bool:
        """A completed episode: the only kind whose TTS enters a mean."""
        return self.status.is_complete

    @property
    def is_incomplete(self) -> bool:
        """Truncated at the cap or stalled: the TTS is a lower bound (a failed episode has none)."""
        return self.status in (EpisodeStatus.TRUNCATED, EpisodeStatus.STALLED)

    @classmethod
    def failed(cls, plant: str, controller: str, seed: int, message: str, **provenance: Any) -> EpisodeRecord:
        """The record of an episode that raised (or whose worker died): no TTS, the error's message."""
        nan = math.nan
        status = EpisodeStatus.FAILED
        return cls(plant, controller, seed, status, nan, nan, nan, nan, nan, message=message, **provenance)

    def without_series(self) -> EpisodeRecord:
        return replace(self, series=None)

    def to_json(self, *, with_series: bool = True) -> dict[str, Any]:
        """The record as a JSON-ready dict (NaN stays a float: :func:`~perimeter_dual.core.store.strict_json`
        makes it null where strict JSON is written)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "series"}
        out["status"] = str(self.status)
        out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in out.items()}
        if with_series and self.series is not None:
            out["series"] = self.series.to_dict()
        return out

    @classmethod
    def from_json(cls, doc: object) -> EpisodeRecord:
        """A record from its JSON object; ValueError naming the first field that is missing or wrong."""
        if not isinstance(doc, Mapping):
            raise ValueError(f"a record must be a JSON object; got {type(doc).__name__}")
        missing = [k for k in ("plant", "controller", "seed", "status", "tts_h") if k not in doc]
        if missing:
            raise ValueError(f"a record needs the field(s) {missing}")
        controller = _text("controller", doc["controller"])
        info = _object("controller_info", doc.get("controller_info"))
        design = doc.get("state_design") or (info.get("state") if controller == "ppo" else None)
        status = EpisodeStatus.parse(doc["status"])
        numbers = {k: _number(k, doc.get(k)) for k in _FLOATS}
        _check_tts(status, numbers)
        return cls(
            plant=_text("plant", doc["plant"]),
            controller=controller,
            seed=_count("seed", doc["seed"]),
            status=status,
            **numbers,
            teleports=_count("teleports", doc.get("teleports", 0)),
            message=_text("message", doc.get("message") or ""),
            teleports_by_kind=_counts("teleports_by_kind", doc.get("teleports_by_kind")),
            clipped_actions=_count("clipped_actions", doc.get("clipped_actions", 0)),
            scenario=_object("scenario", doc.get("scenario")),
            controller_info=info,
            plant_extra=_object("plant_extra", doc.get("plant_extra")),
            versions=_object("versions", doc.get("versions")),
            series=None if doc.get("series") is None else TimeSeries.from_json(doc["series"]),
            key=_text("key", doc.get("key"), optional=True),
            calibration=_text("calibration", doc.get("calibration"), optional=True),
            controller_options=_object("controller_options", doc.get("controller_options")),
            state_design=_text("state_design", design, optional=True),
            feeder_fairness=_fairness(doc.get("feeder_fairness")),
        )


def _check_tts(status: EpisodeStatus, numbers: dict[str, float]) -> None:
    """A record's TTS as its status promises: a completed, truncated or stalled episode has a
    finite TTS >= 0 (a failed one may have none), its parts are >= 0 where kept, and the total is
    their sum (a TTS edited by hand, or NaN beside "completed", is refused)."""
    tts, inside, outside = numbers["tts_h"], numbers["tts_inside_h"], numbers["tts_outside_h"]
    if status is EpisodeStatus.FAILED:
        return
    if not (math.isfinite(tts) and tts >= 0):
        raise ValueError(f"tts_h is {'null/NaN' if math.isnan(tts) else tts}; a {status} episode has a finite TTS >= 0")
    for name, part in (("tts_inside_h", inside), ("tts_outside_h", outside)):
        if not (math.isnan(part) or (math.isfinite(part) and part >= 0)):
            raise ValueError(f"{name} is {part}; allowed: a finite number >= 0 or null")
    if math.isfinite(inside) and math.isfinite(outside) and abs(tts - (inside + outside)) > 1e-6 * max(1.0, tts):
        raise ValueError(
            f"tts_h is {tts}, not tts_inside_h + tts_outside_h = {inside + outside} (a TTS edited by hand?)"
        )


def _fairness(value: object) -> dict[str, Any]:
    """A record's feeder fairness, checked (empty: the record has none)."""
    doc = _object("feeder_fairness", value)
    return FeederFairness.from_dict(doc).to_dict() if doc else {}


#: The float fields of a record (null in JSON: NaN).
_FLOATS = (
    "tts_h",
    "tts_inside_h",
    "tts_outside_h",
    "trips_generated",
    "trips_completed",
    "simulated_s",
    "max_accumulation_veh",
    "wall_s",
)
