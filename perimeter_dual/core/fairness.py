"""Who waits: per-feeder delay, its inequality, and the queues that spill back past a feeder.

Computed the same way on both plants, from the queue at each meter observed at the end of every
control cycle (:attr:`~perimeter_dual.core.records.TimeSeries.meter_queue_veh`; on micro the
vehicles on the feeder link and in SUMO's insertion backlog of that feeder, on macro the NTM's
queue of that meter) and the exogenous trips each feeder generated.

- A feeder's **mean delay** [min per trip] is its queue's vehicle-minutes (trapezoid over the
  cycles, from an empty queue at t = 0) divided by the trips it generated: the time a trip from
  that feeder spends waiting to enter the region, on average.
- **Gini** of the feeders' mean delays: 0 when every feeder waits alike, towards 1 when one
  feeder carries all the waiting. **Jain's index** (sum x)^2 / (n sum x^2): 1 when all are
  equal, 1/n when one feeder carries it all.
- **Spillback**: the part of a meter's queue beyond the feeder's storage
  (:attr:`~perimeter_dual.core.scenario.Scenario.site.feeder_storage_veh`): its peak over feeders and
  cycles [veh] and its vehicle-hours summed over feeders [veh h].

Feeders that generated no trip have no mean delay and are left out of both indices.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["FeederFairness", "feeder_fairness", "gini_index", "jain_index"]


def gini_index(values: Sequence[float] | np.ndarray) -> float:
    """The Gini index of non-negative values (mean absolute difference over twice the mean);
    0 when all are equal (or all zero), NaN for no values."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return math.nan
    if np.any(x < 0) or not np.all(np.isfinite(x)):
        raise ValueError(f"gini_index needs finite values >= 0; got {x[(x < 0) | ~np.isfinite(x)][:3].tolist()}")
    mean = x.mean()
    if mean == 0:
        return 0.0
    return float(np.abs(x[:, None] - x[None, :]).mean() / (2.0 * mean))


def jain_index(values: Sequence[float] | np.ndarray) -> float:
    """Jain's fairness index (sum x)^2 / (n sum x^2) of non-negative values: 1 when all are equal
    (or all zero), 1/n when one holds everything; NaN for no values."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return math.nan
    if np.any(x < 0) or not np.all(np.isfinite(x)):
        raise ValueError(f"jain_index needs finite values >= 0; got {x[(x < 0) | ~np.isfinite(x)][:3].tolist()}")
    square_sum = float(np.sum(x * x))
    if square_sum == 0:
        return 1.0
    return float(x.sum() ** 2 / (x.size * square_sum))


@dataclass(frozen=True)
class FeederFairness:
    """The fairness of one episode across its feeders (see the module docstring).

    ``delay_min``: each feeder's mean delay [min per trip] (NaN: the feeder generated no trip).
    ``gini`` / ``jain``: of those delays. ``max_feeder_queue_veh``: the longest queue at any
    meter in any cycle. ``max_spillback_veh`` / ``spillback_veh_h``: the queue beyond the
    feeder's storage, its peak and its vehicle-hours.
    """

    delay_min: tuple[float, ...]
    gini: float
    jain: float
    max_feeder_queue_veh: float
    max_spillback_veh: float
    spillback_veh_h: float
    storage_veh: float

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["delay_min"] = list(self.delay_min)
        return out

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> FeederFairness:
        """From :meth:`to_dict`'s JSON (null is NaN); ValueError naming the field that is wrong."""
        try:
            delays = tuple(math.nan if v is None else float(v) for v in doc["delay_min"])
            numbers = {
                k: math.nan if doc[k] is None else float(doc[k])
                for k in ("gini", "jain", "max_feeder_queue_veh", "max_spillback_veh", "spillback_veh_h", "storage_veh")
            }
        except KeyError as exc:
            raise ValueError(f"feeder_fairness is missing the field {exc.args[0]!r}") from None
        except (TypeError, ValueError):
            raise ValueError("feeder_fairness: every field must be a number (delay_min a list of numbers)") from None
        return cls(delay_min=delays, **numbers)


def feeder_fairness(
    meter_queue_veh: np.ndarray | Sequence[Sequence[float]],
    cycle_s: float,
    trips_per_feeder: np.ndarray | Sequence[float],
    storage_veh: float,
) -> FeederFairness:
    """The fairness of an episode from its meter queues, shape (cycles, n_feeders), observed at
    the end of each cycle of ``cycle_s`` seconds, and the exogenous trips of each feeder."""
    queue = np.asarray(meter_queue_veh, dtype=float)
    trips = np.asarray(trips_per_feeder, dtype=float)
    if queue.ndim != 2 or queue.shape[1] != trips.shape[0]:
        raise ValueError(
            f"meter_queue_veh must have shape (cycles, {trips.shape[0]}) (one queue per feeder); got {queue.shape}"
        )
    if not cycle_s > 0 or not storage_veh > 0:
        raise ValueError(f"cycle_s and storage_veh must be > 0; got {cycle_s} and {storage_veh}")
    with_start = np.vstack([np.zeros((1, queue.shape[1])), queue])
    veh_min = 0.5 * (with_start[1:] + with_start[:-1]).sum(axis=0) * cycle_s / 60.0
    delay = np.where(trips > 0, veh_min / np.where(trips > 0, trips, 1.0), math.nan)
    measured = delay[np.isfinite(delay)]
    spilled = np.maximum(with_start - storage_veh, 0.0)
    spill_veh_h = 0.5 * (spilled[1:] + spilled[:-1]).sum() * cycle_s / 3600.0
    return FeederFairness(
        delay_min=tuple(float(v) for v in delay),
        gini=gini_index(measured),
        jain=jain_index(measured),
        max_feeder_queue_veh=float(queue.max(initial=0.0)),
        max_spillback_veh=float(spilled.max(initial=0.0)),
        spillback_veh_h=float(spill_veh_h),
        storage_veh=float(storage_veh),
    )
