"""The macroscopic plant: the NTM stepped in sub-steps inside each control cycle.

:class:`BatchMacroPlant` steps many independent episodes at once (one numpy evaluation of the
NTM per sub-step for the whole batch); :class:`MacroPlant` is a batch of one behind the core's
Plant protocol.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from macro.ntm import RegionModel, StackedRegionModel, default_region_model, ntm_substep
from perimeter_dual.core.demand import OD_CLASSES, DemandProfile, replication_rng, sample_trips
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import EpisodeStatus, Observation, PlantSummary, validate_action

__all__ = ["MODEL_VERSION", "BatchMacroPlant", "EpisodeVariant", "MacroOptions", "MacroPlant"]

#: The macro plant's model version: bump it with any change to its dynamics (the NTM, the
#: demand binning, the accounting). Stored runs are keyed by it, so a bump reruns macro runs.
MODEL_VERSION = 1

#: Vehicles left in the macro plant below which an episode counts as finished (the fluid model
#: keeps fractions of vehicles; half a vehicle rounds to none).
REMAINING_TOLERANCE_VEH = 0.5
_DEMAND_SOURCES = ("trips", "expected")


@dataclass(frozen=True)
class MacroOptions:
    """Options of the macro plant.

    ``substep_s``: integration step [s]; the control cycle must be a whole number of sub-steps.
    ``demand``: "trips" bins the replication's sampled trips (the same trips the micro plant
    inserts, so totals vary by seed); "expected" uses the demand profile's mean rates.
    ``scatter_sigma``: standard deviation of a multiplicative lognormal factor on G(N), drawn
    once per control cycle from the replication's seed (0 = the deterministic MFD).
    """

    substep_s: float = 12.0
    demand: str = "trips"
    scatter_sigma: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.substep_s) and self.substep_s > 0):
            raise ValueError(f"MacroOptions.substep_s must be > 0 s; got {self.substep_s!r}")
        if self.demand not in _DEMAND_SOURCES:
            raise ValueError(f"MacroOptions.demand must be one of {_DEMAND_SOURCES}; got {self.demand!r}")
        if not (math.isfinite(self.scatter_sigma) and 0 <= self.scatter_sigma < 2):
            raise ValueError(f"MacroOptions.scatter_sigma must be in [0, 2); got {self.scatter_sigma!r}")


@dataclass(frozen=True)
class EpisodeVariant:
    """What one episode of a batch draws instead of the plant's own: a region model (an
    ensemble member) and the demand's scale and peakedness. None keeps the plant's value."""

    model: RegionModel | None = None
    demand_scale: float | None = None
    peakedness: float | None = None

    def scenario_for(self, scenario: Scenario) -> Scenario:
        """The episode's scenario: ``scenario`` with this variant's demand (validated by Scenario)."""
        changes = {
            k: v for k, v in (("demand_scale", self.demand_scale), ("peakedness", self.peakedness)) if v is not None
        }
        return scenario.replace(**changes) if changes else scenario


class BatchMacroPlant:
    """B independent macro episodes stepped together.

    Arrays have a leading batch axis: accumulation (B,), feeder queues (B, M). ``model``: as
    :class:`MacroPlant`'s (None: the placeholder). ``reset(seeds, variants)`` may give each
    episode its own region model and demand (:class:`EpisodeVariant`, e.g. to train across a
    calibration's ensemble); the batch is still one numpy evaluation per sub-step
    (:class:`macro.ntm.StackedRegionModel`).
    """

    fidelity = "macro"

    def __init__(self, scenario: Scenario, model: RegionModel | None = None, options: MacroOptions | None = None):
        self.scenario = scenario
        self.model = model if model is not None else default_region_model()
        self.options = options if options is not None else MacroOptions()
        ratio = scenario.control_cycle_s / self.options.substep_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"MacroOptions.substep_s ({self.options.substep_s} s) must divide the control cycle "
                f"({scenario.control_cycle_s} s) into a whole number of sub-steps"
            )
        self.substeps_per_cycle = round(ratio)
        self.profile = DemandProfile(scenario)
        self._seeds: np.ndarray | None = None

    # -- episode ----------------------------------------------------------------------------
    def reset(self, seeds: np.ndarray | list[int], variants: Sequence[EpisodeVariant] | None = None) -> Observation:
        """Start one episode per replication seed; ``variants`` (one per seed): each episode's own
        region model and demand (None: the plant's for every episode)."""
        seeds = np.asarray(seeds)
        if seeds.ndim != 1 or seeds.size == 0:
            raise ValueError(f"seeds must be a non-empty 1-D list of integers; got shape {seeds.shape}")
        s, b, m = self.scenario, seeds.size, self.scenario.site.n_feeders
        self._set_variants(variants, b)
        # Arrivals are binned per control cycle and spread evenly over its sub-steps, and only
        # over the cycles that have demand (memory stays small for large batches).
        self.n_demand_cycles = min(s.n_control_cycles, int(np.ceil(s.demand_duration_s / s.control_cycle_s - 1e-9)))
        self._bin_demand(seeds)
        self._endo /= self.substeps_per_cycle
        self._exo /= self.substeps_per_cycle
        if self.options.scatter_sigma > 0:
            sigma = self.options.scatter_sigma
            self._scatter = np.stack(
                [
                    replication_rng(s, int(seed), "macro-scatter").lognormal(-0.5 * sigma**2, sigma, s.n_control_cycles)
                    for seed in seeds.tolist()
                ]
            )
        else:
            self._scatter = None
        self._no_endo, self._no_exo = np.zeros(b), np.zeros((b, m))
        self._seeds = seeds
        self.cycle = 0
        self.accumulation = np.zeros(b)
        self.queue = np.zeros((b, m))
        self.inner_backlog = np.zeros(b)
        self.peak_accumulation = np.zeros(b)  # the running maximum of N: the hysteresis' memory
        self.generated = np.zeros(b)
        self.completed = np.zeros(b)
        self.tts_inside_h = np.zeros(b)
        self.tts_outside_h = np.zeros(b)
        self.finished = np.zeros(b, dtype=bool)
        self.finish_time_s = np.full(b, np.nan)
        self.clipped_actions = np.zeros(b, dtype=int)
        return self._observe(np.zeros(b), np.zeros(b))

    def _set_variants(self, variants: Sequence[EpisodeVariant] | None, b: int) -> None:
        """The episodes' scenarios and the region model the NTM steps (the plant's own, or one per episode)."""
        if variants is not None and len(variants) != b:
            raise ValueError(f"variants: need one per seed ({b}); got {len(variants)}")
        variants = list(variants) if variants is not None else [EpisodeVariant()] * b
        self._scenarios = [v.scenario_for(self.scenario) for v in variants]
        self._profiles = {sc: DemandProfile(sc) for sc in dict.fromkeys(self._scenarios)}
        self._future = None
        if len(self._profiles) > 1:  # each episode's n_ij at every cycle start, computed once: (cycles + 1, B, 4)
            s = self.scenario
            t = np.arange(s.n_control_cycles + 1) * s.control_cycle_s
            by = {sc: p.future_demand(t) for sc, p in self._profiles.items()}
            self._future = np.stack([by[sc] for sc in self._scenarios], axis=1)
        models = [v.model if v.model is not None else self.model for v in variants]
        self._step_model = self.model if all(mod is self.model for mod in models) else StackedRegionModel(models)
        # the peak of N is carried only where a model's unloading branch reads it
        self._carries_peak = any(mod.hysteresis is not None for mod in models)

    def _bin_demand(self, seeds: np.ndarray) -> None:
        """Each episode's arrivals per control cycle (its own scenario's trips, or expected rates)."""
        b, m, cycle_s = seeds.size, self.scenario.site.n_feeders, self.scenario.control_cycle_s
        # cycle-major, so each cycle's slice is contiguous (same sums for any batch size)
        self._endo = np.zeros((self.n_demand_cycles, b))
        self._exo = np.zeros((self.n_demand_cycles, b, m))
        t = np.arange(self.n_demand_cycles) * cycle_s
        for i, (seed, scenario) in enumerate(zip(seeds.tolist(), self._scenarios)):
            if self.options.demand == "trips":
                trips = sample_trips(scenario, int(seed), sort=False)
                self._endo[:, i], self._exo[:, i] = trips.counts_per_bin(cycle_s, self.n_demand_cycles, m)
            else:
                profile = self._profiles[scenario]
                expected = profile.cumulative(t + cycle_s) - profile.cumulative(t)
                self._endo[:, i] = expected[:, OD_CLASSES.index("22")]
                shares = np.asarray(scenario.feeder_demand_shares())  # uniform unless the scenario skews it
                self._exo[:, i] = expected[:, OD_CLASSES.index("12")][:, None] * shares

    @property
    def batch_size(self) -> int:
        if self._seeds is None:
            raise RuntimeError("reset() the plant before use")
        return int(self._seeds.size)

    @property
    def time_s(self) -> float:
        return self.cycle * self.scenario.control_cycle_s

    @property
    def remaining_veh(self) -> np.ndarray:
        """Vehicles generated and not yet completed: inside, queued at meters, in the inner backlog."""
        return self.accumulation + self.queue.sum(axis=1) + self.inner_backlog

    @property
    def truncated(self) -> bool:
        return self.cycle >= self.scenario.n_control_cycles

    def step(self, metering_rate_veh_h: np.ndarray | None) -> Observation:
        self._check_steppable()
        effective = self._effective_rates(metering_rate_veh_h)
        if self.cycle < self.n_demand_cycles:
            endo, exo = self._endo[self.cycle], self._exo[self.cycle]
        else:
            endo, exo = self._no_endo, self._no_exo
        completed_cycle, production = self._advance_region(effective, endo, exo)
        self.generated += (endo + exo.sum(axis=1)) * self.substeps_per_cycle
        self.completed += completed_cycle
        self.cycle += 1
        self._mark_finished(self.remaining_veh)
        return self._observe(completed_cycle, production)

    def _check_steppable(self) -> None:
        if self._seeds is None:
            raise RuntimeError("reset() the plant before step()")
        if self.truncated:
            raise RuntimeError(f"the episode reached its cap ({self.scenario.episode_cap_s} s); reset() first")

    def _mark_finished(self, remaining: np.ndarray) -> None:
        """Episodes past their demand with less than half a vehicle left finish now."""
        newly = (~self.finished) & (self.cycle >= self.n_demand_cycles) & (remaining < REMAINING_TOLERANCE_VEH)
        self.finish_time_s[newly] = self.time_s
        self.finished |= newly

    def _effective_rates(self, metering_rate_veh_h: np.ndarray | None) -> np.ndarray:
        """Each episode's meter rates (B, M) after the bounds and the feeders' entry capacity
        (None: every feeder at its entry capacity); counts the clipped ones."""
        s, b, m = self.scenario, self.batch_size, self.scenario.site.n_feeders
        entry_capacity = np.broadcast_to(
            np.asarray(self._step_model.entry_capacity_veh_h, dtype=float)[..., None], (b, m)
        )
        if metering_rate_veh_h is None:
            return entry_capacity.copy()
        rate, _ = validate_action(metering_rate_veh_h, s)
        if rate.ndim > 2 or (rate.ndim == 2 and rate.shape[0] not in (1, b)):
            raise ValueError(f"metering_rate_veh_h must have shape ({m},) or ({b}, {m}); got {rate.shape}")
        raw = np.broadcast_to(np.asarray(metering_rate_veh_h, dtype=float), (b, m))
        rate = np.broadcast_to(rate, (b, m))
        low, high = s.rate_bounds_veh_h()
        self.clipped_actions += np.count_nonzero((raw < low - 1e-9) | (raw > high + 1e-9), axis=1)
        return np.minimum(rate, entry_capacity)

    def _advance_region(
        self, effective: np.ndarray, endo: np.ndarray, exo: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """One control cycle of the NTM in sub-steps (arrivals per sub-step ``endo`` (B,) and
        ``exo`` (B, M)); returns the trips completed and the mean production of each episode."""
        b, model = self.batch_size, self._step_model
        factor = 1.0 if self._scatter is None else self._scatter[:, self.cycle]
        completed_cycle = np.zeros(b)
        production_cycle = np.zeros(b)
        # a finished episode stays as it finished while the rest of the batch runs on
        active = ~self.finished
        factor = factor * active
        for _ in range(self.substeps_per_cycle):
            out = ntm_substep(
                self.accumulation,
                self.queue,
                self.inner_backlog,
                endo,
                exo,
                effective,
                self.options.substep_s,
                model,
                completion_factor=factor,
                peak_accumulation_veh=self.peak_accumulation if self._carries_peak else None,
            )
            self.accumulation = np.where(active, np.maximum(out.accumulation_veh, 0.0), self.accumulation)
            self.queue = np.where(active[:, None], np.maximum(out.feeder_queue_veh, 0.0), self.queue)
            self.inner_backlog = np.where(active, np.maximum(out.inner_backlog_veh, 0.0), self.inner_backlog)
            if self._carries_peak:  # the model's own update (a fading memory relaxes it)
                self.peak_accumulation = np.where(active, out.peak_accumulation_veh, self.peak_accumulation)
            completed_cycle += out.completed_veh
            # G(N) from the transition itself: the MFD is evaluated once per sub-step
            production_cycle += out.trip_completion_veh_h * model.trip_length_km
            self.tts_inside_h += np.where(active, out.vehicle_hours_inside, 0.0)
            self.tts_outside_h += np.where(active, out.vehicle_hours_outside, 0.0)
        return completed_cycle, production_cycle / self.substeps_per_cycle

    def _observe(self, completed_cycle: np.ndarray, production: np.ndarray) -> Observation:
        s = self.scenario
        b = self.batch_size
        return Observation(
            time_s=self.time_s,
            accumulation_veh=self.accumulation.copy(),
            inner_density_veh_km=self.accumulation / s.site.inner_link_length_km,
            feeder_density_veh_km=self.queue.sum(axis=1) / s.site.feeder_link_length_km,
            feeder_queue_veh=self.queue.copy(),
            trips_completed_veh=completed_cycle,
            production_veh_km_h=production,
            future_demand_veh=self._future_demand(b),
            trips_generated_veh=self.generated.copy(),
            trips_finished_veh=self.completed.copy(),
            done=self.finished.copy(),
            truncated=~self.finished & self.truncated,
        )

    def _future_demand(self, b: int) -> np.ndarray:
        """n_ij over the next cycle, (B, 4): each episode's own demand profile."""
        if self._future is not None:
            return self._future[self.cycle].copy()
        [profile] = self._profiles.values()
        return np.broadcast_to(profile.future_demand(self.time_s), (b, 4)).copy()

    def summaries(self) -> list[PlantSummary]:
        """One summary per episode of the batch."""
        out = []
        for i in range(self.batch_size):
            if self.finished[i]:
                status = EpisodeStatus.COMPLETED
            else:
                status = EpisodeStatus.TRUNCATED if self.truncated else EpisodeStatus.RUNNING
            out.append(
                PlantSummary(
                    tts_h=float(self.tts_inside_h[i] + self.tts_outside_h[i]),
                    tts_inside_h=float(self.tts_inside_h[i]),
                    tts_outside_h=float(self.tts_outside_h[i]),
                    trips_generated=float(self.generated[i]),
                    trips_completed=float(self.completed[i]),
                    simulated_s=float(self.finish_time_s[i]) if self.finished[i] else self.time_s,
                    clipped_actions=int(self.clipped_actions[i]),
                    teleports={},
                    status=status,
                    extra={
                        "remaining_veh": float(self.remaining_veh[i]),
                        "inner_backlog_veh": float(self.inner_backlog[i]),
                    },
                )
            )
        return out

    def close(self) -> None:
        self._seeds = None


class MacroPlant:
    """The macro plant behind the Plant protocol (a batch of one).

    ``model``: the region model (None: the uncalibrated placeholder,
    :func:`macro.ntm.default_region_model`). By name, with the package's one default (the
    shipped calibration where it fits the network): ``perimeter_dual.experiments.factory.
    build_plant("macro", scenario)``, or ``macro.calibration_file.resolve(name, scenario).model``.
    """

    fidelity = "macro"

    def __init__(self, scenario: Scenario, model: RegionModel | None = None, options: MacroOptions | None = None):
        self.scenario = scenario
        self._batch = BatchMacroPlant(scenario, model, options)

    @property
    def model(self) -> RegionModel:
        return self._batch.model

    def reset(self, seed: int) -> Observation:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer; got {seed!r}")
        return _unbatch(self._batch.reset([seed]))

    def step(self, metering_rate_veh_h: np.ndarray | None) -> Observation:
        return _unbatch(self._batch.step(metering_rate_veh_h))

    def summary(self) -> PlantSummary:
        return self._batch.summaries()[0]

    def close(self) -> None:
        self._batch.close()


def _unbatch(obs: Observation) -> Observation:
    return Observation(
        time_s=obs.time_s,
        accumulation_veh=float(obs.accumulation_veh[0]),
        inner_density_veh_km=float(obs.inner_density_veh_km[0]),
        feeder_density_veh_km=float(obs.feeder_density_veh_km[0]),
        feeder_queue_veh=obs.feeder_queue_veh[0],
        trips_completed_veh=float(obs.trips_completed_veh[0]),
        production_veh_km_h=float(obs.production_veh_km_h[0]),
        future_demand_veh=obs.future_demand_veh[0],
        trips_generated_veh=float(obs.trips_generated_veh[0]),
        trips_finished_veh=float(obs.trips_finished_veh[0]),
        done=bool(obs.done[0]),
        truncated=bool(obs.truncated[0]),
    )
