"""The macro plant on an imported site: the region's NTM, with the trips' time outside it.

The region is the NTM of :class:`macro.plant.BatchMacroPlant`, fed by each replication's draw of
the site's trips as the trip table maps them (:func:`perimeter_dual.core.site_trips.region_demand`):
a trip departs, drives to the region (its approach, outside), waits at its metered gate or enters
by an inner origin (a departure inside, an open gate), drives inside until the region's MFD
completes it, then drives on outside (its ``after`` time) and arrives; a trip that never enters the
region is outside from departure to arrival. The outside times are the table's times the outside
factor of the demand scale, so the plant's TTS is the whole network's, as SUMO's tripinfo counts it.

Trips generated and finished, and the TTS, count every trip of the draw: the same trips the micro
plant inserts.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from macro.ntm import RegionModel
from macro.plant import BatchMacroPlant, MacroOptions, MacroPlant
from perimeter_dual.core.demand import OD_CLASSES
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site_demand import site_demand
from perimeter_dual.core.site_trips import OutsideFactor, SiteTripTable, region_demand, stack_region_demands
from perimeter_dual.core.types import Observation, PlantSummary

__all__ = ["SiteBatchMacroPlant", "SiteMacroPlant"]


class SiteBatchMacroPlant(BatchMacroPlant):
    """B macro episodes on an imported site (see the module's docstring). ``trips``: the site's
    trip table; ``outside``: the outside factor by demand scale (None: 1, the table's own times)."""

    def __init__(
        self,
        scenario: Scenario,
        model: RegionModel,
        trips: SiteTripTable,
        outside: OutsideFactor | None = None,
        options: MacroOptions | None = None,
    ):
        if not isinstance(scenario.site, ImportedSite):
            raise ValueError("SiteBatchMacroPlant runs on an imported site; the grid's macro plant is BatchMacroPlant")
        if options is not None and options.demand != "trips":
            raise ValueError("MacroOptions.demand must be 'trips' on an imported site (its demand is its trips)")
        trips.check_site(scenario.site, "the site's macro plant")
        super().__init__(scenario, model, options)
        self.trips, self.outside = trips, outside

    def _set_variants(self, variants, b: int) -> None:
        if variants is not None and any(v.peakedness is not None for v in variants):
            raise ValueError("an imported site's demand has no peakedness to vary (its trips are its own)")
        super()._set_variants(variants, b)

    def _bin_demand(self, seeds: np.ndarray) -> None:
        s, m = self.scenario, self.scenario.site.n_feeders
        demands = []
        for seed, scenario in zip(seeds.tolist(), self._scenarios):
            draw = site_demand(s.site, scenario.demand_scale, int(seed))
            factor = 1.0 if self.outside is None else self.outside.at(scenario.demand_scale)
            demands.append(region_demand(draw.depart_s, draw.source, self.trips, m, s.control_cycle_s, factor))
        self.n_demand_cycles = min(s.n_control_cycles, max(d.cycles for d in demands))
        stacked = stack_region_demands(demands, max(d.cycles for d in demands))
        self._site = {k: v[: self.n_demand_cycles] for k, v in stacked.items()}
        self._endo = self._site["inner_arrivals"].copy()
        self._exo = self._site["gate_arrivals"].copy()
        self._after_s = np.array([d.after_s for d in demands])
        delay = math.floor(float(self._after_s.max()) / s.control_cycle_s) + 2
        # trips that left the region, by the cycle they arrive in
        self._pending = np.zeros((s.n_control_cycles + delay + 1, seeds.size))
        self.site_generated = np.zeros(seeds.size)
        self.site_finished = np.zeros(seeds.size)
        self._left_region, self._arrived_after = np.zeros(seeds.size), np.zeros(seeds.size)
        self._travelling = np.zeros(seeds.size)

    @property
    def remaining_veh(self) -> np.ndarray:
        """Trips generated and not yet arrived: outside, queued, inside the region."""
        if not hasattr(self, "site_generated"):
            return super().remaining_veh
        return self.site_generated - self.site_finished

    def step(self, metering_rate_veh_h: np.ndarray | None) -> Observation:
        self._check_steppable()
        effective = self._effective_rates(metering_rate_veh_h)
        c = self.cycle
        if c < self.n_demand_cycles:
            endo, exo = self._endo[c], self._exo[c]
            departures, finished_outside = self._site["departures"][c], self._site["outside_finished"][c]
            outside_h = self._site["outside_h"][c]
        else:
            endo, exo = self._no_endo, self._no_exo
            departures = finished_outside = outside_h = np.zeros(self.batch_size)
        completed, production = self._advance_region(effective, endo, exo)
        active = ~self.finished
        self.generated += (endo + exo.sum(axis=1)) * self.substeps_per_cycle
        self.completed += completed
        self._leave(c, completed)
        self.site_generated += departures
        self.site_finished += finished_outside + self._pending[c]
        self._left_region += completed
        self._arrived_after += self._pending[c]
        approaching = self._site["travelling"][c] if c < self.n_demand_cycles else 0.0
        self._travelling = approaching + self._left_region - self._arrived_after
        self.tts_outside_h += np.where(active, outside_h + completed * self._after_s / 3600.0, 0.0)
        self.cycle += 1
        self._mark_finished(self.remaining_veh)
        return self._observe(completed, production)

    def _leave(self, cycle: int, completed: np.ndarray) -> None:
        """Trips the region completed in ``cycle`` (spread over it) arrive ``after_s`` later."""
        delay = self._after_s / self.scenario.control_cycle_s
        whole, part = np.floor(delay).astype(int), delay - np.floor(delay)
        rows = np.arange(self.batch_size)
        last = self._pending.shape[0] - 1
        np.add.at(self._pending, (np.minimum(cycle + whole, last), rows), completed * (1.0 - part))
        np.add.at(self._pending, (np.minimum(cycle + whole + 1, last), rows), completed * part)

    def _observe(self, completed_cycle: np.ndarray, production: np.ndarray) -> Observation:
        obs = super()._observe(completed_cycle, production)
        if not hasattr(self, "site_generated"):
            return obs
        return dataclasses.replace(
            obs, trips_generated_veh=self.site_generated.copy(), trips_finished_veh=self.site_finished.copy()
        )

    def _future_demand(self, b: int) -> np.ndarray:
        """n_ij over the next cycle, (B, 4): the region's arrivals at the gates (n12) and at its
        inner origins (n22) in the next cycle."""
        out = np.zeros((b, len(OD_CLASSES)))
        c = self.cycle
        if hasattr(self, "_site") and c < self.n_demand_cycles:
            out[:, OD_CLASSES.index("12")] = self._exo[c].sum(axis=1) * self.substeps_per_cycle
            out[:, OD_CLASSES.index("22")] = self._endo[c] * self.substeps_per_cycle
        return out

    def summaries(self) -> list[PlantSummary]:
        out = []
        for i, summary in enumerate(super().summaries()):
            extra = {
                **summary.extra,
                "outside_travelling_veh": float(self._travelling[i]),
                "region_trips_entered": float(self.generated[i]),
                "region_trips_completed": float(self.completed[i]),
            }
            out.append(
                dataclasses.replace(
                    summary,
                    trips_generated=float(self.site_generated[i]),
                    trips_completed=float(self.site_finished[i]),
                    extra=extra,
                )
            )
        return out


class SiteMacroPlant(MacroPlant):
    """The site's macro plant behind the Plant protocol (a batch of one)."""

    def __init__(
        self,
        scenario: Scenario,
        model: RegionModel,
        trips: SiteTripTable,
        outside: OutsideFactor | None = None,
        options: MacroOptions | None = None,
    ):
        self.scenario = scenario
        self._batch = SiteBatchMacroPlant(scenario, model, trips, outside, options)
