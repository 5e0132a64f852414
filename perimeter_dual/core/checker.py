"""``check_plant``: the Plant protocol's contract, checked on a real episode of any plant.

In the spirit of Gymnasium's ``utils/env_checker``: one function a plant author (or a test)
runs to learn whether a plant keeps the promises the runner, the tables and the env rely on.
It runs one whole episode under a fixed programme of actions, then the first cycles again, and
raises :class:`PlantContractError` naming the first promise broken:

- ``reset(seed)`` and the same actions give the same observations (seeded determinism), also
  after ``close()``; ``close()`` twice is harmless;
- observations have the scenario's shapes (one queue per meter, four future-demand classes)
  and finite, non-negative counts; production is finite or NaN (a plant that does not
  measure it, SUMO's meso mode);
- vehicle conservation at every step: generated and finished trips never decrease, the
  trips completed in a cycle are exactly the rise of the finished count, no more vehicles are
  inside and queued than trips present; at the end of a completed episode every trip of the
  demand definition (:func:`~perimeter_dual.core.demand.sample_trips`) was generated and
  finished;
- the summary: an :class:`~perimeter_dual.core.types.EpisodeStatus`, completed exactly when
  the last observation is ``done``, TTS = inside + outside, trip counts equal to the last
  observation's; a rate above the bound is clipped and counted (one per meter); a NaN rate is
  refused with ValueError and changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from perimeter_dual.core.demand import sample_trips
from perimeter_dual.core.types import EpisodeStatus, Observation, Plant

__all__ = ["PlantContractError", "check_plant"]

#: Vehicle counts of a fluid (macro) plant are floats: they agree to this tolerance [veh].
_COUNT_TOLERANCE_VEH = 1e-6
#: A completed episode has finished every trip; a fluid plant ends with under half a vehicle left.
_END_TOLERANCE_VEH = 0.5
#: Cycles run again after close() to check determinism.
_REPLAY_CYCLES = 4


class PlantContractError(AssertionError):
    """A plant broke a promise of the Plant protocol (the message says which, and when)."""


def check_plant(plant: Plant, *, seed: int = 1) -> None:
    """Check ``plant`` against the Plant protocol's contract (see the module docstring).

    Runs one whole episode of replication ``seed`` (keep the scenario small for SUMO) and
    closes the plant. Raises :class:`PlantContractError` on the first violation.
    """
    scenario = plant.scenario
    first = _run(plant, seed, cycles=scenario.n_control_cycles)
    summary = plant.summary()
    _check_summary(plant, first, summary, seed)
    plant.close()
    replay = _run(plant, seed, cycles=_REPLAY_CYCLES)  # reset() after close()
    plant.close()
    plant.close()  # twice is harmless
    for k, (a, b) in enumerate(zip(first, replay)):
        _require(_same(a, b), f"cycle {k}: the same seed and actions gave another observation ({_diff(a, b)})")


def _action(plant: Plant, cycle: int) -> np.ndarray | None:
    """The check's programme: no control first, one cycle above the bound, then a mid rate."""
    s = plant.scenario
    if cycle == 0:
        return None
    if cycle == 1:
        return np.full(s.n_feeders, s.max_rate_veh_h + 50.0)
    return np.full(s.n_feeders, 0.5 * (s.min_rate_veh_h + s.max_rate_veh_h))


def _run(plant: Plant, seed: int, *, cycles: int) -> list[Observation]:
    observations = [plant.reset(seed)]
    _check_observation(plant, observations[0], None, 0)
    for k in range(cycles):
        if observations[-1].over:
            break
        if k == 2:
            _check_nan_refused(plant)
        obs = plant.step(_action(plant, k))
        _check_observation(plant, obs, observations[-1], k + 1)
        observations.append(obs)
    return observations


def _check_nan_refused(plant: Plant) -> None:
    bad = np.full(plant.scenario.n_feeders, math.nan)
    try:
        plant.step(bad)
    except ValueError:
        return
    raise PlantContractError("step() with a NaN metering rate must raise ValueError (and change nothing)")


