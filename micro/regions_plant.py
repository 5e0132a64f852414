"""The microscopic plant of a site's partition (issue 35): SUMO on the site, a meter on every
outer gate and on every boundary edge between regions, measured per region.

The network is the site's with its gate meters and a meter across every boundary edge long
enough to be split (:func:`micro.site_meters.build_metered_network` with the partition's
regions); the trips are the site's seeded draw at the scenario's demand scale, as
:class:`micro.site_plant.SiteMicroPlant` runs them (whose lifecycle, SUMO arguments and
accounting this plant shares).

The controllers are those of the macro plant (:mod:`perimeter_dual.controllers.regions`), and
act the same way:

- an outer gate's rate [veh/h] is released as the site's meters release it (whole vehicles per
  cycle, the remainder carried on); a rate at or above the gate's open capacity (the model's
  ``open_gate_veh_h``) is all green. Gates the site leaves open stay open;
- a boundary's control u (the share of its transfer demand let through) is the share of the
  cycle its meters are green (whole seconds, green first): u = 1 is all green.

The controllers read the calibrated macro model they were designed on (``model``: the
partition's :class:`macro.regions_plant.RegionsPlant`, for its network, demand and bounds); the
plant measures, once per control cycle and from subscriptions, each region's vehicles n_ij by
the region each is bound for (the last region on its route, read once per vehicle), the gate
queues (vehicles on a gate's upstream piece and those waiting to enter there) and the inner
backlogs (vehicles waiting to enter inside a region), both by destination too. Flows over a
cycle (entries, transfers across each boundary, exits) come from each vehicle's progress along
its route: every region it passed in the cycle, however short its visit, and every outer gate
it reached (a trip that departs and arrives within one cycle is not seen). The vehicles
standing at a boundary are those halted on its boundary edges. TTS is SUMO's tripinfo, its share inside each region
the region's vehicle-seconds from edgeData.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from micro.episode import MicroOptions
from micro.meters import meter_phases, npc_phases, release_counts
from micro.partition_loading import outer_gate_order
from micro.site_meters import MeteredNetwork, build_metered_network, meter_link_states
from micro.site_partition import SitePartition
from micro.site_plant import SiteMicroPlant
from perimeter_dual.core.regions_types import RegionsObservation, RegionsSummary
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import EpisodeStatus

__all__ = ["RegionsMicroPlant", "boundary_phases"]

_IDS = 0x12  # libsumo.constants.LAST_STEP_VEHICLE_ID_LIST
_NOWHERE = -1


def boundary_phases(u: float, cycle_s: float, n_links: int) -> list[tuple[float, str]]:
    """A boundary meter's cycle for control ``u`` in [0, 1]: green for u of the cycle (whole
    seconds, at least 1 s when u > 0), then red; all green at u = 1."""
    cycle = round(cycle_s)
    green = min(cycle, round(u * cycle))
    if u > 0:
        green = max(green, 1)
    if green >= cycle:
        return npc_phases(cycle, n_links)
    if green == 0:
        return [(float(cycle), "r" * n_links)]
    return [(float(green), "G" * n_links), (float(cycle - green), "r" * n_links)]


class RegionsMicroPlant(SiteMicroPlant):
    """SUMO on a partition of an imported site, one episode (batch of one) at a time, with the
    interface of :class:`macro.regions_plant.RegionsPlant` (see the module docstring).

    ``scenario``: the site at its demand scale, its control cycle the model's. ``partition``: the
    site's :class:`~micro.site_partition.SitePartition`. ``model``: the partition's calibrated
    macro plant at the same demand scale (the controllers' model).
    """

    def __init__(
        self, scenario: Scenario, partition: SitePartition, model: Any, *, options: MicroOptions | None = None
    ) -> None:
        super().__init__(scenario, options=options)
        net = model.network
        if abs(model.cycle_s - scenario.control_cycle_s) > 1e-9:
            raise ValueError(
                f"the model's control cycle ({model.cycle_s:g} s) is not the scenario's "
                f"({scenario.control_cycle_s:g} s)"
            )
        if list(net.boundaries) != [(i, h) for i, h, _ in partition.boundaries] or len(net.gate_regions) != len(
            outer_gate_order(partition)
        ):
            raise ValueError("the model's boundaries or gates are not the partition's: calibrate this partition")
        if partition.site_fingerprint != scenario.site.fingerprint():
            raise ValueError("the partition is of another site than the scenario's")
        self.partition = partition
        self.network, self.demand, self.u_bounds = net, model.demand, model.u_bounds
        self.open_gate_veh_h = np.asarray(model.open_gate_veh_h, dtype=float)
        self.cycle_s, self.substep_s, self.substeps = model.cycle_s, model.substep_s, model.substeps
        self.initial_accumulation_veh = np.zeros((partition.k, partition.k))
        self.max_duration_s = scenario.episode_cap_s
        self._destination: dict[str, int] = {}

    # -- lifecycle -----------------------------------------------------------------------------
    def reset(self, seeds: Any) -> RegionsObservation:  # type: ignore[override]
        """Start the episode of the one seed in ``seeds`` (SUMO runs one episode per process)."""
        seeds = [int(s) for s in np.atleast_1d(seeds)]
        if len(seeds) != 1:
            raise ValueError(f"the micro plant runs one episode at a time; got seeds {seeds}")
        self.seeds = seeds
        self._destination = {}
        self._progress: dict[str, int] = {}
        self._routes: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {}
        self._gate_arrived = np.zeros(len(outer_gate_order(self.partition)))
        obs = super().reset(seeds[0])
        return obs  # type: ignore[return-value]

    def _build_network(self) -> MeteredNetwork:
        part = self.partition
        return build_metered_network(
            self.scenario.site,
            cache_dir=self.options.cache_dir,
            regions=[list(r.edges) for r in part.regions],
            boundary_edges=[e for _, _, edges in part.boundaries for e in edges],
        )

    def _subscribe(self) -> None:
        import libsumo

        super()._subscribe()
        net, part = self._network, self.partition
        self._region_edges = [list(edges) for edges in net.region_counted_edges]
        self._counted = sorted({e for edges in self._region_edges for e in edges})
        self._region_of_edge = {e: r for r, region in enumerate(part.regions) for e in region.edges}
        for edges in self._region_edges:
            for edge in edges:
                libsumo.edge.subscribe(edge, (_IDS,))
        self._outer_gates = outer_gate_order(part)
        for edge in self._outer_gates:
            libsumo.edge.subscribe(edge, (_IDS,))
        metered = {g.edge: k for k, g in enumerate(self.scenario.site.metered_gates)}
        self._gate_meter = [metered.get(edge, _NOWHERE) for edge in self._outer_gates]
        where = {e: b for b, (_, _, edges) in enumerate(part.boundaries) for e in edges}
        self._boundary_of_meter = [where[e] for e in net.boundary_edges]
        self._region_of_route_edge = {
            e: r for r, edges in enumerate(self._region_edges) for e in edges if not e.startswith(":")
        }
        self._boundary_index = {(i, h): b for b, (i, h, _) in enumerate(part.boundaries)}
        self._gate_index = {edge: g for g, edge in enumerate(self._outer_gates)}

    # -- stepping ------------------------------------------------------------------------------
    def step(self, gate_rate_veh_h: Any = None, boundary_control: Any = None) -> RegionsObservation:  # type: ignore[override]
        """One control cycle: ``gate_rate_veh_h`` (1, G) or (G,) [veh/h] over the partition's outer
        gates (None: open), ``boundary_control`` (1, n_boundaries) or (n_boundaries,), clipped to
        ``u_bounds`` (None: u = 1)."""
        if not self._running:
            raise RuntimeError(f"step() needs a running episode (status {self.status or 'none'}); call reset first")
        rates, u = self._controls(gate_rate_veh_h, boundary_control)
        self._program_gates(rates)
        self._program_boundaries(u)
        completed, released = self._advance()
        self._released += released
        obs = self._observe(completed=float(completed))
        present = float(obs.trips_generated_veh[0] - obs.trips_completed_veh[0])
        if self._cut_short(present, completed, bool(obs.done[0])):
            obs = dataclasses.replace(obs, truncated=np.array([True]))
        return obs

    def _controls(self, gate_rate_veh_h: Any, boundary_control: Any) -> tuple[np.ndarray | None, np.ndarray]:
        n_gates, n_boundaries = len(self._outer_gates), len(self.partition.boundaries)
        rates = None
        if gate_rate_veh_h is not None:
            rates = np.asarray(gate_rate_veh_h, dtype=float).reshape(-1)
            if rates.size != n_gates or not np.all(np.isfinite(rates)) or np.any(rates < 0):
                raise ValueError(f"gate_rate_veh_h must be {n_gates} finite rates >= 0 [veh/h] (None: gates open)")
        if boundary_control is None:
            return rates, np.ones(n_boundaries)
        u = np.asarray(boundary_control, dtype=float).reshape(-1)
        if u.size != n_boundaries or not np.all(np.isfinite(u)):
            raise ValueError(f"boundary_control must be {n_boundaries} finite numbers (None: every boundary open)")
        return rates, np.clip(u, *self.u_bounds)

    def _program_gates(self, rates: np.ndarray | None) -> None:
        """Each metered outer gate at its rate (all green at or above its open capacity)."""
        net, site, cycle = self._network, self.scenario.site, self.scenario.control_cycle_s
        wanted = np.full(site.n_feeders, np.inf)
        if rates is not None:
            for g, k in enumerate(self._gate_meter):
                if k != _NOWHERE and rates[g] < self.open_gate_veh_h[g] - 1e-9:
                    wanted[k] = rates[g]
        metered = np.isfinite(wanted)
        counts, remainder = release_counts(np.where(metered, wanted, 0.0), cycle, self._remainder)
        self._remainder = np.where(metered, remainder, 0.0)
        for k, (meter, gate) in enumerate(zip(net.meters, site.metered_gates)):
            links = net.car_lanes[k]
            if not metered[k]:
                self._set_programme(meter, [(d, "G" * len(links)) for d, _ in npc_phases(cycle, 1)])
                continue
            most = int(round(cycle) // max(1, round(self.options.meter_green_s))) * gate.lanes
            count = min(int(counts[k]), most)
            phases = meter_phases(count, cycle, gate.lanes, self.options.meter_green_s, self._rotation % gate.lanes)
            self._set_programme(meter, [(d, meter_link_states(st, links)) for d, st in phases])
            self._commanded[k] += count
        self._rotation += 1

    def _program_boundaries(self, u: np.ndarray) -> None:
        net, cycle = self._network, self.scenario.control_cycle_s
        for meter, links, b in zip(net.boundary_meters, net.boundary_car_lanes, self._boundary_of_meter):
            phases = boundary_phases(float(u[b]), cycle, sum(1 for lane in links if lane >= 0))
            self._set_programme(meter, [(d, _boundary_link_states(st, links)) for d, st in phases])

    # -- sensing -------------------------------------------------------------------------------
    def _destination_of(self, vehicle: str, here: int) -> int:
        """The last region on ``vehicle``'s route (read once); ``here`` when its route names none."""
        import libsumo

        found = self._destination.get(vehicle)
        if found is None:
            try:
                route = libsumo.vehicle.getRoute(vehicle)
            except Exception:  # not known to SUMO (yet): count it where it is
                return here
            regions = [self._region_of_edge[e] for e in route if e in self._region_of_edge]
            found = self._destination[vehicle] = regions[-1] if regions else here
        return found

    def _observe(self, *, completed: float) -> RegionsObservation:  # type: ignore[override]
        import libsumo

        k = self.partition.k
        results = libsumo.edge.getAllSubscriptionResults()
        n = np.zeros((k, k))
        for r, edges in enumerate(self._region_edges):
            for edge in edges:
                for v in results.get(edge, {}).get(_IDS, ()):
                    n[r, self._destination_of(v, r)] += 1
        queue_od = np.zeros((len(self._outer_gates), k))
        for g, (edge, r) in enumerate(zip(self._outer_gates, self.network.gate_regions)):
            for v in (*results.get(edge, {}).get(_IDS, ()), *libsumo.edge.getPendingVehicles(edge)):
                queue_od[g, self._destination_of(v, r)] += 1
        backlog_od = self._backlogs()
        # every vehicle SUMO holds: driving (teleporting ones too) or waiting to enter
        on_road = float(libsumo.vehicle.getIDCount() + len(libsumo.simulation.getPendingVehicles()))
        flows = self._cycle_flows()
        departs, t = self._demand.depart_s, self._t
        # the departures SUMO has processed: those of its steps up to t - one step (one due later
        # in the last step is inserted in the next; the network-wide balance counts it then)
        generated = float(np.searchsorted(departs, t - self.options.step_length_s + 1e-9, side="right"))
        total = len(departs)
        self._max_accumulation = max(self._max_accumulation, float(n.sum()))
        return RegionsObservation(
            time_s=t,
            accumulation_veh=n[None],
            region_accumulation_veh=n.sum(axis=1)[None],
            gate_queue_veh=queue_od.sum(axis=1)[None],
            inner_backlog_veh=backlog_od.sum(axis=1)[None],
            entered_veh=flows["entered"][None],
            transfer_in_veh=flows["in"][None],
            transfer_out_veh=flows["out"][None],
            transfer_veh=flows["boundary"][None],
            completed_veh=flows["left"][None],
            trips_generated_veh=np.array([generated]),
            trips_completed_veh=np.array([float(self._arrived)]),
            done=np.array([generated >= total and self._arrived >= total]),
            truncated=np.array([False]),
            inner_backlog_od_veh=backlog_od[None],
            gate_queue_od_veh=queue_od[None],
            gate_arrived_veh=self._gate_arrived.copy()[None],
            boundary_queue_veh=self._boundary_queues()[None],
            outside_veh=np.array([on_road - n.sum() - queue_od.sum() - backlog_od.sum()]),
        )

    def _boundary_queues(self) -> np.ndarray:
        """(n_boundaries,): the vehicles halted on each boundary's metered edges."""
        import libsumo

        queues = np.zeros(len(self.partition.boundaries))
        for edge, b in zip(self._network.boundary_edges, self._boundary_of_meter):
            queues[b] += libsumo.edge.getLastStepHaltingNumber(edge)
        return queues

    def _backlogs(self) -> np.ndarray:
        """(k, k): vehicles waiting to enter on a region's edges, by destination."""
        import libsumo

        k = self.partition.k
        backlog = np.zeros((k, k))
        for v in libsumo.simulation.getPendingVehicles():
            try:
                start = libsumo.vehicle.getRoute(v)[0]
            except Exception:  # not known to SUMO (yet)
                continue
            r = self._region_of_edge.get(start)
            if r is not None:
                backlog[r, self._destination_of(v, r)] += 1
        return backlog

    def _cycle_flows(self) -> dict[str, np.ndarray]:
        """Entries, transfers and exits over the cycle, from each vehicle's progress along its
        route (its route index now against at the last cycle's end; an arrived vehicle to its
        route's end): every region it passed, however short its visit."""
        import libsumo

        k, part = self.partition.k, self.partition
        out = {name: np.zeros(k) for name in ("entered", "in", "out", "left")}
        out["boundary"] = np.zeros(len(part.boundaries))
        running = libsumo.vehicle.getIDList()
        progress = {v: libsumo.vehicle.getRouteIndex(v) for v in running}
        for v, index in progress.items():
            self._passed(v, self._progress.get(v, -1), index, out)
        for v, before in self._progress.items():
            if v not in progress:  # arrived (or left the network) in the cycle: to its route's end
                regions = self._route_regions(v)[0]
                self._passed(v, before, len(regions) - 1, out)
                if regions and regions[-1] != _NOWHERE:
                    out["left"][regions[-1]] += 1
                self._routes.pop(v, None)
        self._progress = progress
        return out

    def _route_regions(self, vehicle: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The region of each edge of ``vehicle``'s route (-1 outside the regions) and the outer
        gate each edge is (-1: none), read once."""
        import libsumo

        found = self._routes.get(vehicle)
        if found is None:
            try:
                route = libsumo.vehicle.getRoute(vehicle)
            except Exception:  # gone before it was read: nothing to account
                return (), ()
            found = self._routes[vehicle] = (
                tuple(self._region_of_route_edge.get(e, _NOWHERE) for e in route),
                tuple(self._gate_index.get(e, _NOWHERE) for e in route),
            )
        return found

    def _passed(self, vehicle: str, before: int, now: int, out: dict[str, np.ndarray]) -> None:
        """Account the route positions ``before`` + 1 .. ``now`` (``before`` -1: it departed)."""
        regions, gates = self._route_regions(vehicle)
        for position in range(before + 1, min(now, len(regions) - 1) + 1):
            if gates[position] != _NOWHERE:
                self._gate_arrived[gates[position]] += 1
            here = regions[position]
            there = regions[position - 1] if position > 0 else _NOWHERE
            if here == there:
                continue
            if there == _NOWHERE:
                out["entered"][here] += 1
            elif here == _NOWHERE:
                out["left"][there] += 1
            else:
                out["out"][there] += 1
                out["in"][here] += 1
                b = self._boundary_index.get((there, here))
                if b is not None:
                    out["boundary"][b] += 1

    # -- accounting ----------------------------------------------------------------------------
    def _inside_seconds(self) -> float:
        """Vehicle-seconds in each region (edgeData), kept per region; returns their sum."""
        import xml.etree.ElementTree as ET

        assert self._dir is not None
        region_of = {e: r for r, edges in enumerate(self._region_edges) for e in edges}
        inside = np.zeros(self.partition.k)
        for _, elem in ET.iterparse(self._dir / "edgedata.xml"):
            if elem.tag == "edge" and elem.get("id") in region_of:
                inside[region_of[elem.get("id", "")]] += float(elem.get("sampledSeconds", "0"))
        self._inside_by_region_s = inside
        return float(inside.sum())

    def summaries(self) -> list[RegionsSummary]:
        """The episode's accounting (SUMO's outputs once it has ended), as the macro plant's."""
        final = self.summary()
        if final.status is EpisodeStatus.RUNNING:
            inside = tuple(float("nan") for _ in range(self.partition.k))
        else:
            inside = tuple(float(v) / 3600.0 for v in self._inside_by_region_s)
        extra = {"teleports": float(final.teleports_total), **{k: float(v) for k, v in final.extra.items()}}
        extra["open_boundary_edges"] = float(len(self._network.open_boundary_edges))
        return [
            RegionsSummary(
                tts_h=final.tts_h,
                tts_inside_h=inside,
                tts_outside_h=final.tts_h - float(np.sum(inside)),
                trips_generated=final.trips_generated,
                trips_completed=final.trips_completed,
                simulated_s=final.simulated_s,
                status=final.status,
                extra=extra,
            )
        ]


def _boundary_link_states(state: str, car_lanes: Sequence[int]) -> str:
    """A boundary phase over its car lanes as the signal's link states (other lanes stay green)."""
    return "".join("G" if lane < 0 else state[0] for lane in car_lanes)
