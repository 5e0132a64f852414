"""The Observation, the Plant and Controller protocols and the plant's episode summary.

Both plants (micro: SUMO, macro: MFD/NTM) return the same :class:`Observation` once per
control cycle; controllers see nothing else.

Actions are metering rates [veh/h], one per feeder meter (shape ``(n_feeders,)``), or ``None``
for "no perimeter control" (meters never restrict). A rate must be finite (NaN and infinity
are refused with a :class:`ValueError`); a finite rate outside
``[min_rate_veh_h, max_rate_veh_h]`` is clipped to the bounds and counted in
``PlantSummary.clipped_actions``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol, runtime_checkable

import numpy as np

from perimeter_dual.core.scenario import Scenario

__all__ = [
    "BatchPlant",
    "Controller",
    "EpisodeStatus",
    "Observation",
    "Plant",
    "PlantSummary",
    "validate_action",
]


class EpisodeStatus(str, Enum):
    """Where an episode stands, the same words on every plant (a ``str``, so JSON holds the value).

    ``COMPLETED``: every trip generated and completed (Gymnasium's *terminated*).
    ``TRUNCATED``: the episode cap was reached with trips left; ``STALLED``: the plant ended the
    episode itself because nothing moved (SUMO: no trip completed for several cycles with
    vehicles present). Both are Gymnasium's *truncated*: their TTS is a lower bound.
    ``FAILED``: the simulation raised an error; no TTS. ``RUNNING``: not over yet.
    """

    RUNNING = "running"
    COMPLETED = "completed"
    TRUNCATED = "truncated"
    STALLED = "stalled"
    FAILED = "failed"

    def __str__(self) -> str:
        return self.value

    @property
    def is_complete(self) -> bool:
        """True only for a completed episode: the one kind whose TTS is the episode's TTS."""
        return self is EpisodeStatus.COMPLETED

    @classmethod
    def parse(cls, value: object) -> EpisodeStatus:
        """The status named by ``value``; anything else raises ValueError naming the allowed words."""
        try:
            return cls(value)
        except ValueError:
            allowed = ", ".join(m.value for m in cls)
            raise ValueError(f"status must be one of {allowed}; got {value!r}") from None


@dataclass(frozen=True)
class Observation:
    """What a controller sees at the start of a control cycle.

    ``time_s``: simulated time [s]. ``accumulation_veh``: vehicles inside the region (N).
    ``inner_density_veh_km``: D_p, vehicles per km of inner grid link. ``feeder_density_veh_km``:
    D_f, vehicles on the feeder links incl. the virtual queue (insertion backlog) per km of
    feeder link. ``feeder_queue_veh``: vehicles waiting at each meter incl. its virtual queue,
    shape (n_feeders,). ``trips_completed_veh``: trips that ended in the last cycle.
    ``production_veh_km_h``: vehicle-km travelled inside per hour, averaged over the last cycle.
    ``future_demand_veh``: n_ij over the next cycle in :data:`~perimeter_dual.core.demand.OD_CLASSES`
    order ("11", "12", "21", "22"). ``trips_generated_veh`` / ``trips_finished_veh``: cumulative
    counts since reset. ``done``: every trip generated and completed (the episode *terminated*).
    ``truncated``: the plant ended the episode before that (the episode cap, or a stall):
    Gymnasium's distinction, and the plant's summary says which. A runner stops at either.
    Batched plants hold one flag per episode in both.
    """

    time_s: float
    accumulation_veh: float
    inner_density_veh_km: float
    feeder_density_veh_km: float
    feeder_queue_veh: np.ndarray
    trips_completed_veh: float
    production_veh_km_h: float
    future_demand_veh: np.ndarray
    trips_generated_veh: float
    trips_finished_veh: float
    done: bool
    truncated: bool = False

    @property
    def over(self) -> bool:
        """The episode has ended, completed or truncated (a scalar observation only)."""
        return bool(self.done) or bool(self.truncated)

    @property
    def feeder_queue_total_veh(self) -> float:
        return float(np.sum(self.feeder_queue_veh))

    @property
    def inner_backlog_veh(self) -> np.ndarray | float:
        """Trips generated, not finished, and neither inside nor queued at a meter: the endogenous
        trips waiting to be inserted [veh], max(0, generated - finished - N - Q); per episode
        for a batched observation."""
        present = np.asarray(self.trips_generated_veh, dtype=float) - np.asarray(self.trips_finished_veh, dtype=float)
        queued = np.asarray(self.feeder_queue_veh, dtype=float).sum(axis=-1)
        return np.maximum(present - np.asarray(self.accumulation_veh, dtype=float) - queued, 0.0)


@dataclass(frozen=True)
class PlantSummary:
    """A plant's own accounting of a finished (or truncated) episode.

    TTS counts every trip from generation to exit, including waiting to enter (virtual queue);
    ``tts_inside_h`` is time inside the region, ``tts_outside_h`` time on feeders and in the
    virtual queues. ``teleports`` counts SUMO teleports by kind (empty on macro). ``status``:
    an :class:`EpisodeStatus`; only a ``COMPLETED`` episode's TTS is the whole episode's.
    """

    tts_h: float
    tts_inside_h: float
    tts_outside_h: float
    trips_generated: float
    trips_completed: float
    simulated_s: float
    clipped_actions: int
    teleports: dict[str, int] = field(default_factory=dict)
    status: EpisodeStatus = EpisodeStatus.RUNNING
    message: str = ""
    extra: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "status", EpisodeStatus.parse(self.status))

    @property
    def teleports_total(self) -> int:
        return int(sum(self.teleports.values()))


