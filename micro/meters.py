"""Flow-meter programmes: how many vehicles each meter releases per cycle, and when.

A meter is a traffic light across all lanes of a feeder link. For a commanded rate q [veh/h]
and a control cycle T [s] a meter should release q T / 3600 vehicles per cycle. Whole
vehicles are released and the fractional remainder is carried to the next cycle, so over
time the realised rate equals the commanded one (when the queue holds enough vehicles).

A release *slot* is a short green (``green_s``, one vehicle per lane, as in one-car-per-green
ramp metering) on as many lanes as vehicles remain to be released; slots are spread evenly over
the cycle and red fills the rest. No perimeter control is a single all-green phase.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["meter_phases", "npc_phases", "release_counts"]


def release_counts(
    metering_rate_veh_h: np.ndarray, cycle_s: float, remainder_veh: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Whole vehicles to release this cycle per meter, and the fractional remainder carried on.

    ``metering_rate_veh_h``: commanded rate per meter [veh/h]; ``remainder_veh``: what the last
    cycle did not release [veh] (in [0, 1)).
    """
    target = np.asarray(metering_rate_veh_h, dtype=float) * cycle_s / 3600.0 + remainder_veh
    counts = np.floor(target + 1e-9)
    return counts.astype(np.int64), np.clip(target - counts, 0.0, None)


def npc_phases(cycle_s: float, n_lanes: int) -> list[tuple[float, str]]:
    """No perimeter control: green on every lane for the whole cycle."""
    return [(float(cycle_s), "G" * n_lanes)]


def meter_phases(
    count: int, cycle_s: float, n_lanes: int, green_s: float, first_lane: int = 0
) -> list[tuple[float, str]]:
    """The phases (duration [s], state) of one meter cycle that release ``count`` vehicles.

    ``first_lane`` rotates which lane a partial slot (fewer vehicles than lanes) opens, so that
    the lanes are served evenly across cycles. Durations are whole seconds and sum to the cycle.
    """
    if count < 0:
        raise ValueError(f"count must be >= 0; got {count}")
    cycle = round(cycle_s)
    green = max(1, round(green_s))
    if count == 0:
        return [(float(cycle), "r" * n_lanes)]
    n_slots = math.ceil(count / n_lanes)
    if n_slots * green > cycle:
        raise ValueError(
            f"a {cycle_s} s cycle cannot hold {n_slots} release slots of {green_s} s "
            f"({count} vehicles on {n_lanes} lanes)"
        )
    starts = [math.floor(k * cycle / n_slots) for k in range(n_slots)] + [cycle]
    phases: list[tuple[float, str]] = []
    left = count
    for k in range(n_slots):
        open_lanes = min(n_lanes, left)
        left -= open_lanes
        lanes = {(first_lane + i) % n_lanes for i in range(open_lanes)}
        state = "".join("G" if i in lanes else "r" for i in range(n_lanes))
        red = starts[k + 1] - starts[k] - green
        phases.append((float(green), state))
        if red > 0:
            phases.append((float(red), "r" * n_lanes))
    return phases
