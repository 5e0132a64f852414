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
- vehicle conservation at every step: trips are generated as the demand definition
  (:func:`~perimeter_dual.core.demand.sample_trips`) departs them, generated and finished
  trips never decrease, the trips completed in a cycle are exactly the rise of the finished
  count, no more vehicles are inside and queued than trips present; where the plant's summary
  counts its own backlog of inner trips waiting to enter (``extra["inner_backlog_veh"]``, the
  macro plant), generated = inside + queued + backlog + finished exactly, so a vehicle lost
  from the accumulation or from a meter's queue is caught the cycle it is lost; at the end of
  a completed episode every trip of the demand definition was generated and finished;
- the summary, after every step (the accounting so far) and at the end: trip counts equal to
  the observation's; its TTS starts at 0 and rises each cycle by what the vehicles present
  can have spent, between T (p - c) and T (p + a) (p present at the cycle's start, c trips
  completed and a generated in it); an :class:`~perimeter_dual.core.types.EpisodeStatus`,
  completed exactly when the last observation is ``done``; TTS = inside + outside, and each
  of the three the integral of the observed counts (trapezoid over the cycles: inside = the
  accumulation, outside = the rest of the trips present) within :data:`TTS_TOLERANCE` (a plant
  that counts whole vehicles, SUMO, is sampled once per cycle in step with its meters and
  signals: its split is held only to what its counts allow in each cycle); a rate above the
  bound is clipped and counted (one per meter); a NaN rate is refused with ValueError and
  changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from perimeter_dual.core.demand import sample_trips
from perimeter_dual.core.types import EpisodeStatus, Observation, Plant, PlantSummary

__all__ = ["TTS_TOLERANCE", "PlantContractError", "check_plant"]

#: Vehicle counts of a fluid (macro) plant are floats: they agree to this tolerance [veh].
_COUNT_TOLERANCE_VEH = 1e-6
#: A completed episode has finished every trip; a fluid plant ends with under half a vehicle left.
_END_TOLERANCE_VEH = 0.5
#: Cycles run again after close() to check determinism.
_REPLAY_CYCLES = 4
#: How far a summary's TTS [h] may be from the trapezoid integral of the observed counts:
#: (relative, absolute [veh h]) for the total and for each part, by the kind of counts. A fluid
#: plant (the macro NTM, sub-stepped) keeps its total within 0.05 h and its split within about
#: 1 h of the trapezoid; SUMO's counts (whole vehicles), read at the end of each cycle in step
#: with the meters and the signals, put its total within about 1 % (docs/results/quick) and its
#: split 5 to 15 % off: its parts (None) are held only to what the counts allow in each cycle.
TTS_TOLERANCE: dict[str, dict[str, tuple[float, float] | None]] = {
    "fluid": {"total": (1e-3, 0.5), "parts": (1e-3, 1.5)},
    "whole vehicles": {"total": (0.02, 1.0), "parts": None},
}


class PlantContractError(AssertionError):
    """A plant broke a promise of the Plant protocol (the message says which, and when)."""


def check_plant(plant: Plant, *, seed: int = 1) -> None:
    """Check ``plant`` against the Plant protocol's contract (see the module docstring).

    Runs one whole episode of replication ``seed`` (keep the scenario small for SUMO) and
    closes the plant. Raises :class:`PlantContractError` on the first violation.
    """
    scenario = plant.scenario
    departs = np.sort(np.asarray(sample_trips(scenario, seed).depart_s, dtype=float))
    first = _run(plant, seed, cycles=scenario.n_control_cycles, departs=departs)
    summary = plant.summary()
    _check_summary(plant, first, summary, seed)
    _check_tts_integral(first, summary, scenario.control_cycle_s)
    plant.close()
    replay = _run(plant, seed, cycles=_REPLAY_CYCLES, departs=departs)  # reset() after close()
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
        return s.rate_bounds_veh_h()[1] + 50.0
    return 0.5 * sum(s.rate_bounds_veh_h())