@runtime_checkable
class Plant(Protocol):
    """A simulation of the protected region advanced one control cycle per step."""

    scenario: Scenario
    fidelity: str

    def reset(self, seed: int) -> Observation:
        """Start a new episode of replication ``seed``; returns the first observation."""
        ...

    def step(self, metering_rate_veh_h: np.ndarray | None) -> Observation:
        """Apply the rates for one control cycle (``None`` = meters never restrict)."""
        ...

    def summary(self) -> PlantSummary:
        """The episode's accounting so far (TTS, trips, teleports)."""
        ...

    def close(self) -> None:
        """Release what the plant holds (a SUMO process, files)."""
        ...


class BatchPlant(Protocol):
    """B episodes on one clock (the batched macro plant): observation fields carry a leading
    batch axis; ``finished`` per episode, ``truncated`` once the cap is reached."""

    scenario: Scenario
    fidelity: str
    finished: np.ndarray

    def reset(self, seeds: np.ndarray | list[int], variants: Sequence[Any] | None = None) -> Observation:
        """One episode per seed; ``variants`` (optional, one per seed): what each episode draws
        instead of the plant's own (the macro plant's :class:`macro.plant.EpisodeVariant`)."""
        ...

    def step(self, metering_rate_veh_h: np.ndarray | None) -> Observation: ...

    @property
    def truncated(self) -> bool: ...

    def summaries(self) -> list[PlantSummary]: ...

    def close(self) -> None: ...


@runtime_checkable
class Controller(Protocol):
    """Maps observations to metering rates; sees nothing but observations."""

    name: str

    def reset(self, scenario: Scenario) -> None:
        """Forget the last episode; called before each episode."""
        ...

    def act(self, observation: Observation) -> np.ndarray | None:
        """Metering rate per meter [veh/h], shape (n_feeders,), or None for no restriction."""
        ...


def validate_action(
    metering_rate_veh_h: np.ndarray | float | None, scenario: Scenario
) -> tuple[np.ndarray | None, int]:
    """Check an action and clip it to the bounds.

    Returns the per-meter rates (or None) and how many meters were clipped. Raises
    ValueError naming the problem for NaN/infinite rates or a wrong shape.
    """
    if metering_rate_veh_h is None:
        return None, 0
    raw = np.asarray(metering_rate_veh_h)
    if raw.dtype.kind not in "iuf":  # complex, bool, strings, objects: not a rate
        raise ValueError(f"metering_rate_veh_h must be real numbers [veh/h]; got {raw.dtype} values {raw.ravel()[:3]}")
    rate = raw.astype(float)
    if rate.ndim == 0:
        rate = np.full(scenario.site.n_feeders, float(rate))
    if rate.shape[-1] != scenario.site.n_feeders:
        raise ValueError(
            f"metering_rate_veh_h must have one rate per meter (last axis {scenario.site.n_feeders}); "
            f"got shape {rate.shape}"
        )
    if not np.all(np.isfinite(rate)):
        raise ValueError(
            "metering_rate_veh_h must be finite (use None for no perimeter control); "
            f"got {rate[~np.isfinite(rate)][:3].tolist()}"
        )
    low, high = scenario.rate_bounds_veh_h()
    outside = (rate < low - 1e-9) | (rate > high + 1e-9)
    return np.clip(rate, low, high), int(np.count_nonzero(outside))
