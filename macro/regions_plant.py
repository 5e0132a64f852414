"""The multi-region macro plant: B episodes of a :class:`~macro.regions.RegionNetwork` stepped at
once by :func:`macro.regions.regions_substep`, one control cycle per :meth:`step`.

A controller sets, each cycle, the rate of every outer gate [veh/h] and the control u in [0, 1]
of every boundary between regions (the share of the transfer demand let through). The demand is
a :class:`RegionDemand`: piecewise-linear OD flows [veh/h], from each region's inner origins to
each destination region and through each outer gate to each destination region; an optional
lognormal factor per cycle and OD pair is drawn from the episode's seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from macro.plant import REMAINING_TOLERANCE_VEH
from macro.regions import RegionNetwork, regions_substep
from perimeter_dual.core.regions_types import RegionsObservation, RegionsSummary
from perimeter_dual.core.types import EpisodeStatus

__all__ = ["RegionDemand", "RegionsObservation", "RegionsPlant", "RegionsSummary"]


@dataclass(frozen=True)
class RegionDemand:
    """OD flows of a multi-region network, piecewise linear in time.

    ``times_s``: the knots [s], increasing, from 0. ``inner_veh_h``: shape (knots, k, k), the
    flow generated inside region i bound for region j [veh/h]. ``gate_veh_h``: shape (knots, G,
    k), the flow arriving at outer gate g bound for region j [veh/h] (G = 0: no outer gates).
    After the last knot nothing is generated. ``noise_sigma``: standard deviation of a
    multiplicative lognormal factor (mean 1) per control cycle and OD flow; 0: the flows as given.
    """

    times_s: np.ndarray
    inner_veh_h: np.ndarray
    gate_veh_h: np.ndarray
    noise_sigma: float = 0.0

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, dtype=float)
        inner = np.asarray(self.inner_veh_h, dtype=float)
        gate = np.asarray(self.gate_veh_h, dtype=float)
        if t.ndim != 1 or t.size < 2 or t[0] != 0 or not np.all(np.diff(t) > 0) or not np.all(np.isfinite(t)):
            raise ValueError(f"RegionDemand.times_s must be finite, increasing, from 0, at least 2 knots; got {t}")
        if inner.ndim != 3 or inner.shape[0] != t.size or inner.shape[1] != inner.shape[2]:
            raise ValueError(f"RegionDemand.inner_veh_h must have shape ({t.size}, k, k); got {inner.shape}")
        if gate.ndim != 3 or gate.shape[0] != t.size or gate.shape[2] != inner.shape[1]:
            raise ValueError(
                f"RegionDemand.gate_veh_h must have shape ({t.size}, G, {inner.shape[1]}); got {gate.shape}"
            )
        for name, values in (("inner_veh_h", inner), ("gate_veh_h", gate)):
            if not (np.all(np.isfinite(values)) and np.all(values >= 0)):
                raise ValueError(f"RegionDemand.{name} must be finite and >= 0 [veh/h]")
        sigma = self.noise_sigma
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not (math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"RegionDemand.noise_sigma must be a finite number >= 0; got {sigma!r}")
        object.__setattr__(self, "times_s", t)
        object.__setattr__(self, "inner_veh_h", inner)
        object.__setattr__(self, "gate_veh_h", gate)

    @property
    def end_s(self) -> float:
        return float(self.times_s[-1])

    def flows_veh_h(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The (k, k) inner and (G, k) gate flows at ``time_s`` [veh/h] (0 after the last knot)."""
        if time_s >= self.end_s:
            return np.zeros_like(self.inner_veh_h[0]), np.zeros_like(self.gate_veh_h[0])
        weight = np.interp(time_s, self.times_s, np.arange(self.times_s.size))
        low = int(min(math.floor(weight), self.times_s.size - 2))
        w = weight - low
        inner = (1 - w) * self.inner_veh_h[low] + w * self.inner_veh_h[low + 1]
        gate = (1 - w) * self.gate_veh_h[low] + w * self.gate_veh_h[low + 1]
        return inner, gate

    def total_veh(self) -> float:
        """The expected number of trips [veh] (trapezoidal over the knots)."""
        hours = np.diff(self.times_s) / 3600.0
        per_knot = self.inner_veh_h.sum(axis=(1, 2)) + self.gate_veh_h.sum(axis=(1, 2))
        return float(np.sum(0.5 * (per_knot[1:] + per_knot[:-1]) * hours))