def _check_observation(plant: Plant, obs: Observation, previous: Observation | None, k: int) -> None:
    s = plant.scenario
    where = f"cycle {k}"
    _require(
        np.shape(obs.feeder_queue_veh) == (s.n_feeders,), f"{where}: feeder_queue_veh must have shape ({s.n_feeders},)"
    )
    _require(np.shape(obs.future_demand_veh) == (4,), f"{where}: future_demand_veh must have shape (4,)")
    counts = {
        "accumulation_veh": obs.accumulation_veh,
        "inner_density_veh_km": obs.inner_density_veh_km,
        "feeder_density_veh_km": obs.feeder_density_veh_km,
        "trips_completed_veh": obs.trips_completed_veh,
        "trips_generated_veh": obs.trips_generated_veh,
        "trips_finished_veh": obs.trips_finished_veh,
        "feeder_queue_veh": np.min(obs.feeder_queue_veh),
        "future_demand_veh": np.min(obs.future_demand_veh),
    }
    for name, value in counts.items():
        _require(math.isfinite(float(value)) and float(value) >= -_COUNT_TOLERANCE_VEH, f"{where}: {name} = {value}")
    production = float(obs.production_veh_km_h)
    _require(math.isnan(production) or production >= 0, f"{where}: production_veh_km_h = {production}")
    present = obs.trips_generated_veh - obs.trips_finished_veh
    _require(
        obs.accumulation_veh + obs.feeder_queue_total_veh <= present + _COUNT_TOLERANCE_VEH,
        f"{where}: {obs.accumulation_veh:.3f} veh inside and {obs.feeder_queue_total_veh:.3f} queued, "
        f"but only {present:.3f} trips present (generated - finished)",
    )
    if previous is None:
        return
    _require(obs.time_s > previous.time_s, f"{where}: time_s did not advance ({previous.time_s} -> {obs.time_s})")
    _require(
        obs.trips_generated_veh >= previous.trips_generated_veh - _COUNT_TOLERANCE_VEH,
        f"{where}: fewer trips generated",
    )
    rise = obs.trips_finished_veh - previous.trips_finished_veh
    _require(
        abs(rise - obs.trips_completed_veh) <= _COUNT_TOLERANCE_VEH,
        f"{where}: {obs.trips_completed_veh} trips completed in the cycle, but the finished count rose by {rise}",
    )


def _check_summary(plant: Plant, observations: list[Observation], summary, seed: int) -> None:
    last = observations[-1]
    _require(
        isinstance(summary.status, EpisodeStatus), f"summary().status must be an EpisodeStatus; got {summary.status!r}"
    )
    _require(
        (summary.status is EpisodeStatus.COMPLETED) == bool(last.done),
        f"summary().status is {summary.status} but the last observation has done={last.done}",
    )
    _require(
        summary.status is not EpisodeStatus.RUNNING and last.over,
        f"the episode did not end within the scenario's {plant.scenario.n_control_cycles} cycles "
        f"(status {summary.status}; a plant truncates at its cap)",
    )
    _require(
        math.isclose(summary.tts_h, summary.tts_inside_h + summary.tts_outside_h, rel_tol=1e-9, abs_tol=1e-9),
        f"TTS {summary.tts_h} h != inside {summary.tts_inside_h} + outside {summary.tts_outside_h}",
    )
    for name, seen in (("trips_generated", last.trips_generated_veh), ("trips_completed", last.trips_finished_veh)):
        value = getattr(summary, name)
        _require(abs(value - seen) <= _COUNT_TOLERANCE_VEH, f"summary().{name} = {value}, last observation {seen}")
    _require(
        summary.clipped_actions == plant.scenario.n_feeders,
        f"one cycle of rates above the bound on {plant.scenario.n_feeders} meters: clipped_actions = "
        f"{summary.clipped_actions}",
    )
    if last.done:
        trips = len(sample_trips(plant.scenario, seed))
        for name, value, tolerance in (
            ("generated", last.trips_generated_veh, 1e-9 * trips),
            ("finished", last.trips_finished_veh, _END_TOLERANCE_VEH),
        ):
            _require(
                abs(value - trips) <= tolerance + _COUNT_TOLERANCE_VEH,
                f"a completed episode {name} {value} trips; the demand definition has {trips}",
            )


def _same(a: Observation, b: Observation) -> bool:
    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name), equal_nan=True) for f in fields(a))


def _diff(a: Observation, b: Observation) -> str:
    names = [f.name for f in fields(a) if not np.array_equal(getattr(a, f.name), getattr(b, f.name), equal_nan=True)]
    return ", ".join(names)


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise PlantContractError(message)
