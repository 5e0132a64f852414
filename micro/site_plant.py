"""The microscopic plant on an imported site: the user's network and trips in SUMO, its gates metered.

The network is the site's with a meter across every metered gate
(:func:`micro.site_meters.build_metered_network`); the trips are the site's seeded draw at the
scenario's demand scale (:func:`perimeter_dual.core.site_demand.site_demand`), routed by SUMO as
the user's files ask. Meters are driven as the study grid's are (:mod:`micro.meters`: whole
vehicles per cycle, the remainder carried on, one vehicle per lane per release slot); lanes a
car may not use stay green.

Sensing is once per control cycle, from subscriptions (no per-vehicle calls): the accumulation is
the vehicles on the region's edges and on the junction lanes that lead into it (where they are),
the production their count times their mean speed, a gate's queue the vehicles on its upstream
piece plus those waiting to be inserted there; a meter's release is its induction loops'
interval count. TTS is SUMO's tripinfo (with unfinished trips and the wait to enter), its
inside share the region's vehicle-seconds from edgeData. Time is counted from the start of the
site's demand window. One plant per process, as :class:`micro.plant.MicroPlant`.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from micro.episode import MicroOptions, episode_directory
from micro.meters import meter_phases, npc_phases, release_counts
from micro.plant import _ACTIVE, release_failed_sumo, set_programme, sumo_teleports
from micro.site_loading import write_routes
from micro.site_meters import METER_SUFFIX, MeteredNetwork, build_metered_network, meter_link_states
from micro.sumo_tools import sumo_binary
from perimeter_dual.core.demand import OD_CLASSES
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site_demand import draw_seed, site_demand
from perimeter_dual.core.types import EpisodeStatus, Observation, PlantSummary, validate_action

__all__ = ["SiteMicroPlant"]

_VEHICLES, _SPEED = 16, 17  # libsumo.constants.LAST_STEP_VEHICLE_NUMBER, LAST_STEP_MEAN_SPEED


class SiteMicroPlant:
    """SUMO on an imported site, stepped one control cycle at a time (the Plant protocol; see
    :class:`micro.plant.MicroPlant` for the statuses). ``options``: the :class:`MicroOptions`
    that apply to a user's network (``time_to_teleport_s``, ``meter_green_s``, ``stall_cycles``,
    ``step_length_s``, ``cache_dir``, ``keep_files``); routing is as the user's files ask."""

    fidelity = "micro"
    mode = "micro"

    def __init__(self, scenario: Scenario, *, options: MicroOptions | None = None) -> None:
        if not isinstance(scenario, Scenario) or not isinstance(scenario.site, ImportedSite):
            raise TypeError("SiteMicroPlant runs a Scenario on an ImportedSite (the grid site runs on MicroPlant)")
        self.scenario = scenario
        self.options = options or MicroOptions()
        self.status: EpisodeStatus | None = None
        self._running = False
        self._dir: Path | None = None
        self._final: PlantSummary | None = None

    # -- lifecycle ------------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        """Start replication ``seed``: draw the trips, write the episode's files, start SUMO."""
        import libsumo

        self.close()
        if _ACTIVE:
            raise RuntimeError("libsumo runs one simulation per process and another plant holds it; close it first")
        site, s = self.scenario.site, self.scenario
        self._demand = site_demand(site, s.demand_scale, seed)
        self._network = self._build_network()
        self._dir = episode_directory("micro", keep=self.options.keep_files)
        args = self._sumo_args = self._write_files(seed)
        try:
            libsumo.start([str(sumo_binary("sumo")), *args])
        except Exception as exc:  # libsumo's own error type on a bad input
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None
            raise RuntimeError(f"SUMO could not start the site {site.name}: {exc}") from exc
        _ACTIVE.append(self._dir.name)
        self._running, self._final, self.status = True, None, EpisodeStatus.RUNNING
        self._subscribe()
        self._begin_s = site.demand_window_s[0]
        self._t = 0.0
        n = site.n_feeders
        self._remainder, self._commanded, self._released = np.zeros(n), np.zeros(n), np.zeros(n)
        self._rotation, self._npc, self._arrived, self._idle_cycles = 0, None, 0, 0
        self._tts_integral_s, self._present_prev, self._max_accumulation, self._clipped = 0.0, 0.0, 0.0, 0
        self._wall_start = time.perf_counter()
        return self._observe(completed=0.0)

    def _build_network(self) -> MeteredNetwork:
        return build_metered_network(self.scenario.site, cache_dir=self.options.cache_dir)

    def _write_files(self, seed: int) -> list[str]:
        """The routes, the meters' loops and the region's edgeData; returns SUMO's arguments."""
        assert self._dir is not None
        s, net = self.scenario, self._network
        split = {g.edge: f"{g.edge}{METER_SUFFIX}" for g in s.site.metered_gates}
        split |= {e: f"{e}{METER_SUFFIX}" for e in net.boundary_edges}
        write_routes(self._demand, self._dir / "routes.rou.xml", split_edges=split)
        period = f"{s.control_cycle_s:g}"
        meters = [("pd_rel", net.released_edges, net.car_lanes)]
        meters.append(("pd_brel", net.boundary_released_edges, net.boundary_car_lanes))
        loops = [
            f'  <inductionLoop id="{prefix}{k}_{lane}" lane="{edge}_{lane}" pos="0.5" period="{period}" file="NUL"/>'
            for prefix, released, car_lanes in meters
            for k, (edge, links) in enumerate(zip(released, car_lanes))
            for lane in range(len(links))
            if links[lane] >= 0
        ]
        (self._dir / "plant.add.xml").write_text(
            "<additional>\n"
            + "\n".join(loops)
            + f'\n  <edgeData id="pd_all" period="1e9" file="{self._dir / "edgedata.xml"}" '
            'withInternal="true" excludeEmpty="true"/>\n</additional>\n'
        )
        o = self.options
        sumo_seed = draw_seed(s.site, s.demand_scale, seed, "sumo") % (2**31 - 1)
        return [
            "-n", str(net.net), "-r", str(self._dir / "routes.rou.xml"), "-a", str(self._dir / "plant.add.xml"),
            "-b", f"{s.site.demand_window_s[0]:g}", "--seed", str(sumo_seed),
            "--tripinfo-output", str(self._dir / "tripinfo.xml"), "--tripinfo-output.write-unfinished", "true",
            "--summary-output", str(self._dir / "summary.xml"), "--step-length", f"{o.step_length_s:g}",
            "--time-to-teleport", f"{o.time_to_teleport_s:g}", "--xml-validation", "never",
            "--no-step-log", "true", "--no-warnings", "true", *s.site.sumo_args,
        ]  # fmt: skip

    def _subscribe(self) -> None:
        import libsumo

        site = self.scenario.site
        self._counted = list(self._network.counted_edges)
        for edge in self._counted:
            libsumo.edge.subscribe(edge, (_VEHICLES, _SPEED))
        self._gate_edges = [g.edge for g in site.metered_gates]
        for edge in self._gate_edges:
            libsumo.edge.subscribe(edge, (_VEHICLES,))
        self._loops = [
            [f"pd_rel{k}_{lane}" for lane in range(len(links)) if links[lane] >= 0]
            for k, links in enumerate(self._network.car_lanes)
        ]

    def close(self) -> None:
        """End the simulation (flushing SUMO's outputs) and remove the episode's files."""
        if self._running:
            self._finish(EpisodeStatus.TRUNCATED if self.status is EpisodeStatus.RUNNING else self.status)
        if self._dir is not None and not self.options.keep_files:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    # -- stepping -------------------------------------------------------------------------
    def step(self, metering_rate_veh_h: np.ndarray | None) -> Observation:
        """Apply the metering rates [veh/h] for one control cycle (None: no perimeter control)."""

        if not self._running:
            raise RuntimeError(
                f"step() needs a running episode (status {self.status or 'none'}); call reset(seed) first"
            )
        s = self.scenario
        rate, clipped = validate_action(metering_rate_veh_h, s)
        self._clipped += clipped
        self._program_meters(rate)
        completed, released = self._advance()
        if rate is not None:
            self._released += released
        return self._end_if_over(self._observe(completed=float(completed)), completed)

    def _advance(self) -> tuple[int, np.ndarray]:
        """Simulate one control cycle; the trips completed in it and each gate meter's releases."""
        import libsumo

        t_end = self._t + self.scenario.control_cycle_s
        try:
            libsumo.simulationStep(self._begin_s + t_end)
        except Exception as exc:  # SUMO's own error
            self._fail(exc)
            raise RuntimeError(f"SUMO failed in the cycle ending at t = {t_end:.0f} s: {exc}") from exc
        self._t = t_end
        released = np.array(
            [sum(libsumo.inductionloop.getLastIntervalVehicleNumber(d) for d in dets) for dets in self._loops],
            dtype=float,
        )
        arrived = int(libsumo.simulation.getParameter("", "stats.vehicles.inserted")) - int(
            libsumo.simulation.getParameter("", "stats.vehicles.running")
        )
        completed, self._arrived = arrived - self._arrived, arrived
        return completed, released

    def _program_meters(self, rate: np.ndarray | None) -> None:
        s, net = self.scenario, self._network
        cycle = s.control_cycle_s
        if rate is None:
            if self._npc is not True:
                for meter, links in zip(net.meters, net.car_lanes):
                    self._set_programme(meter, [(d, "G" * len(links)) for d, _ in npc_phases(cycle, 1)])
                self._npc = True
            return
        counts, self._remainder = release_counts(rate, cycle, self._remainder)
        for k, (meter, gate) in enumerate(zip(net.meters, s.site.metered_gates)):
            phases = meter_phases(
                int(counts[k]), cycle, gate.lanes, self.options.meter_green_s, self._rotation % gate.lanes
            )
            self._set_programme(meter, [(d, meter_link_states(st, net.car_lanes[k])) for d, st in phases])
        self._rotation += 1
        self._npc = False
        self._commanded += counts

    @staticmethod
    def _set_programme(tls: str, phases: list[tuple[float, str]]) -> None:
        set_programme(tls, phases)

    def _observe(self, *, completed: float) -> Observation:
        import libsumo

        s, site = self.scenario, self.scenario.site
        results = libsumo.edge.getAllSubscriptionResults()
        counts = np.array([results.get(e, {}).get(_VEHICLES, 0) for e in self._counted], dtype=float)
        speeds = np.array([max(results.get(e, {}).get(_SPEED, 0.0), 0.0) for e in self._counted], dtype=float)
        accumulation = float(counts.sum())
        queue = np.array(
            [results.get(e, {}).get(_VEHICLES, 0) + len(libsumo.edge.getPendingVehicles(e)) for e in self._gate_edges],
            dtype=float,
        )
        departs = self._demand.depart_s
        t = self._t
        generated = float(np.searchsorted(departs, t, side="right"))
        upcoming = (departs > t) & (departs <= t + s.control_cycle_s)
        future = np.bincount(self._demand.od_class[upcoming], minlength=len(OD_CLASSES)).astype(float)
        self._max_accumulation = max(self._max_accumulation, accumulation)
        n = len(departs)
        return Observation(
            time_s=t,
            accumulation_veh=accumulation,
            inner_density_veh_km=accumulation / site.inner_link_length_km,
            feeder_density_veh_km=float(queue.sum()) / site.feeder_link_length_km,
            feeder_queue_veh=queue,
            trips_completed_veh=completed,
            production_veh_km_h=float(counts @ speeds) * 3.6,
            future_demand_veh=future,
            trips_generated_veh=generated,
            trips_finished_veh=float(self._arrived),
            done=bool(generated >= n and self._arrived >= n),
        )

    def _end_if_over(self, obs: Observation, completed: int) -> Observation:
        if self._cut_short(obs.trips_generated_veh - obs.trips_finished_veh, completed, obs.done):
            obs = dataclasses.replace(obs, truncated=True)
        return obs

    def _cut_short(self, present: float, completed: int, done: bool) -> bool:
        """Account the cycle and end the episode when it is over; True when it was cut short
        (stalled or at the episode cap), False when it completed or goes on."""
        self._tts_integral_s += 0.5 * (self._present_prev + present) * self.scenario.control_cycle_s
        self._present_prev = present
        self._idle_cycles = self._idle_cycles + 1 if (completed == 0 and present > 0) else 0
        if done:
            self._finish(EpisodeStatus.COMPLETED)
        elif self._idle_cycles >= self.options.stall_cycles:
            self._finish(EpisodeStatus.STALLED)
            return True
        elif self._t >= self.scenario.episode_cap_s - 1e-9:
            self._finish(EpisodeStatus.TRUNCATED)
            return True
        return False

    # -- accounting -----------------------------------------------------------------------
    def _teleports(self) -> dict[str, int]:
        return sumo_teleports()

    def _fail(self, exc: BaseException) -> None:
        self._running = False
        release_failed_sumo()
        self.status = EpisodeStatus.FAILED
        self._final = self._summary(EpisodeStatus.FAILED, float("nan"), float("nan"), message=f"SUMO failed: {exc}")

    def _finish(self, status: EpisodeStatus) -> None:
        import libsumo

        teleports = self._teleports()
        try:
            libsumo.close()
        finally:
            self._running = False
            _ACTIVE.clear()
        self.status = status
        tts_s = self._tripinfo_tts()
        inside_s = self._inside_seconds()
        wall = time.perf_counter() - self._wall_start
        message = (
            f"no trip completed for {self.options.stall_cycles} cycles with vehicles present"
            if status is EpisodeStatus.STALLED
            else ""
        )
        cycles_h = self.scenario.control_cycle_s / 3600.0
        extra = {
            "tts_integral_h": self._present_seconds() / 3600.0,
            "max_accumulation_veh": self._max_accumulation,
            "wall_s": wall,
            "meter_commanded_veh": float(self._commanded.sum()),
            "meter_released_veh": float(self._released.sum()),
            "metered_gates": float(self.scenario.site.n_feeders),
            "control_cycle_h": cycles_h,
        }
        self._final = self._summary(
            status, tts_s / 3600.0, inside_s / 3600.0, teleports=teleports, message=message, extra=extra
        )

    def _summary(self, status: EpisodeStatus, tts_h: float, inside_h: float, **more) -> PlantSummary:
        return PlantSummary(
            tts_h=tts_h,
            tts_inside_h=inside_h,
            tts_outside_h=tts_h - inside_h,
            trips_generated=float(np.searchsorted(self._demand.depart_s, self._t, side="right")),
            trips_completed=float(self._arrived),
            simulated_s=self._t,
            clipped_actions=self._clipped,
            status=status,
            **more,
        )

    def _tripinfo_tts(self) -> float:
        """TTS [s] of every generated trip: time in the network plus the wait to enter; a trip never
        loaded waited from its departure time to the end."""
        assert self._dir is not None
        departs = {v.get("id"): d for v, d in zip(self._demand.vehicles, self._demand.depart_s)}
        total = 0.0
        for _, elem in ET.iterparse(self._dir / "tripinfo.xml"):
            if elem.tag != "tripinfo":
                continue
            vehicle = elem.get("id", "")
            if float(elem.get("depart", "-1")) < 0:  # loaded, never inserted: waited to enter
                total += self._t - departs[vehicle]
            else:
                total += float(elem.get("departDelay", "0")) + float(elem.get("duration", "0"))
            departs.pop(vehicle, None)
            elem.clear()
        return total + sum(self._t - d for d in departs.values() if d <= self._t)  # never loaded

    def _inside_seconds(self) -> float:
        """Vehicle-seconds on the region's edges and the junction lanes leading into it (edgeData)."""
        assert self._dir is not None
        counted, total = set(self._counted), 0.0
        for _, elem in ET.iterparse(self._dir / "edgedata.xml"):
            if elem.tag == "edge" and elem.get("id") in counted:
                total += float(elem.get("sampledSeconds", "0"))
        return total

    def _present_seconds(self) -> float:
        """Vehicle-seconds of the vehicles running or waiting to enter (SUMO's per-step summary)."""
        assert self._dir is not None
        total, dt = 0.0, self.options.step_length_s
        for _, elem in ET.iterparse(self._dir / "summary.xml"):
            if elem.tag == "step":
                total += (float(elem.get("running", "0")) + float(elem.get("waiting", "0"))) * dt
                elem.clear()
        return total

    def summary(self) -> PlantSummary:
        """The episode's accounting: SUMO's outputs once it has ended; while it runs, TTS is the
        integral of the vehicles present so far."""
        if self._final is not None:
            return self._final
        if not self._running:
            raise RuntimeError("summary() needs an episode; call reset(seed) first")
        return self._summary(
            EpisodeStatus.RUNNING, self._tts_integral_s / 3600.0, float("nan"), teleports=self._teleports()
        )

    @property
    def metered_network(self) -> MeteredNetwork:
        return self._network

    @property
    def sumo_args(self) -> list[str]:
        """The arguments the last episode started SUMO with (its files kept with ``keep_files``)."""
        return list(self._sumo_args)

    def __enter__(self) -> SiteMicroPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
