"""Controllers of a multi-region network (:class:`macro.regions_plant.RegionsPlant`): no control,
the greedy feedback control of Geroliminis, Haddad and Ramezani (2013), multi-region PI (one
loop per boundary, in the spirit of Aboudolas and Geroliminis 2013) and the multi-region MPC
over the plant's own transition (:func:`macro.regions.regions_substep` on CasADi).

Each controller acts on a batched :class:`~macro.regions_plant.RegionsObservation` and returns
``(gate_rate_veh_h, boundary_control)``: (B, G) rates for the outer gates [veh/h] and (B,
n_boundaries) controls u in [0, 1], either None for "open".
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from macro.regions import RegionNetwork
from macro.regions_plant import RegionsObservation, RegionsPlant

__all__ = [
    "REGIONS_CONTROLLERS",
    "GreedyRegions",
    "NoControlRegions",
    "OuterPI",
    "RegionsPI",
    "RegionsPIGains",
    "run_regions_episode",
]

Action = tuple[Any, Any]


class NoControlRegions:
    """Every gate and boundary open (u = 1)."""

    name = "npc"

    def reset(self, plant: RegionsPlant) -> None:
        self.plant = plant

    def act(self, observation: RegionsObservation) -> Action:
        return None, None


def _critical(network: RegionNetwork) -> np.ndarray:
    return np.array([m.critical_accumulation_veh for m in network.regions])


class GreedyRegions:
    """The 2013 paper's "greedy" feedback, as read here: every boundary lets through as much as
    it may (the upper bound of u), except into a congested region (past its critical
    accumulation) from one that is not, which gets the least (the lower bound); when both sides
    are congested the sender's trips are let go. An outer gate is at its largest rate
    (``gate_bounds_veh_h``) unless its region is congested, then at its smallest."""

    name = "greedy"

    def __init__(self, gate_bounds_veh_h: tuple[float, float] = (0.0, math.inf)):
        self.gate_bounds_veh_h = gate_bounds_veh_h

    def reset(self, plant: RegionsPlant) -> None:
        self.plant = plant
        self.critical = _critical(plant.network)
        self.receiving = np.array([h for _, h in plant.network.boundaries], dtype=int)
        self.sending = np.array([i for i, _ in plant.network.boundaries], dtype=int)

    def act(self, observation: RegionsObservation) -> Action:
        low, high = self.plant.u_bounds
        congested = observation.region_accumulation_veh >= self.critical
        u = np.where(congested[:, self.receiving] & ~congested[:, self.sending], low, high)
        gates = np.array(self.plant.network.gate_regions, dtype=int)
        if gates.size == 0:
            return None, u
        top = np.minimum(self.plant.open_gate_veh_h, self.gate_bounds_veh_h[1])
        rates = np.where(congested[:, gates], self.gate_bounds_veh_h[0], top)
        return rates, u


@dataclass(frozen=True)
class RegionsPIGains:
    """Gains of :class:`RegionsPI`, dimensionless: a change of u (or of a gate's share of its
    capacity) per change of the receiving region's accumulation as a fraction of its critical
    one (``proportional``), and per cycle at a distance of one critical accumulation from the
    set-point (``integral``). ``setpoint_fraction``: each region's set-point as a fraction of
    its critical accumulation."""

    proportional: float = 2.0
    integral: float = 0.2
    setpoint_fraction: float = 1.0

    def __post_init__(self) -> None:
        for name in ("proportional", "integral", "setpoint_fraction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"RegionsPIGains.{name} must be a finite number >= 0; got {value!r}")
        if self.setpoint_fraction == 0:
            raise ValueError("RegionsPIGains.setpoint_fraction must be > 0")


class RegionsPI:
    """One PI loop per boundary and per outer gate (velocity form, as the single-region PI), in
    the spirit of Aboudolas and Geroliminis (2013): each region's error is its distance from its
    set-point as a share of its critical accumulation, e_i = (N_i - N_i*) / N_i,cr; a boundary
    (i, h) regulates the receiving region's error against the sender's, err = e_h - e_i (it
    holds trips back only while h is further past its set-point than i: a congested sender is
    not locked in), an outer gate regulates its region's e_i alone:
    u(t) = u(t-1) - K_P (err(t) - err(t-1)) - K_I err(t), clipped to the bounds; a gate moves
    its share of its capacity by the same law."""

    name = "pi-regions"

    def __init__(self, gains: RegionsPIGains | None = None):
        self.gains = gains if gains is not None else RegionsPIGains()

    def reset(self, plant: RegionsPlant) -> None:
        self.plant = plant
        self.critical = _critical(plant.network)
        self.setpoint = self.gains.setpoint_fraction * self.critical
        self.receiving = np.array([h for _, h in plant.network.boundaries], dtype=int)
        self.sending = np.array([i for i, _ in plant.network.boundaries], dtype=int)
        self.gate_region = np.array(plant.network.gate_regions, dtype=int)
        self._previous: np.ndarray | None = None

    def _errors(self, observation: RegionsObservation) -> np.ndarray:
        """Per boundary, then per gate: the error each loop regulates."""
        e = (observation.region_accumulation_veh - self.setpoint) / self.critical
        return np.concatenate([e[:, self.receiving] - e[:, self.sending], e[:, self.gate_region]], axis=1)

    def act(self, observation: RegionsObservation) -> Action:
        error = self._errors(observation)
        if self._previous is None:
            batch, n_boundaries = error.shape[0], self.receiving.size
            self._control = np.ones((batch, error.shape[1]))
            self._control[:, :n_boundaries] = self.plant.u_bounds[1]
            self._previous = error
        g = self.gains
        self._control = self._control - g.proportional * (error - self._previous) - g.integral * error
        self._previous = error
        nb = self.receiving.size
        self._control[:, :nb] = np.clip(self._control[:, :nb], *self.plant.u_bounds)
        self._control[:, nb:] = np.clip(self._control[:, nb:], 0.0, 1.0)
        u = self._control[:, :nb].copy()
        if self.gate_region.size == 0:
            return None, u
        return self._control[:, nb:] * self.plant.open_gate_veh_h, u


class OuterPI:
    """The single-region PI on the outer perimeter: one loop on the whole site's accumulation
    (the sum over its regions) against the sum of the regions' critical accumulations (times
    ``setpoint_fraction``), every outer gate at the same share of its capacity, every boundary
    between regions open (at the upper bound of u): what a one-region controller does on a
    multi-region network."""

    name = "pi-outer"

    def __init__(self, gains: RegionsPIGains | None = None):
        self.gains = gains if gains is not None else RegionsPIGains()

    def reset(self, plant: RegionsPlant) -> None:
        self.plant = plant
        self.setpoint = self.gains.setpoint_fraction * float(np.sum(_critical(plant.network)))
        self._previous: np.ndarray | None = None

    def act(self, observation: RegionsObservation) -> Action:
        error = (observation.region_accumulation_veh.sum(axis=1) - self.setpoint) / self.setpoint
        if self._previous is None:
            self._share, self._previous = np.ones_like(error), error
        g = self.gains
        self._share = np.clip(self._share - g.proportional * (error - self._previous) - g.integral * error, 0.0, 1.0)
        self._previous = error
        u = np.full((error.size, len(self.plant.network.boundaries)), self.plant.u_bounds[1])
        if not self.plant.network.gate_regions:
            return None, u
        return self._share[:, None] * self.plant.open_gate_veh_h, u


#: The multi-region controllers by name (the MPC: :mod:`perimeter_dual.controllers.regions_mpc`).
REGIONS_CONTROLLERS = {
    "npc": NoControlRegions,
    "greedy": GreedyRegions,
    "pi-outer": OuterPI,
    "pi-regions": RegionsPI,
}


def run_regions_episode(
    plant: RegionsPlant,
    controller: Any,
    seeds: Any,
    observe: Callable[[RegionsObservation], None] | None = None,
    *,
    acted: Callable[[Any, Any], None] | None = None,
) -> list[Any]:
    """Run ``controller`` on ``plant`` for one episode per seed until every episode has ended
    (the multi-region episode loop); ``observe`` sees every observation, the first included,
    ``acted`` every action (gate rates, boundary control) before the plant takes it.
    Returns the plant's summaries."""
    observation = plant.reset(seeds)
    controller.reset(plant)
    if observe is not None:
        observe(observation)
    while not (np.all(observation.done) or np.any(observation.truncated)):
        action = controller.act(observation)
        if acted is not None:
            acted(*action)
        observation = plant.step(*action)
        if observe is not None:
            observe(observation)
    return plant.summaries()