def _run(plant: Plant, seed: int, *, cycles: int, departs: np.ndarray) -> list[Observation]:
    observations = [plant.reset(seed)]
    _check_observation(plant, observations[0], None, 0)
    bounds_h = np.zeros(2)  # what the trips present can have spent so far: at least, at most [h]
    summaries = [_check_accounting(plant, observations[0], None, None, departs, bounds_h)]
    for k in range(cycles):
        if observations[-1].over:
            break
        if k == 2:
            _check_nan_refused(plant)
        obs = plant.step(_action(plant, k))
        _check_observation(plant, obs, observations[-1], k + 1)
        summaries.append(_check_accounting(plant, obs, observations[-1], summaries[-1], departs, bounds_h, k + 1))
        observations.append(obs)
    return observations


def _check_accounting(
    plant: Plant,
    obs: Observation,
    previous: Observation | None,
    previous_summary: PlantSummary | None,
    departs: np.ndarray,
    bounds_h: np.ndarray,
    k: int = 0,
) -> PlantSummary:
    """After reset and each step: trips generated as the demand departs them, the summary so far
    (its counts, its own backlog where it keeps one, its TTS's rise) consistent with the
    observation; returns the summary."""
    where = f"cycle {k}"
    t = float(obs.time_s)
    low, high = np.searchsorted(departs, t, side="left"), np.searchsorted(departs, t, side="right")
    _require(
        low - _COUNT_TOLERANCE_VEH <= obs.trips_generated_veh <= high + _COUNT_TOLERANCE_VEH,
        f"{where}: {obs.trips_generated_veh} trips generated by t = {t:.0f} s; the demand definition departs "
        f"{low}" + ("" if high == low else f" to {high}"),
    )
    summary = plant.summary()
    for name, seen in (("trips_generated", obs.trips_generated_veh), ("trips_completed", obs.trips_finished_veh)):
        value = getattr(summary, name)
        _require(abs(value - seen) <= _COUNT_TOLERANCE_VEH, f"{where}: summary().{name} = {value}, observation {seen}")
    present = obs.trips_generated_veh - obs.trips_finished_veh
    backlog = summary.extra.get("inner_backlog_veh")
    if backlog is not None:  # the plant counts its own backlog: conservation is exact
        # a plant whose trips also drive outside the region counts them too (an imported site's macro plant)
        travelling = summary.extra.get("outside_travelling_veh", 0.0)
        held = obs.accumulation_veh + obs.feeder_queue_total_veh + backlog + travelling
        _require(
            abs(present - held) <= _COUNT_TOLERANCE_VEH * max(1.0, obs.trips_generated_veh),
            f"{where}: {obs.trips_generated_veh:.6f} generated - {obs.trips_finished_veh:.6f} finished = "
            f"{present:.6f} trips present, but {obs.accumulation_veh:.6f} inside + {obs.feeder_queue_total_veh:.6f} "
            f"queued + {backlog:.6f} in the summary's inner backlog = {held:.6f} (a vehicle lost or made)",
        )
    _check_tts_so_far(summary, obs, previous, previous_summary, plant.scenario.control_cycle_s, bounds_h, where)
    return summary


def _check_tts_so_far(
    summary: PlantSummary,
    obs: Observation,
    previous: Observation | None,
    previous_summary: PlantSummary | None,
    cycle_s: float,
    bounds_h: np.ndarray,
    where: str,
) -> None:
    """The TTS so far starts at 0; in a cycle, the trips present spend between T (p - c) and
    T (p + a) (p present at its start, c completed, a generated in it): the summary's TTS rises
    by that much while the episode runs, and its total lies within the sum of these bounds
    (also at the end, where a plant may replace its running sum by an exact account, SUMO's)."""
    tts = float(summary.tts_h)
    _require(math.isfinite(tts), f"{where}: summary().tts_h = {tts} (the TTS so far must be finite)")
    if previous is None or previous_summary is None:
        _require(abs(tts) <= 1e-9, f"{where}: summary().tts_h = {tts} h after reset(); nothing has been spent yet")
        return
    p = previous.trips_generated_veh - previous.trips_finished_veh
    generated = obs.trips_generated_veh - previous.trips_generated_veh
    completed = obs.trips_finished_veh - previous.trips_finished_veh
    low, high = (p - completed) * cycle_s / 3600.0, (p + generated) * cycle_s / 3600.0
    bounds_h += (low, high)
    slack = 1e-6 * max(1.0, tts)
    if not obs.over:
        rise = tts - float(previous_summary.tts_h)
        _require(
            low - slack <= rise <= high + slack,
            f"{where}: the summary's TTS rose by {rise:.4f} h in the cycle; {p:.3f} trips present at its start, "
            f"{completed:.3f} completed and {generated:.3f} generated in it can spend only {low:.4f} to {high:.4f} h",
        )
    _require(
        bounds_h[0] - slack <= tts <= bounds_h[1] + slack,
        f"{where}: summary().tts_h = {tts:.4f} h; the trips present so far can have spent only "
        f"{bounds_h[0]:.4f} to {bounds_h[1]:.4f} h",
    )


