"""Per-gate controllers that need no model: PI's total inflow split over the gates by queue balancing.

The split follows the queue-balancing idea of Kouvelas et al. (2017) and Keyvan-Ekbatani et al.
(2019): the regional law (PI) decides how many vehicles may enter, the split decides through which
gates, so that every feeder's queue ends the cycle at the same share of its storage, as far as the
rate bounds allow.
"""

from __future__ import annotations

import numpy as np

from perimeter_dual.controllers.basic import PIController, PIGains
from perimeter_dual.core.demand import OD_CLASSES
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation

__all__ = ["QueueBalancedPI", "balanced_split", "gate_classes", "split_class_rates"]

#: Bisection steps of the balancing level: the level's bracket shrinks 2^-60 times.
_BISECTION_STEPS = 60


def balanced_split(
    total_veh_h: np.ndarray | float,
    queue_veh: np.ndarray,
    arrivals_veh: np.ndarray,
    storage_veh: float,
    cycle_s: float,
    bounds_veh_h: tuple[float, float],
) -> np.ndarray:
    """Rates per gate [veh/h], shape of ``queue_veh`` (..., n_gates), that sum to ``total_veh_h``
    (...,) and leave every queue at the same share lambda of its storage after the cycle:
    r_m = clip((Q_m + a_m - lambda S) / T, low, high), lambda found by bisection (the sum falls
    monotonically in lambda). ``arrivals_veh``: the vehicles each gate expects in the cycle.
    ``total_veh_h`` must lie in [n low, n high] (the PI law clips it there)."""
    low, high = bounds_veh_h
    cycle_h = cycle_s / 3600.0
    target = np.asarray(total_veh_h, dtype=float)[..., None]
    backlog = np.asarray(queue_veh, dtype=float) + np.asarray(arrivals_veh, dtype=float)
    n = backlog.shape[-1]
    if np.any(target < n * low - 1e-6) or np.any(target > n * high + 1e-6):
        raise ValueError(f"total_veh_h must lie in [{n * low}, {n * high}] veh/h; got {target.ravel()[:3].tolist()}")

    def rates(level: np.ndarray) -> np.ndarray:
        return np.clip((backlog - level * storage_veh) / cycle_h, low, high)

    # every gate at its upper bound below `lower`, at its lower bound above `upper`
    lower = ((backlog - high * cycle_h) / storage_veh).min(axis=-1, keepdims=True)
    upper = ((backlog - low * cycle_h) / storage_veh).max(axis=-1, keepdims=True)
    for _ in range(_BISECTION_STEPS):
        middle = 0.5 * (lower + upper)
        too_much = rates(middle).sum(axis=-1, keepdims=True) > target
        lower = np.where(too_much, middle, lower)
        upper = np.where(too_much, upper, middle)
    return rates(0.5 * (lower + upper))


def gate_classes(scenario: Scenario) -> tuple[np.ndarray, ...]:
    """The gates grouped by their share of the exogenous demand (feeder indices, each class in
    index order, classes by falling share): one class when the demand is uniform."""
    shares = np.round(np.asarray(scenario.feeder_demand_shares()), 12)
    return tuple(np.flatnonzero(shares == value) for value in sorted(set(shares.tolist()), reverse=True))


def split_class_rates(
    class_rate_veh_h: np.ndarray, classes: tuple[np.ndarray, ...], observation: Observation, scenario: Scenario
) -> np.ndarray:
    """Rates per gate [veh/h], shape (..., n_feeders), from one rate per gate of each class
    (..., n_classes): each class's inflow (its rate times its gates) split over its gates by
    :func:`balanced_split` on the measured queues and the arrivals the demand definition expects
    at each gate in the next cycle. Works on one observation or a batch."""
    s = scenario
    rate = np.asarray(class_rate_veh_h, dtype=float)
    queue = np.maximum(np.asarray(observation.feeder_queue_veh, dtype=float), 0.0)
    exogenous_next = np.asarray(observation.future_demand_veh, dtype=float)[..., OD_CLASSES.index("12")]
    arrivals = exogenous_next[..., None] * np.asarray(s.feeder_demand_shares())
    action = np.empty(queue.shape)
    for c, gates in enumerate(classes):
        if len(gates) == 1:  # a class of one gate keeps its rate
            action[..., gates] = np.clip(rate[..., c : c + 1], s.min_rate_veh_h, s.max_rate_veh_h)
            continue
        action[..., gates] = balanced_split(
            rate[..., c] * len(gates),
            queue[..., gates],
            arrivals[..., gates],
            s.site.feeder_storage_veh,
            s.control_cycle_s,
            (s.min_rate_veh_h, s.max_rate_veh_h),
        )
    return action


class QueueBalancedPI:
    """PI gating on the total inflow (:class:`PIController`, the same law and gains), split over
    the gates by :func:`balanced_split`: queues measured at the meters, and each feeder's expected
    arrivals in the next cycle from the demand definition (n12 times the feeder's share)."""

    name = "pi-balanced"

    def __init__(self, gains: PIGains):
        self.gains = gains
        self._pi = PIController(gains)

    def reset(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._pi.reset(scenario)
        self._all_gates = (np.arange(scenario.site.n_feeders),)

    def act(self, observation: Observation) -> np.ndarray:
        per_gate = self._pi.act(observation).mean(axis=-1, keepdims=True)  # PI's total over the gates
        return split_class_rates(per_gate, self._all_gates, observation, self.scenario)
