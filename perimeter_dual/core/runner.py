"""The episode runner: owns the control loop and the metrics; controllers see only observations."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from perimeter_dual.core.demand import EXOGENOUS, sample_trips
from perimeter_dual.core.fairness import FeederFairness, feeder_fairness
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.records import EpisodeRecord, TimeSeries
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import BatchPlant, Controller, Observation, Plant, PlantSummary
from perimeter_dual.core.versions import versions

__all__ = ["EpisodeResult", "TimeSeries", "episode_fairness", "run_batch_episodes", "run_episode"]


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
    fairness: FeederFairness | None = None

    @property
    def tts_h(self) -> float:
        return self.summary.tts_h

    def record(self, *, with_series: bool = False) -> EpisodeRecord:
        """The episode's typed record (with its time series if ``with_series``)."""
        s = self.summary
        return EpisodeRecord(
            plant=self.plant,
            controller=self.controller,
            seed=self.seed,
            status=s.status,
            tts_h=s.tts_h,
            tts_inside_h=s.tts_inside_h,
            tts_outside_h=s.tts_outside_h,
            trips_generated=s.trips_generated,
            trips_completed=s.trips_completed,
            teleports=s.teleports_total,
            message=s.message,
            teleports_by_kind=dict(s.teleports),
            simulated_s=s.simulated_s,
            clipped_actions=s.clipped_actions,
            max_accumulation_veh=max(self.series.accumulation_veh, default=0.0),
            wall_s=self.wall_s,
            scenario=self.scenario,
            controller_info=self.controller_info,
            plant_extra=dict(s.extra),
            versions=self.versions,
            series=self.series if with_series else None,
            feeder_fairness=self.fairness.to_dict() if self.fairness is not None else {},
        )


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
        fairness=episode_fairness(scenario, seed, series, summary.simulated_s),
    )


def episode_fairness(scenario: Scenario, seed: int, series: TimeSeries, simulated_s: float) -> FeederFairness | None:
    """Who waited in an episode: its meter queues against the exogenous trips each feeder generated
    until the episode ended (the replication's trips, the same on both plants); None without cycles."""
    if not series.meter_queue_veh or isinstance(scenario.site, ImportedSite):
        return None  # an imported site's trips reach their gate by SUMO's routing: no feeder per trip
    trips = sample_trips(scenario, seed, sort=False)
    exogenous = (trips.kind == EXOGENOUS) & (trips.depart_s <= simulated_s)
    per_feeder = np.bincount(trips.origin[exogenous], minlength=scenario.site.n_feeders)
    return feeder_fairness(
        series.meter_queue_veh, scenario.control_cycle_s, per_feeder, scenario.site.feeder_storage_veh
    )


def run_batch_episodes(
    plant: BatchPlant,
    controller: Controller,
    seeds: Sequence[int],
    *,
    observe: Callable[[Observation], None] | None = None,
) -> list[PlantSummary]:
    """One episode per replication seed on a batched plant, all stepped together by one
    controller (which sees the batched observations), until every episode is over or the cap
    is reached; the summaries in seed order. An episode that ends early is stepped on, empty,
    while the others run (its accounting stays as it ended). ``observe(obs)``: called with the
    batched observation after each step (e.g. to track peaks)."""
    scenario = plant.scenario
    controller.reset(scenario)
    obs = plant.reset([int(s) for s in seeds])
    for _ in range(scenario.n_control_cycles):
        if bool(np.all(np.asarray(obs.done) | np.asarray(obs.truncated))):
            break
        obs = plant.step(controller.act(obs))
        if observe is not None:
            observe(obs)
    return plant.summaries()
