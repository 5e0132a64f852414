"""The microscopic plant: the study's testbed in SUMO (libsumo), behind the core's Plant protocol.

One ``simulationStep(t + T)`` per control cycle; sensing reads aggregated counts once per cycle
(vehicle counts per feeder edge, insertion backlog per feeder, induction-loop interval counts,
SUMO's cumulative ``stats.*`` parameters); there is no Python loop over vehicles on the hot path.

TTS comes from SUMO's own trip accounting (``tripinfo`` with ``departDelay`` and unfinished trips)
and the feeder share from SUMO's edge data (vehicle-seconds on the feeder edges); both are
cross-checked against the integral of vehicles present (``extra["tts_integral_h"]``).

libsumo runs one simulation per process: one MicroPlant per process at a time (a second
``reset`` in the same process while another plant runs raises RuntimeError).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from micro.episode import MODES, EpisodeFiles, MicroOptions, episode_directory, write_episode_files
from micro.meters import meter_phases, npc_phases, release_counts
from micro.network import build_network, check_representable
from micro.sumo_tools import sumo_binary
from perimeter_dual.core.demand import ENDOGENOUS, EXOGENOUS, DemandProfile, sample_trips
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import EpisodeStatus, Observation, PlantSummary, validate_action

__all__ = [
    "MODEL_VERSION",
    "RECOVERING_DEMAND_SCALE",
    "MicroPlant",
]

#: The SUMO plant's model version (micro and meso): bump it with any change to the network,
#: the meters, the trips' insertion or the accounting. Stored runs are keyed by it.
MODEL_VERSION = 1

#: The largest demand scale (of the study's 11,000 + 6,000 trips) at which the micro plant,
#: without control, congests well past critical and still recovers with at most 1 % teleports
#: (measured on seeds 1-3 with SUMO 1.28; 0.85 and 0.9 exceed 1 % teleports; see README).
RECOVERING_DEMAND_SCALE = 0.8

_TELEPORT_KINDS = ("jam", "yield", "wrongLane")
_ACTIVE: list[str] = []  # the plant that holds this process's libsumo simulation


def sumo_teleports() -> dict[str, int]:
    """The running simulation's teleports so far, by kind (SUMO's cumulative ``stats.*``)."""
    import libsumo

    return {
        kind: int(float(libsumo.simulation.getParameter("", f"stats.teleports.{kind}") or 0))
        for kind in _TELEPORT_KINDS
    }


def release_failed_sumo() -> None:
    """Release this process's libsumo simulation after SUMO failed (it may already be gone)."""
    import libsumo

    try:
        libsumo.close()
    except Exception:  # already gone; the original error is what matters
        pass
    finally:
        _ACTIVE.clear()


def set_programme(tls: str, phases: list[tuple[float, str]]) -> None:
    """Give signal ``tls`` one static programme of (duration [s], state) phases from now on."""
    import libsumo

    logic = libsumo.trafficlight.Logic("ctl", 0, 0, [libsumo.trafficlight.Phase(d, st) for d, st in phases])
    libsumo.trafficlight.setProgramLogic(tls, logic)


