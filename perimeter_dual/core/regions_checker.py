"""The contract of a multi-region plant (``macro.regions_plant.RegionsPlant`` and any other with
its observation), checked by running it: vehicles conserved in every region at every control
cycle and over the whole network, no negative state, a NaN control refused, the same seed the
same episode.

Duck-typed on the plant's observation fields, so this module imports no plant.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from perimeter_dual.core.checker import PlantContractError

__all__ = ["check_regions_plant"]

_TOLERANCE_VEH = 1e-6


def check_regions_plant(
    make_plant: Callable[[], Any], act: Callable[[Any, int], tuple[Any, Any]], *, seeds: tuple[int, ...] = (1, 2)
) -> None:
    """Run a plant from ``make_plant()`` for ``seeds`` under ``act(observation, cycle)`` and raise
    :class:`~perimeter_dual.core.checker.PlantContractError` naming the first broken rule."""
    plant = make_plant()
    trajectory = _run(plant, act, seeds)
    _require(len(trajectory) > 1, "the plant ended its episodes at reset")
    again = _run(make_plant(), act, seeds)
    for k, (a, b) in enumerate(zip(trajectory, again)):
        _require(
            np.array_equal(a.accumulation_veh, b.accumulation_veh),
            f"cycle {k}: the same seeds gave another accumulation (a draw not seeded from the seed)",
        )
    _check_nan_refused(make_plant(), seeds)


def _run(plant: Any, act: Callable[[Any, int], tuple[Any, Any]], seeds: tuple[int, ...]) -> list[Any]:
    try:
        return _trajectory(plant, act, seeds)
    finally:
        _close(plant)


def _close(plant: Any) -> None:
    """Release what the plant holds (a SUMO run: one per process); numpy plants hold nothing."""
    close = getattr(plant, "close", None)
    if callable(close):
        close()


def _trajectory(plant: Any, act: Callable[[Any, int], tuple[Any, Any]], seeds: tuple[int, ...]) -> list[Any]:
    observation = plant.reset(list(seeds))
    trajectory = [observation]
    cycle = 0
    while not (np.all(observation.done) or np.any(observation.truncated)):
        previous = observation
        observation = plant.step(*act(observation, cycle))
        _check_cycle(previous, observation, cycle)
        trajectory.append(observation)
        cycle += 1
    return trajectory


def _check_cycle(before: Any, after: Any, cycle: int) -> None:
    """Per region: N(t+1) - N(t) = entered + transferred in - out - completed; network-wide:
    generated = inside + at the gates + in the backlogs + outside the regions + completed; the
    vehicles that reached each outer gate never fewer than before nor than its queue; nothing
    negative."""
    change = after.region_accumulation_veh - before.region_accumulation_veh
    flows = after.entered_veh + after.transfer_in_veh - after.transfer_out_veh - after.completed_veh
    gap = np.abs(change - flows)
    scale = 1.0 + np.abs(before.region_accumulation_veh)
    _require(
        bool(np.all(gap <= _TOLERANCE_VEH * scale)),
        f"cycle {cycle}: a region's vehicles are not conserved (largest gap {float(np.max(gap)):.3g} veh)",
    )
    present = (
        after.region_accumulation_veh.sum(axis=1)
        + after.gate_queue_veh.sum(axis=1)
        + after.inner_backlog_veh.sum(axis=1)
        + after.outside_veh
    )
    lost = np.abs(after.trips_generated_veh - present - after.trips_completed_veh)
    _require(
        bool(np.all(lost <= _TOLERANCE_VEH * (1.0 + after.trips_generated_veh))),
        f"cycle {cycle}: trips generated != present + completed (largest gap {float(np.max(lost)):.3g} veh)",
    )
    reached = np.asarray(after.gate_arrived_veh) - np.asarray(before.gate_arrived_veh)
    _require(
        bool(np.all(reached >= -_TOLERANCE_VEH)),
        f"cycle {cycle}: the vehicles that reached an outer gate went down ({float(np.min(reached)):.3g} veh)",
    )
    short = np.asarray(after.gate_queue_veh) - np.asarray(after.gate_arrived_veh)
    _require(
        bool(np.all(short <= _TOLERANCE_VEH * (1.0 + np.asarray(after.gate_arrived_veh)))),
        f"cycle {cycle}: an outer gate queues more vehicles than reached it (by {float(np.max(short)):.3g} veh)",
    )
    names = ("accumulation_veh", "gate_queue_veh", "inner_backlog_veh", "outside_veh", "transfer_veh", "completed_veh")
    for name in names:
        values = np.asarray(getattr(after, name))
        _require(bool(np.all(values >= -_TOLERANCE_VEH)), f"cycle {cycle}: {name} went negative ({values.min():.3g})")


def _check_nan_refused(plant: Any, seeds: tuple[int, ...]) -> None:
    plant.reset(list(seeds))
    n_boundaries, n_gates = len(plant.network.boundaries), len(plant.network.gate_regions)
    action = (None, np.full(n_boundaries, np.nan)) if n_boundaries else (np.full(n_gates, np.nan), None)
    try:
        plant.step(*action)
    except ValueError:
        return
    finally:
        _close(plant)
    raise PlantContractError("a NaN control was accepted")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise PlantContractError(message)