def _check_nan_refused(plant: Plant) -> None:
    bad = np.full(plant.scenario.site.n_feeders, math.nan)
    try:
        plant.step(bad)
    except ValueError:
        return
    raise PlantContractError("step() with a NaN metering rate must raise ValueError (and change nothing)")


def _check_observation(plant: Plant, obs: Observation, previous: Observation | None, k: int) -> None:
    s = plant.scenario
    where = f"cycle {k}"
    _require(
        np.shape(obs.feeder_queue_veh) == (s.site.n_feeders,),
        f"{where}: feeder_queue_veh must have shape ({s.site.n_feeders},)",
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
        summary.clipped_actions == plant.scenario.site.n_feeders,
        f"one cycle of rates above the bound on {plant.scenario.site.n_feeders} meters: clipped_actions = "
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


def _trapezoid_h(values: np.ndarray, cycle_s: float) -> float:
    return float(np.sum(values[1:] + values[:-1]) * 0.5 * cycle_s / 3600.0)


def _check_tts_integral(observations: list[Observation], summary: PlantSummary, cycle_s: float) -> None:
    """The summary's TTS, inside and outside, against the trapezoid integrals of the observed
    accumulation and of the other trips present (:data:`TTS_TOLERANCE`), and each part within
    what the counts allow in every cycle (inside: N between N0 - c and N1 + c; outside: between
    O0 - e and O0 + a, with e = N1 - N0 + c the trips that entered)."""
    inside = np.array([o.accumulation_veh for o in observations], dtype=float)
    present = np.array([o.trips_generated_veh - o.trips_finished_veh for o in observations], dtype=float)
    generated = np.diff([o.trips_generated_veh for o in observations])
    completed = np.diff([o.trips_finished_veh for o in observations])
    outside = present - inside
    entered = np.diff(inside) + completed
    hours = cycle_s / 3600.0
    bounds = {
        "tts_inside_h": (np.sum(inside[:-1] - completed) * hours, np.sum(inside[1:] + completed) * hours),
        "tts_outside_h": (np.sum(outside[:-1] - entered) * hours, np.sum(outside[:-1] + generated) * hours),
    }
    queued = np.array([o.feeder_queue_total_veh for o in observations], dtype=float)
    whole = all(np.allclose(np.round(x), x, rtol=0, atol=1e-9) for x in (inside, present, queued))
    tolerance = TTS_TOLERANCE["whole vehicles" if whole else "fluid"]
    for name, integral, kind in (
        ("tts_h", _trapezoid_h(present, cycle_s), "total"),
        ("tts_inside_h", _trapezoid_h(inside, cycle_s), "parts"),
        ("tts_outside_h", _trapezoid_h(outside, cycle_s), "parts"),
    ):
        value = float(getattr(summary, name))
        _require(math.isfinite(value), f"summary().{name} = {value} at the end of the episode")
        low, high = bounds.get(name, (-math.inf, math.inf))
        slack = 1e-6 * max(1.0, abs(value))
        _require(
            low - slack <= value <= high + slack,
            f"summary().{name} = {value:.3f} h; the observed counts allow only {low:.3f} to {high:.3f} h "
            "(vehicle-hours lost or made)",
        )
        if tolerance[kind] is None:
            continue
        relative, absolute = tolerance[kind]
        _require(
            abs(value - integral) <= relative * abs(integral) + absolute,
            f"summary().{name} = {value:.3f} h, but the observed counts integrate to {integral:.3f} h "
            f"(allowed: within {relative:.1%} + {absolute} h; vehicle-hours lost or made)",
        )


def _same(a: Observation, b: Observation) -> bool:
    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name), equal_nan=True) for f in fields(a))


def _diff(a: Observation, b: Observation) -> str:
    names = [f.name for f in fields(a) if not np.array_equal(getattr(a, f.name), getattr(b, f.name), equal_nan=True)]
    return ", ".join(names)


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise PlantContractError(message)
