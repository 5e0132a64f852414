"""Controllers that need no model: no perimeter control, a fixed rate, and PI gating.

All of them work on a single observation and, elementwise, on a batch of observations (the
arrays of a :class:`~macro.plant.BatchMacroPlant` observation), so the same object drives one
episode or a thousand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation

__all__ = ["FixedRate", "NoControl", "PIController", "PIGains", "pi_gains_from_mfd"]


class NoControl:
    """No perimeter control (NPC): the meters never restrict."""

    name = "npc"

    def reset(self, scenario: Scenario) -> None:
        self.scenario = scenario

    def act(self, observation: Observation) -> None:
        return None


class FixedRate:
    """The same metering rate [veh/h per meter] in every cycle (on an imported site, the mean
    gate's: each gate gets it times its weight, :attr:`site.meter_weights`)."""

    name = "fixed"

    def __init__(self, rate_veh_h: float):
        if not (isinstance(rate_veh_h, (int, float)) and math.isfinite(rate_veh_h) and rate_veh_h > 0):
            raise ValueError(f"FixedRate.rate_veh_h must be a finite number > 0; got {rate_veh_h!r}")
        self.rate_veh_h = float(rate_veh_h)

    def reset(self, scenario: Scenario) -> None:
        low, high = scenario.min_rate_veh_h, scenario.max_rate_veh_h
        if not low <= self.rate_veh_h <= high:
            raise ValueError(f"FixedRate.rate_veh_h must be in [{low}, {high}] veh/h; got {self.rate_veh_h}")
        self.scenario = scenario

    def act(self, observation: Observation) -> np.ndarray:
        shape = np.shape(observation.feeder_queue_veh)
        return np.broadcast_to(self.rate_veh_h * np.asarray(self.scenario.site.meter_weights), shape).copy()


@dataclass(frozen=True)
class PIGains:
    """Gains of the PI gating law on the total inflow.

    ``kp_per_h``: K_P [veh/h per veh]; ``ki_per_h``: K_I [veh/h per veh];
    ``setpoint_veh``: the target accumulation N_hat [veh].
    """

    kp_per_h: float
    ki_per_h: float
    setpoint_veh: float

    def __post_init__(self) -> None:
        for name in ("kp_per_h", "ki_per_h", "setpoint_veh"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"PIGains.{name} must be a finite number >= 0; got {value!r}")
        if self.setpoint_veh <= 0:
            raise ValueError(f"PIGains.setpoint_veh must be > 0 veh; got {self.setpoint_veh}")


def pi_gains_from_mfd(
    critical_accumulation_veh: float,
    control_cycle_s: float,
    *,
    setpoint_fraction: float = 1.0,
    closed_loop_pole: float = 0.8,
) -> PIGains:
    """PI gains from the MFD by pole placement on the linearised region at the set-point.

    Near the critical accumulation dG/dN = 0, so one cycle of the region is the integrator
    N(k+1) = N(k) + b q_in(k) + disturbance with b = T / 3600 h. The velocity-form PI
    q_in(k) = q_in(k-1) - K_P dN(k) + K_I (N_hat - N(k)) then gives the closed-loop polynomial
    z^2 + (b K_P + b K_I - 2) z + (1 - b K_P); a double pole at p gives
    K_P = (1 - p^2) / b and K_I = (1 - p)^2 / b. p = 0.8 (a slow, well-damped loop) gives
    K_P = 13.5 and K_I = 1.5 per hour at T = 96 s (the study's Aimsun tuning: 36.88 and 1.24).
    The set-point is ``setpoint_fraction`` times the critical accumulation.
    """
    if not 0 <= closed_loop_pole < 1:
        raise ValueError(f"closed_loop_pole must be in [0, 1); got {closed_loop_pole}")
    if not (math.isfinite(critical_accumulation_veh) and critical_accumulation_veh > 0):
        raise ValueError(f"critical_accumulation_veh must be > 0; got {critical_accumulation_veh}")
    if not (math.isfinite(setpoint_fraction) and setpoint_fraction > 0):
        raise ValueError(f"setpoint_fraction must be > 0; got {setpoint_fraction}")
    b = control_cycle_s / 3600.0
    p = closed_loop_pole
    return PIGains(
        kp_per_h=(1 - p * p) / b,
        ki_per_h=(1 - p) ** 2 / b,
        setpoint_veh=setpoint_fraction * critical_accumulation_veh,
    )


class PIController:
    """Feedback gating (Keyvan-Ekbatani et al. 2012) on the total inflow [veh/h].

    q_in(k) = q_in(k-1) - K_P [N(k) - N(k-1)] + K_I [N_hat - N(k)], split over the meters by
    their weights (:attr:`site.meter_weights`: evenly on the grid, by each gate's traffic on an
    imported site) and so within each meter's bounds. Anti-windup: q_in(k-1) is the *bounded* total
    actually commanded, so the integral never runs away while the rate sits at a bound.
    The first cycle commands the upper bound.
    """

    name = "pi"

    def __init__(self, gains: PIGains):
        self.gains = gains

    def reset(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._previous_total_veh_h: np.ndarray | float | None = None
        self._previous_accumulation: np.ndarray | float | None = None

    def act(self, observation: Observation) -> np.ndarray:
        s, g = self.scenario, self.gains
        n = np.asarray(observation.accumulation_veh, dtype=float)
        m = s.site.n_feeders
        weights = np.asarray(s.site.meter_weights, dtype=float)
        low, high = weights.sum() * s.min_rate_veh_h, weights.sum() * s.max_rate_veh_h
        if self._previous_total_veh_h is None:
            total = np.full(n.shape, high)
        else:
            total = (
                self._previous_total_veh_h
                - g.kp_per_h * (n - self._previous_accumulation)
                + g.ki_per_h * (g.setpoint_veh - n)
            )
        total = np.clip(total, low, high)
        self._previous_total_veh_h = total
        self._previous_accumulation = n
        if np.all(weights == 1.0):  # even: the grid's split, to the last digit
            return np.repeat(np.asarray(total / m)[..., None], m, axis=-1)
        return np.asarray(total)[..., None] * (weights / weights.sum())