class MicroPlant:
    """The study's testbed in SUMO, stepped one control cycle at a time.

    >>> plant = MicroPlant(scenario, mode="micro")         # nothing starts yet
    >>> obs = plant.reset(seed=1)                           # builds/reuses the net, starts SUMO
    >>> while not obs.done and obs.time_s < scenario.episode_cap_s:
    ...     obs = plant.step(None)                          # None = no perimeter control
    >>> plant.summary(); plant.close()

    ``mode``: "micro" (car following, lane changing) or "meso" (SUMO's mesoscopic queues with
    ``--meso-junction-control`` so signals and meters act). ``options``: :class:`MicroOptions`.
    After each step, ``status`` (an :class:`~perimeter_dual.core.types.EpisodeStatus`; None
    before the first reset) is RUNNING, COMPLETED (every trip completed: the observation's
    ``done``), TRUNCATED (the episode cap was reached) or STALLED (no arrivals for
    ``stall_cycles`` cycles); both of the latter set the observation's ``truncated``, so a runner
    stops and a gymnasium env truncates. FAILED: SUMO raised an error (step() raises
    RuntimeError with SUMO's message, the summary keeps it, and the process's libsumo
    simulation is released).
    """

    def __init__(self, scenario: Scenario, *, mode: str = "micro", options: MicroOptions | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
        if not isinstance(scenario, Scenario):
            raise TypeError(f"scenario must be a Scenario; got {type(scenario).__name__}")
        self.scenario = scenario
        self.mode = mode
        self.fidelity = mode
        self.options = options or MicroOptions()
        check_representable(scenario)  # a grid SUMO cannot be given: refused here, not as a failed episode
        if (
            self.options.meter_green_s
            * math.ceil(scenario.max_rate_veh_h * scenario.control_cycle_s / 3600.0 / scenario.site.feeder_lanes + 1)
            > scenario.control_cycle_s
        ):
            raise ValueError("meter_green_s is too long for max_rate_veh_h within one control cycle")
        self._profile = DemandProfile(scenario)
        self._running = False
        self._files: EpisodeFiles | None = None
        self._final: PlantSummary | None = None
        self.status: EpisodeStatus | None = None  # no episode yet

    # -- lifecycle ------------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        """Start replication ``seed``: sample trips, write the episode's files, start SUMO.

        SUMO reads its trips and writes tripinfo/summary into files: they live in a private
        temporary directory that close() removes (unless ``options.keep_files``).
        """
        import libsumo

        self.close()
        if _ACTIVE:
            raise RuntimeError(
                "libsumo runs one simulation per process and another MicroPlant holds it; close it first "
                "or run episodes in worker processes"
            )
        sumo_binary("sumo")  # a clear error if the wheel is broken
        s = self.scenario
        self._seed = seed
        self._trips = sample_trips(s, seed)
        self._dir = episode_directory(self.mode, keep=self.options.keep_files)
        self._files = write_episode_files(s, seed, mode=self.mode, options=self.options, directory=self._dir)
        self._network = build_network(s, timing=self.options.signal_timing, cache_dir=self.options.cache_dir)
        lay = self._network.layout
        try:
            libsumo.start([str(sumo_binary("sumo")), *self._files.sumo_args])
        except Exception as exc:  # libsumo raises its own error type on a bad config
            shutil.rmtree(self._dir, ignore_errors=True)
            self._files = None
            raise RuntimeError(f"SUMO could not start: {exc}") from exc
        _ACTIVE.append(self._dir.name)
        self._running = True
        self._final = None
        self.status = EpisodeStatus.RUNNING
        self._wall_start = time.perf_counter()
        self._t = 0.0
        lanes = s.site.feeder_lanes
        self._meter_det = [[f"m{f}_{lane}" for lane in range(lanes)] for f in range(s.site.n_feeders)]
        self._prod_det: list[str] = []
        self._prod_len_km: list[float] = []
        for edge in lay.grid_edges:
            length_km = libsumo.lane.getLength(f"{edge}_0") / 1000.0
            for lane in range(lanes):
                self._prod_det.append(f"p_{edge}_{lane}")
                self._prod_len_km.append(length_km)
        self._prod_len = np.asarray(self._prod_len_km)
        self._feeder_edges = lay.feeder_up_edges + lay.feeder_dn_edges
        self._remainder = np.zeros(s.site.n_feeders)
        self._lane_rotation = 0
        self._commanded_veh = np.zeros(s.site.n_feeders)
        self._released_veh = np.zeros(s.site.n_feeders)
        self._metered_cycles = 0
        self._clipped = 0
        self._arrived = 0
        self._cycles_without_arrival = 0
        self._tts_integral_s = 0.0
        self._present_prev = 0.0
        self._npc_state: bool | None = None
        self._max_accumulation = 0.0
        self._max_backlog = 0.0
        self._meter_log: list[np.ndarray] = []
        self._programmes: list[list[tuple[float, str]]] = [[] for _ in range(s.site.n_feeders)]
        exo = self._trips.kind == EXOGENOUS
        self._feeder_departs = [self._trips.depart_s[exo & (self._trips.origin == f)] for f in range(s.site.n_feeders)]
        self._passed_prev = np.zeros(s.site.n_feeders)
        return self._observe(trips_completed=0.0, production=0.0)

    def close(self) -> None:
        """End the simulation (flushing SUMO's outputs) and remove the episode's files."""
        if self._running:
            self._finish(EpisodeStatus.TRUNCATED if self.status is EpisodeStatus.RUNNING else self.status)
        if self._files is not None and not self.options.keep_files:
            shutil.rmtree(self._files.directory, ignore_errors=True)
            self._files = None

    def __enter__(self) -> MicroPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- stepping -------------------------------------------------------------------------
    def step(self, metering_rate_veh_h: np.ndarray | None) -> Observation:
        """Apply the metering rates [veh/h] for one control cycle (None: no perimeter control)."""
        import libsumo

        if not self._running:
            status = self.status or "none"
            raise RuntimeError(f"step() needs a running episode (status {status}); call reset(seed) first")
        s = self.scenario
        rate, clipped = validate_action(metering_rate_veh_h, s)
        self._clipped += clipped
        counts = self._program_meters(rate)
        t_end = self._t + s.control_cycle_s
        try:
            libsumo.simulationStep(t_end)
        except Exception as exc:  # SUMO's own error (libsumo.TraCIException or a fatal error)
            self._fail(exc)
            raise RuntimeError(f"SUMO failed in the cycle ending at t = {t_end:.0f} s: {exc}") from exc
        self._t = t_end
        released, production = self._sense_meters_and_production()
        if counts is not None:
            self._released_veh += released
        self._meter_log.append(released)
        # Cumulative arrivals: inserted minus running (teleporting vehicles still run).
        arrived = int(libsumo.simulation.getParameter("", "stats.vehicles.inserted")) - int(
            libsumo.simulation.getParameter("", "stats.vehicles.running")
        )
        completed = arrived - self._arrived
        self._arrived = arrived
        obs = self._observe(trips_completed=float(completed), production=production)
        return self._end_if_over(obs, completed)

    def _program_meters(self, rate: np.ndarray | None) -> np.ndarray | None:
        """Set every meter's programme for the next cycle; the vehicles each may release (None: NPC)."""
        s = self.scenario
        cycle, lanes = s.control_cycle_s, s.site.feeder_lanes
        lay = self._network.layout
        if rate is None:
            if self._npc_state is not True:
                for tls in lay.meter_tls:
                    self._set_programme(tls, npc_phases(cycle, lanes))
                self._npc_state = True
            for f in range(s.site.n_feeders):
                self._programmes[f].extend(npc_phases(cycle, lanes))
            return None
        counts, self._remainder = release_counts(rate, cycle, self._remainder)
        for f, tls in enumerate(lay.meter_tls):
            phases = meter_phases(int(counts[f]), cycle, lanes, self.options.meter_green_s, self._lane_rotation)
            self._set_programme(tls, phases)
            self._programmes[f].extend(phases)
        self._lane_rotation = (self._lane_rotation + 1) % lanes
        self._npc_state = False
        self._commanded_veh += counts
        self._metered_cycles += 1
        return counts

    def _sense_meters_and_production(self) -> tuple[np.ndarray, float]:
        """Vehicles each meter released in the cycle, and the production [veh-km/h], read once per cycle."""
        import libsumo

        cycle = self.scenario.control_cycle_s
        if self.mode == "micro":
            released = np.array(
                [sum(libsumo.inductionloop.getLastIntervalVehicleNumber(d) for d in dets) for dets in self._meter_det],
                dtype=float,
            )
            entries = np.fromiter(
                (libsumo.inductionloop.getLastIntervalVehicleNumber(d) for d in self._prod_det),
                dtype=float,
                count=len(self._prod_det),
            )
            # Every vehicle that enters a grid edge drives all of it: entries x length = distance.
            return released, float(entries @ self._prod_len) * 3600.0 / cycle
        # Meso has no induction-loop intervals: released = generated - waiting - upstream of
        # the meter, per feeder. Production is not measured in meso (NaN): querying edge
        # speeds there changes meso's own dynamics (SUMO 1.28: same seed, other result).
        generated = np.array([np.searchsorted(d, self._t, side="right") for d in self._feeder_departs], dtype=float)
        upstream = np.array(
            [
                libsumo.edge.getLastStepVehicleNumber(up) + len(libsumo.edge.getPendingVehicles(up))
                for up in self._network.layout.feeder_up_edges
            ],
            dtype=float,
        )
        passed = generated - upstream
        released = passed - self._passed_prev
        self._passed_prev = passed
        return released, float("nan")

    def _end_if_over(self, obs: Observation, completed: int) -> Observation:
        """Keep the TTS cross-check and end the episode when it is over: completed, stalled or at the cap."""
        s = self.scenario
        # -- TTS cross-check: integral of vehicles present (generated and not arrived) --
        present = obs.trips_generated_veh - obs.trips_finished_veh
        self._tts_integral_s += 0.5 * (self._present_prev + present) * s.control_cycle_s
        self._present_prev = present
        vehicles_present = present > 0
        self._cycles_without_arrival = self._cycles_without_arrival + 1 if (completed == 0 and vehicles_present) else 0
        if obs.done:
            self._finish(EpisodeStatus.COMPLETED)
        elif self._cycles_without_arrival >= self.options.stall_cycles:
            self._finish(EpisodeStatus.STALLED)
            # Over, but not terminated: a truncated episode (summary().status says why).
            obs = dataclasses.replace(obs, truncated=True)
        elif self._t >= s.episode_cap_s - 1e-9:
            self._finish(EpisodeStatus.TRUNCATED)
            obs = dataclasses.replace(obs, truncated=True)
        return obs

    def _set_programme(self, tls: str, phases: list[tuple[float, str]]) -> None:
        set_programme(tls, phases)

    def _observe(self, *, trips_completed: float, production: float) -> Observation:
        import libsumo

        s = self.scenario
        t = self._t
        running = int(libsumo.simulation.getParameter("", "stats.vehicles.running"))
        on_feeders = sum(libsumo.edge.getLastStepVehicleNumber(e) for e in self._feeder_edges)
        lay = self._network.layout
        feeder_queue = np.array(
            [
                libsumo.edge.getLastStepVehicleNumber(up)
                + libsumo.edge.getLastStepVehicleNumber(dn)
                + len(libsumo.edge.getPendingVehicles(up))
                for up, dn in zip(lay.feeder_up_edges, lay.feeder_dn_edges)
            ],
            dtype=float,
        )
        accumulation = float(running - on_feeders)
        generated = float(np.searchsorted(self._trips.depart_s, t, side="right"))
        finished = float(self._arrived)
        self._max_accumulation = max(self._max_accumulation, accumulation)
        backlog = generated - finished - running
        self._max_backlog = max(self._max_backlog, backlog)
        done = generated >= len(self._trips) and finished >= len(self._trips)
        return Observation(
            time_s=t,
            accumulation_veh=accumulation,
            inner_density_veh_km=accumulation / s.site.inner_link_length_km,
            feeder_density_veh_km=float(feeder_queue.sum()) / s.site.feeder_link_length_km,
            feeder_queue_veh=feeder_queue,
            trips_completed_veh=trips_completed,
            production_veh_km_h=production,
            future_demand_veh=self._profile.future_demand(t),
            trips_generated_veh=generated,
            trips_finished_veh=finished,
            done=bool(done),
        )

    # -- accounting -----------------------------------------------------------------------
    def _teleports(self) -> dict[str, int]:
        return sumo_teleports()

    def _fail(self, exc: BaseException) -> None:
        """SUMO failed: release it and record the failure (summary status "failed")."""
        self._running = False
        release_failed_sumo()
        self.status = EpisodeStatus.FAILED
        self._final = PlantSummary(
            tts_h=float("nan"),
            tts_inside_h=float("nan"),
            tts_outside_h=float("nan"),
            trips_generated=float(np.searchsorted(self._trips.depart_s, self._t, side="right")),
            trips_completed=float(self._arrived),
            simulated_s=self._t,
            clipped_actions=self._clipped,
            status=EpisodeStatus.FAILED,
            message=f"SUMO failed: {exc}",
        )

    def _finish(self, status: EpisodeStatus) -> None:
        import libsumo

        teleports = self._teleports()
        t_end = self._t
        try:
            libsumo.close()
        finally:
            self._running = False
            _ACTIVE.clear()
        self.status = status
        wall = time.perf_counter() - self._wall_start
        tts_s, outside_delay_s, per_kind = self._tripinfo_tts(t_end)
        feeder_s, network_s = self._vehicle_seconds()
        outside_s = outside_delay_s + feeder_s
        commanded = self._commanded_veh.sum()
        cycles_h = self._metered_cycles * self.scenario.control_cycle_s / 3600.0
        n_feeders = self.scenario.site.n_feeders
        extra = {
            # Independent of tripinfo: the integral of vehicles present (running + waiting to
            # enter) over SUMO's per-step summary.
            "tts_integral_h": network_s / 3600.0,
            # The same from one snapshot per cycle (aliased with the signal cycle; indicative).
            "tts_snapshot_integral_h": self._tts_integral_s / 3600.0,
            "tts_exogenous_h": per_kind[EXOGENOUS] / 3600.0,
            "tts_endogenous_h": per_kind[ENDOGENOUS] / 3600.0,
            "max_accumulation_veh": self._max_accumulation,
            "max_insertion_backlog_veh": self._max_backlog,
            "wall_s": wall,
            "simulated_s_per_wall_s": t_end / wall if wall > 0 else float("nan"),
            "metered_cycles": float(self._metered_cycles),
            "meter_commanded_veh": float(commanded),
            "meter_released_veh": float(self._released_veh.sum()),
            "commanded_rate_mean_veh_h": float(commanded / cycles_h / n_feeders) if cycles_h else float("nan"),
            "realised_rate_mean_veh_h": float(self._released_veh.sum() / cycles_h / n_feeders)
            if cycles_h
            else float("nan"),
        }
        message = ""
        if status is EpisodeStatus.STALLED:
            message = (
                f"no trip completed for {self.options.stall_cycles} control cycles with vehicles present "
                f"(t = {t_end:.0f} s)"
            )
        self._final = PlantSummary(
            tts_h=tts_s / 3600.0,
            tts_inside_h=(tts_s - outside_s) / 3600.0,
            tts_outside_h=outside_s / 3600.0,
            trips_generated=float(np.searchsorted(self._trips.depart_s, t_end, side="right")),
            trips_completed=float(self._arrived),
            simulated_s=t_end,
            clipped_actions=self._clipped,
            teleports=teleports,
            status=status,
            message=message,
            extra=extra,
        )

    def _tripinfo_tts(self, t_end: float) -> tuple[float, float, dict[int, float]]:
        """TTS [s] of every generated trip, the waiting-to-enter share [s], TTS per kind [s]."""
        assert self._files is not None
        tts = 0.0
        delay = 0.0
        per_kind = {EXOGENOUS: 0.0, ENDOGENOUS: 0.0}
        seen = np.zeros(len(self._trips), dtype=bool)
        for _, elem in ET.iterparse(self._files.tripinfo):
            if elem.tag != "tripinfo":
                continue
            k = int(elem.get("id", "-1"))
            depart_delay = float(elem.get("departDelay", "0"))
            duration = float(elem.get("duration", "0"))
            depart = float(elem.get("depart", "-1"))
            if depart < 0:  # never inserted: waited from generation to the end
                depart_delay, duration = t_end - float(self._trips.depart_s[k]), 0.0
            seen[k] = True
            total = depart_delay + duration
            tts += total
            delay += depart_delay
            per_kind[int(self._trips.kind[k])] += total
            elem.clear()
        # Trips generated but absent from tripinfo (not yet loaded by SUMO): waited to enter.
        missing = (~seen) & (self._trips.depart_s <= t_end)
        wait = float(np.sum(t_end - self._trips.depart_s[missing]))
        tts += wait
        delay += wait
        for kind in (EXOGENOUS, ENDOGENOUS):
            sel = missing & (self._trips.kind == kind)
            per_kind[kind] += float(np.sum(t_end - self._trips.depart_s[sel]))
        return tts, delay, per_kind

    def _vehicle_seconds(self) -> tuple[float, float]:
        """Vehicle-seconds on the feeder edges, and of all vehicles present (in the network or
        waiting to enter) from SUMO's per-step summary [s]."""
        assert self._files is not None
        feeder = 0.0
        for _, elem in ET.iterparse(self._files.edgedata):
            if elem.tag == "edge":
                feeder += float(elem.get("sampledSeconds", "0"))
        present = 0.0
        dt = self.options.step_length_s
        for _, elem in ET.iterparse(self._files.summary):
            if elem.tag == "step":
                present += (float(elem.get("running", "0")) + float(elem.get("waiting", "0"))) * dt
                elem.clear()
        return feeder, present

    def summary(self) -> PlantSummary:
        """The episode's accounting; exact from SUMO's outputs once the episode has ended.

        While the episode runs, TTS is the integral of vehicles present (trips and teleports so
        far); after the end (done, stalled, truncated or close()), it is SUMO's tripinfo.
        """
        if self._final is not None:
            return self._final
        if not self._running:
            raise RuntimeError("summary() needs an episode; call reset(seed) first")
        return PlantSummary(
            tts_h=self._tts_integral_s / 3600.0,
            tts_inside_h=float("nan"),
            tts_outside_h=float("nan"),
            trips_generated=float(np.searchsorted(self._trips.depart_s, self._t, side="right")),
            trips_completed=float(self._arrived),
            simulated_s=self._t,
            clipped_actions=self._clipped,
            teleports=self._teleports(),
            status=EpisodeStatus.RUNNING,
        )

    # -- meters -----------------------------------------------------------------------------
    @property
    def meter_released_veh(self) -> np.ndarray:
        """Vehicles each meter released in every cycle so far, shape (cycles, n_feeders)."""
        return np.array(self._meter_log).reshape(-1, self.scenario.site.n_feeders)

    def write_meter_programmes(self, path: Path) -> Path:
        """The meter programmes applied so far as one static ``tlLogic`` per meter (an additional
        file), so that the bare ``sumo`` binary can replay the same episode."""
        lay = self._network.layout
        out = ['<?xml version="1.0" encoding="UTF-8"?>', "<additional>"]
        for tls, phases in zip(lay.meter_tls, self._programmes):
            out.append(f'  <tlLogic id="{tls}" type="static" programID="replay" offset="0">')
            out += [f'    <phase duration="{d:g}" state="{st}"/>' for d, st in phases]
            out.append("  </tlLogic>")
        out.append("</additional>")
        path.write_text("\n".join(out) + "\n")
        return path

    @property
    def episode_files(self) -> EpisodeFiles | None:
        return self._files
