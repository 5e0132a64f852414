"""The episode runner: owns the control loop and the metrics; controllers see only observations."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from perimeter_dual.core.types import BatchPlant, Controller, Observation, Plant, PlantSummary
from perimeter_dual.core.versions import versions

__all__ = ["EpisodeResult", "TimeSeries", "run_batch_episodes", "run_episode"]


@dataclass(frozen=True)
class TimeSeries:
    """One value per control cycle, observed at the end of the cycle (time_s is that end).

    ``metering_rate_veh_h`` is the mean commanded rate per meter (NaN = no restriction).
    ``completion_rate_veh_s`` is trips completed in the cycle divided by the cycle length.
    """

    time_s: list[float] = field(default_factory=list)
    accumulation_veh: list[float] = field(default_factory=list)
    inner_density_veh_km: list[float] = field(default_factory=list)
    feeder_density_veh_km: list[float] = field(default_factory=list)
    feeder_queue_veh: list[float] = field(default_factory=list)
    completion_rate_veh_s: list[float] = field(default_factory=list)
    production_veh_km_h: list[float] = field(default_factory=list)
    metering_rate_veh_h: list[float] = field(default_factory=list)

    def append(self, obs: Observation, action: np.ndarray | None, cycle_s: float) -> None:
        self.time_s.append(float(obs.time_s))
        self.accumulation_veh.append(float(obs.accumulation_veh))
        self.inner_density_veh_km.append(float(obs.inner_density_veh_km))
        self.feeder_density_veh_km.append(float(obs.feeder_density_veh_km))
        self.feeder_queue_veh.append(obs.feeder_queue_total_veh)
        self.completion_rate_veh_s.append(float(obs.trips_completed_veh) / cycle_s)
        self.production_veh_km_h.append(float(obs.production_veh_km_h))
        self.metering_rate_veh_h.append(float("nan") if action is None else float(np.mean(action)))

    def to_dict(self) -> dict[str, list[float]]:
        return asdict(self)


@dataclass(frozen=True)
class EpisodeResult:
    """Everything one episode produced: the plant's accounting, time series and provenance."""

    plant: str
    controller: str
    seed: int
    scenario: dict[str, Any]
    summary: PlantSummary
    series: TimeSeries
    wall_s: float
    versions: dict[str, str]
    controller_info: dict[str, Any] = field(default_factory=dict)

    @property
    def tts_h(self) -> float:
        return self.summary.tts_h

    def record(self, *, with_series: bool = False) -> dict[str, Any]:
        """A flat JSON-ready record (the CLI's --json line)."""
        s = self.summary
        out: dict[str, Any] = {
            "plant": self.plant,
            "controller": self.controller,
            "seed": self.seed,
            "tts_h": s.tts_h,
            "tts_inside_h": s.tts_inside_h,
            "tts_outside_h": s.tts_outside_h,
            "trips_generated": s.trips_generated,
            "trips_completed": s.trips_completed,
            "teleports": s.teleports_total,
            "teleports_by_kind": dict(s.teleports),
            "simulated_s": s.simulated_s,
            "status": str(s.status),
            "message": s.message,
            "clipped_actions": s.clipped_actions,
            "max_accumulation_veh": max(self.series.accumulation_veh, default=0.0),
            "wall_s": self.wall_s,
            "scenario": self.scenario,
            "controller_info": self.controller_info,
            "plant_extra": dict(s.extra),
            "versions": self.versions,
        }
        if with_series:
            out["series"] = self.series.to_dict()
        return out


def run_episode(
    plant: Plant,
    controller: Controller,
    seed: int,
    *,
    progress: Callable[[Observation], None] | None = None,
) -> EpisodeResult:
    """Run one episode of replication ``seed`` until it is over: every trip done (terminated), or
    the plant truncated it (the episode cap, a stall); the summary's status says which."""
    scenario = plant.scenario
    start = time.perf_counter()
    controller.reset(scenario)
    obs = plant.reset(seed)
    series = TimeSeries()
    for _ in range(scenario.n_control_cycles):
        if obs.over:
            break
        action = controller.act(obs)
        obs = plant.step(action)
        series.append(obs, action, scenario.control_cycle_s)
        if progress is not None:
            progress(obs)
    summary = plant.summary()
    info_fn = getattr(controller, "info", None)
    return EpisodeResult(
        plant=plant.fidelity,
        controller=controller.name,
        seed=int(seed),
        scenario=scenario.to_dict(),
        summary=summary,
        series=series,
        wall_s=time.perf_counter() - start,
        versions=versions(),
        controller_info=dict(info_fn()) if callable(info_fn) else {},
    )


def run_batch_episodes(plant: BatchPlant, controller: Controller, seeds: Sequence[int]) -> list[PlantSummary]:
    """One episode per replication seed on a batched plant, all stepped together by one
    controller (which sees the batched observations), until every episode is over or the cap
    is reached; the summaries in seed order. An episode that ends early is stepped on, empty,
    while the others run (its accounting stays as it ended)."""
    scenario = plant.scenario
    controller.reset(scenario)
    obs = plant.reset([int(s) for s in seeds])
    for _ in range(scenario.n_control_cycles):
        if bool(np.all(np.asarray(obs.done) | np.asarray(obs.truncated))):
            break
        obs = plant.step(controller.act(obs))
    return plant.summaries()