class RegionsPlant:
    """B episodes of ``network`` under ``demand``, on one clock.

    ``initial_accumulation_veh``: (k, k) n_ij at time 0. ``cycle_s``: the control cycle [s],
    a whole number of ``substep_s``. ``max_duration_s``: the episode cap (truncated past it).
    ``u_bounds``: the range each boundary control is clipped to.
    """

    fidelity = "macro"

    def __init__(
        self,
        network: RegionNetwork,
        demand: RegionDemand,
        *,
        initial_accumulation_veh: Any = None,
        cycle_s: float = 60.0,
        substep_s: float = 60.0,
        max_duration_s: float = 6 * 3600.0,
        u_bounds: tuple[float, float] = (0.0, 1.0),
    ):
        k, n_gates = network.k, len(network.gate_regions)
        if demand.inner_veh_h.shape[1] != k or demand.gate_veh_h.shape[1] != n_gates:
            raise ValueError(
                f"RegionsPlant: the demand is for {demand.inner_veh_h.shape[1]} regions and "
                f"{demand.gate_veh_h.shape[1]} gates; the network has {k} and {n_gates}"
            )
        n0 = np.zeros((k, k)) if initial_accumulation_veh is None else np.asarray(initial_accumulation_veh, float)
        if n0.shape != (k, k) or not (np.all(np.isfinite(n0)) and np.all(n0 >= 0)):
            raise ValueError(f"RegionsPlant.initial_accumulation_veh must be ({k}, {k}), finite, >= 0")
        ratio = cycle_s / substep_s
        if not (substep_s > 0 and cycle_s > 0 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(f"RegionsPlant: cycle_s ({cycle_s}) must be a whole number of substep_s ({substep_s})")
        low, high = u_bounds
        if not 0 <= low <= high <= 1:
            raise ValueError(f"RegionsPlant.u_bounds must satisfy 0 <= low <= high <= 1; got {u_bounds}")
        self.network, self.demand = network, demand
        self.initial_accumulation_veh = n0
        self.cycle_s, self.substep_s, self.max_duration_s = float(cycle_s), float(substep_s), float(max_duration_s)
        self.substeps = round(ratio)
        self.u_bounds = (float(low), float(high))
        self.open_gate_veh_h = np.array([network.regions[r].entry_capacity_veh_h for r in network.gate_regions])

    # -- episode -----------------------------------------------------------------------------
    def reset(self, seeds: Any) -> RegionsObservation:
        """One episode per seed (the seed draws the demand noise only)."""
        seeds = [int(s) for s in np.atleast_1d(seeds)]
        b, k, g = len(seeds), self.network.k, len(self.network.gate_regions)
        self.seeds = seeds
        self._rngs = [np.random.default_rng([20130101, s]) for s in seeds]
        self.n = np.broadcast_to(self.initial_accumulation_veh, (b, k, k)).copy()
        self.queue = np.zeros((b, g, k))
        self.backlog = np.zeros((b, k, k))
        self.peaks = self.n.sum(axis=2)
        self.time_s = 0.0
        self.generated = self.n.sum(axis=(1, 2))
        self.gate_arrived = np.zeros((b, g))
        self.completed = np.zeros(b)
        self.tts_inside = np.zeros((b, k))
        self.tts_outside = np.zeros(b)
        self.finished = np.zeros(b, dtype=bool)
        self.finish_time_s = np.zeros(b)
        zeros = np.zeros((b, k))
        return self._observation(zeros, zeros, zeros, zeros, np.zeros((b, len(self.network.boundaries))))

    @property
    def truncated(self) -> bool:
        return self.time_s >= self.max_duration_s - 1e-9

    def step(self, gate_rate_veh_h: Any = None, boundary_control: Any = None) -> RegionsObservation:
        """One control cycle. ``gate_rate_veh_h``: (B, G) or (G,) [veh/h], None: gates open.
        ``boundary_control``: (B, n_boundaries) or (n_boundaries,) in ``u_bounds``, None: 1."""
        rates, u = self._controls(gate_rate_veh_h, boundary_control)
        net, k = self.network, self.network.k
        gates = [list(net.gates_of(i)) for i in range(k)]
        rate_lists = [rates[:, gates[i]] if gates[i] else None for i in range(k)]
        u_lists = [u[:, bnd] for bnd in range(len(net.boundaries))]
        state = self._lists(gates)
        flows = _CycleFlows(self.n.shape[0], k, len(net.boundaries), len(net.gate_regions))
        active = ~self.finished
        mask = None if np.all(active) else active
        for _ in range(self.substeps):
            step, arrivals, gate_arrivals = self._substep(state, rate_lists, u_lists)
            state = flows.add(step, arrivals, gate_arrivals, state, mask, net, self.substep_s / 3600.0)
            self.time_s += self.substep_s
        self._arrays(state, gates)
        self.generated += flows.generated
        self.gate_arrived += flows.gate_arrived
        self.completed += flows.completed.sum(axis=1)
        self.tts_inside += flows.tts_inside
        self.tts_outside += flows.tts_outside
        remaining = self.n.sum(axis=(1, 2)) + self.queue.sum(axis=(1, 2)) + self.backlog.sum(axis=(1, 2))
        newly = ~self.finished & (self.time_s >= self.demand.end_s) & (remaining < REMAINING_TOLERANCE_VEH)
        self.finish_time_s[newly] = self.time_s
        self.finished |= newly
        return self._observation(flows.entered, flows.transfer_in, flows.transfer_out, flows.completed, flows.moved)

    def _lists(self, gates: list[list[int]]) -> dict[str, Any]:
        """The state as :func:`~macro.regions.regions_substep` takes it (lists of (B,) arrays)."""
        k = self.network.k
        return {
            "n": [[self.n[:, i, j] for j in range(k)] for i in range(k)],
            "queue": [[self.queue[:, gates[i], j] for j in range(k)] if gates[i] else [] for i in range(k)],
            "backlog": [[self.backlog[:, i, j] for j in range(k)] for i in range(k)],
            "peaks": [self.peaks[:, i] for i in range(k)],
        }

    def _arrays(self, state: dict[str, Any], gates: list[list[int]]) -> None:
        """Back from lists to the (B, k, k), (B, G, k) and (B, k) arrays."""
        k = self.network.k
        self.n = np.stack([np.stack(row, axis=1) for row in state["n"]], axis=1)
        self.backlog = np.stack([np.stack(row, axis=1) for row in state["backlog"]], axis=1)
        for i in range(k):
            if gates[i]:
                self.queue[:, gates[i], :] = np.stack(state["queue"][i], axis=2)
        self.peaks = np.stack(state["peaks"], axis=1)

    def _controls(self, gate_rate_veh_h: Any, boundary_control: Any) -> tuple[np.ndarray, np.ndarray]:
        b, nb, g = self.n.shape[0], len(self.network.boundaries), len(self.network.gate_regions)
        if gate_rate_veh_h is None:
            rates = np.broadcast_to(self.open_gate_veh_h, (b, g))
        else:
            rates = np.broadcast_to(np.asarray(gate_rate_veh_h, dtype=float), (b, g))
            if not np.all(np.isfinite(rates)) or np.any(rates < 0):
                raise ValueError("gate_rate_veh_h must be finite and >= 0 [veh/h] (None: gates open)")
        if boundary_control is None:
            u = np.ones((b, nb))
        else:
            u = np.broadcast_to(np.asarray(boundary_control, dtype=float), (b, nb))
            if not np.all(np.isfinite(u)):
                raise ValueError("boundary_control must be finite (None: every boundary open)")
            u = np.clip(u, *self.u_bounds)
        return rates, u

    def _substep(self, state: dict[str, Any], rates: list[Any], u: list[Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        """One sub-step of the transition: its result, the vehicles generated (B,) and those that
        reached each outer gate (B, G)."""
        net, k = self.network, self.network.k
        dt_h = self.substep_s / 3600.0
        inner_flow, gate_flow = self.demand.flows_veh_h(self.time_s + 0.5 * self.substep_s)
        noise = self._noise(inner_flow.shape, gate_flow.shape)
        endo = np.broadcast_to(inner_flow[None] * dt_h * noise[0], (self.n.shape[0], k, k))
        exo = np.broadcast_to(gate_flow[None] * dt_h * noise[1], (self.n.shape[0], *gate_flow.shape))
        step = regions_substep(
            state["n"],
            state["queue"],
            state["backlog"],
            [[endo[:, i, j] for j in range(k)] for i in range(k)],
            [[exo[:, list(net.gates_of(i)), j] for j in range(k)] if net.gates_of(i) else [] for i in range(k)],
            rates,
            u,
            self.substep_s,
            net,
            peak_accumulation_veh=state["peaks"],
        )
        return step, endo.sum(axis=(1, 2)) + exo.sum(axis=(1, 2)), exo.sum(axis=2)

    def _noise(self, inner_shape: tuple[int, ...], gate_shape: tuple[int, ...]) -> tuple[Any, Any]:
        sigma = self.demand.noise_sigma
        if sigma == 0:
            return 1.0, 1.0
        if abs(self.time_s % self.cycle_s) < 1e-9:  # one factor per control cycle
            mu = -0.5 * sigma**2
            self._cycle_noise = (
                np.stack([r.lognormal(mu, sigma, inner_shape) for r in self._rngs]),
                np.stack([r.lognormal(mu, sigma, gate_shape) for r in self._rngs]),
            )
        return self._cycle_noise

    def _observation(self, entered, t_in, t_out, completed, moved) -> RegionsObservation:
        return RegionsObservation(
            time_s=self.time_s,
            accumulation_veh=self.n.copy(),
            region_accumulation_veh=self.n.sum(axis=2),
            gate_queue_veh=self.queue.sum(axis=2),
            inner_backlog_veh=self.backlog.sum(axis=2),
            entered_veh=entered,
            transfer_in_veh=t_in,
            transfer_out_veh=t_out,
            transfer_veh=moved,
            completed_veh=completed,
            trips_generated_veh=self.generated.copy(),
            trips_completed_veh=self.completed.copy(),
            done=self.finished.copy(),
            truncated=~self.finished & self.truncated,
            inner_backlog_od_veh=self.backlog.copy(),
            gate_queue_od_veh=self.queue.copy(),
            gate_arrived_veh=self.gate_arrived.copy(),
            boundary_queue_veh=np.full((self.n.shape[0], len(self.network.boundaries)), np.nan),
            outside_veh=np.zeros(self.n.shape[0]),
        )

    def summaries(self) -> list[RegionsSummary]:
        """Each episode's accounting so far."""
        out = []
        for e in range(self.n.shape[0]):
            status = (
                EpisodeStatus.COMPLETED
                if self.finished[e]
                else (EpisodeStatus.TRUNCATED if self.truncated else EpisodeStatus.RUNNING)
            )
            inside = tuple(float(v) for v in self.tts_inside[e])
            out.append(
                RegionsSummary(
                    tts_h=float(sum(inside) + self.tts_outside[e]),
                    tts_inside_h=inside,
                    tts_outside_h=float(self.tts_outside[e]),
                    trips_generated=float(self.generated[e]),
                    trips_completed=float(self.completed[e]),
                    simulated_s=float(self.finish_time_s[e]) if self.finished[e] else self.time_s,
                    status=status,
                )
            )
        return out

    def close(self) -> None:
        """Nothing to release (numpy only)."""


def _keep(mask: np.ndarray | None, new: Any, old: Any) -> Any:
    """``new`` for the episodes still running (all when ``mask`` is None), ``old`` for the rest."""
    if mask is None:
        return new
    return np.where(mask if np.ndim(new) == 1 else mask[:, None], new, old)


class _CycleFlows:
    """What one control cycle moved, summed over its sub-steps, per episode (B, ...)."""

    def __init__(self, batch: int, k: int, n_boundaries: int, n_gates: int):
        self.entered, self.transfer_in, self.transfer_out = (np.zeros((batch, k)) for _ in range(3))
        self.completed, self.tts_inside = np.zeros((batch, k)), np.zeros((batch, k))
        self.moved = np.zeros((batch, n_boundaries))
        self.generated, self.tts_outside = np.zeros(batch), np.zeros(batch)
        self.gate_arrived = np.zeros((batch, n_gates))

    def add(
        self,
        step: Any,
        arrivals: np.ndarray,
        gate_arrivals: np.ndarray,
        state: dict[str, Any],
        mask: np.ndarray | None,
        net: Any,
        dt_h: float,
    ) -> dict[str, Any]:
        """Add the sub-step's flows (of the running episodes) and return the next state."""
        on = 1.0 if mask is None else mask.astype(float)
        for i in range(net.k):
            gate_in = 0.0 if step.gate_inflow_veh[i] is None else step.gate_inflow_veh[i].sum(axis=-1)
            self.entered[:, i] += (step.inner_entered_veh[i] + gate_in) * on
            self.completed[:, i] += step.completed_veh[i] * on
            before, after = sum(state["n"][i]), sum(step.accumulation_veh[i])
            self.tts_inside[:, i] += 0.5 * (before + after) * dt_h * on
        for bnd, (i, h) in enumerate(net.boundaries):
            moved = step.transfer_veh[bnd] * on
            self.moved[:, bnd] += moved
            self.transfer_out[:, i] += moved
            self.transfer_in[:, h] += moved
        self.generated += arrivals * on
        self.gate_arrived += gate_arrivals * (on if mask is None else on[:, None])
        self.tts_outside += step.vehicle_hours_outside * on
        return {
            "n": [[_keep(mask, a, b) for a, b in zip(new, old)] for new, old in zip(step.accumulation_veh, state["n"])],
            "queue": [
                [_keep(mask, a, b) for a, b in zip(new, old)] for new, old in zip(step.gate_queue_veh, state["queue"])
            ],
            "backlog": [
                [_keep(mask, a, b) for a, b in zip(new, old)]
                for new, old in zip(step.inner_backlog_veh, state["backlog"])
            ],
            "peaks": [_keep(mask, a, b) for a, b in zip(step.peak_accumulation_veh, state["peaks"])],
        }
