"""check_plant on every plant, and on plants broken on purpose (so that it can fail)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from perimeter_dual.core import EpisodeStatus, Observation, PlantContractError, PlantSummary, Scenario, check_plant
from perimeter_dual.core.registry import REGISTRY, build_plant
from perimeter_dual.core.site import GridSite
from perimeter_dual.core.types import validate_action

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)
SMALL_GRID = Scenario(
    name="micro-test", site=GridSite(grid_blocks=2, n_inner_od_points=10), demand_scale=0.05, episode_cap_s=3 * 3600.0
)


class ToyPlant:
    """A region that completes every trip of a cycle's demand one cycle later (the answer is known)."""

    fidelity = "toy"

    def __init__(self, scenario: Scenario):
        self.scenario = scenario

    def reset(self, seed: int) -> Observation:
        from perimeter_dual.core import sample_trips

        trips = sample_trips(self.scenario, seed)
        edges = np.arange(self.scenario.n_control_cycles + 1) * self.scenario.control_cycle_s
        self._arrivals = np.histogram(trips.depart_s, bins=edges)[0].astype(float)
        self.k, self.inside, self.generated, self.finished, self.clipped = 0, 0.0, 0.0, 0.0, 0
        self.tts_h = 0.0  # every vehicle spends the cycle after the one it arrives in inside
        self.status = EpisodeStatus.RUNNING
        return self._observe(0.0)

    def step(self, metering_rate_veh_h):
        _, clipped = validate_action(metering_rate_veh_h, self.scenario)
        self.clipped += clipped
        completed = self.inside
        self.tts_h += self.inside * self.scenario.control_cycle_s / 3600.0
        self.finished += completed
        self.inside = self._arrivals[self.k]
        self.generated += self.inside
        self.k += 1
        obs = self._observe(completed)
        if obs.done:
            self.status = EpisodeStatus.COMPLETED
        return obs

    def _observe(self, completed: float) -> Observation:
        s = self.scenario
        done = self.generated == self._arrivals.sum() > 0 and self.inside == 0
        return Observation(
            time_s=self.k * s.control_cycle_s,
            accumulation_veh=self.inside,
            inner_density_veh_km=self.inside / s.site.inner_link_length_km,
            feeder_density_veh_km=0.0,
            feeder_queue_veh=np.zeros(s.site.n_feeders),
            trips_completed_veh=completed,
            production_veh_km_h=0.0,
            future_demand_veh=np.zeros(4),
            trips_generated_veh=self.generated,
            trips_finished_veh=self.finished,
            done=bool(done),
        )

    def summary(self) -> PlantSummary:
        return PlantSummary(
            self.tts_h, self.tts_h, 0.0, self.generated, self.finished, self.k * 96.0, self.clipped, status=self.status
        )

    def close(self) -> None:
        pass


class LosesAVehicle(ToyPlant):
    """In cycle 3 one vehicle inside vanishes, never completed; the episode still ends as done."""

    def step(self, metering_rate_veh_h):
        obs = super().step(metering_rate_veh_h)
        if self.k == 3 and self.inside >= 1:
            self.inside -= 1
            obs = dataclasses.replace(obs, accumulation_veh=self.inside)
        return obs


class SkipsTheClip(ToyPlant):
    def step(self, metering_rate_veh_h):
        clipped = self.clipped
        obs = super().step(metering_rate_veh_h)
        self.clipped = clipped
        return obs


class NotDeterministic(ToyPlant):
    """Its production reading depends on how often it was reset (unseeded state)."""

    resets = 0

    def reset(self, seed: int) -> Observation:
        NotDeterministic.resets += 1
        return super().reset(seed)

    def _observe(self, completed: float) -> Observation:
        return dataclasses.replace(super()._observe(completed), production_veh_km_h=float(self.resets))


PLANTS = {  # every registered plant through its registered builder, and a toy with a known answer
    "macro": lambda: build_plant("macro", SMALL, calibration="placeholder"),
    "macro calibrated": lambda: build_plant("macro", Scenario(), calibration="shipped"),
    "toy": lambda: ToyPlant(SMALL),
    "micro": lambda: build_plant("micro", SMALL_GRID),
    "meso": lambda: build_plant("meso", SMALL_GRID),
}


def test_every_registered_plant_is_checked():
    assert set(REGISTRY.names("plant")) <= set(PLANTS)


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.micro) if n in ("micro", "meso") else n for n in PLANTS]
)
def test_every_plant_keeps_the_contract(name):
    check_plant(PLANTS[name]())


@pytest.mark.parametrize(
    ("plant", "needle"),
    [
        (LosesAVehicle, "a completed episode finished"),
        (SkipsTheClip, "clipped_actions = 0"),
        (NotDeterministic, "another observation"),
    ],
)
def test_a_broken_plant_fails_the_check(plant, needle):
    with pytest.raises(PlantContractError, match=needle):
        check_plant(plant(SMALL))
