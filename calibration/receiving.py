"""The region's receiving capacity, fitted by simulating the loading runs on the macro plant.

The fitted MFD says how fast trips leave; the receiving capacity says how fast they can get
in. In SUMO most of what waits outside a congested region is not a feeder queue but trips that
cannot be inserted at their inner origin (the region's own links are full), so the per-cycle
data rarely show a supply-limited feeder. Instead the four receiving parameters of the NTM
(:class:`macro.ntm.RegionModel`: the onset and the jam accumulation of the falling receiving
capacity, the entry capacity of the inner origins and of one unmetered feeder) are chosen so
that the macro plant, driven by the same trips and the same controller as each SUMO loading
run of the fitting seeds, reproduces its TTS inside and outside the region (optionally also the
peaks of its meter queue and inner insertion backlog: ``peak_weight``). Two receiving structures are
candidates (:data:`RECEIVING_STRUCTURES`): "shared" (inner origins and feeders enter under one
receiving fraction) and "inner-separate" (the inner origins' own onset and jam); the calibration
chooses between them by the replay loss on the held-out seeds (:func:`replay_loss`).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.optimize import minimize

from calibration.builders import Builders
from macro.ntm import Hysteresis, RegionModel
from perimeter_dual.core.runner import run_batch_episodes
from perimeter_dual.core.scenario import Scenario

__all__ = [
    "HYSTERESIS_MEMORIES",
    "RECEIVING_BOUNDS",
    "RECEIVING_STRUCTURES",
    "ReceivingFit",
    "Replay",
    "fit_hysteresis_by_simulation",
    "fit_receiving_by_simulation",
    "group_runs",
    "replay_loss",
    "simulate_loading",
    "simulate_loading_tts",
    "with_hysteresis",
]

#: Search box of the fitted parameters: (name, low, high). The span is jam - onset [veh]; at
#: least 200 veh keeps the receiving fraction a slope the MPC's solver can follow. The
#: completion factor multiplies the fitted MFD's G(N) (its critical accumulation stays): the
#: per-cycle samples give the curve's shape, the replay its level along a whole episode.
#: "inner-separate" adds the inner origins' own onset and span.
RECEIVING_BOUNDS: tuple[tuple[str, float, float], ...] = (
    ("receiving_onset_veh", 500.0, 5000.0),
    ("receiving_span_veh", 200.0, 5000.0),
    ("inner_entry_capacity_veh_h", 2000.0, 200000.0),
    ("entry_capacity_veh_h", 200.0, 1800.0),
    ("completion_factor", 0.8, 1.2),
    ("inner_receiving_onset_veh", 100.0, 5000.0),
    ("inner_receiving_span_veh", 200.0, 5000.0),
)
RECEIVING_STRUCTURES = ("shared", "inner-separate")
_N_PARAMETERS = {"shared": 5, "inner-separate": 7}
#: Floors of the loss's log ratios: vehicle-hours outside get 5 % of the run's TTS, peaks 50 veh,
#: so a run that hardly queues does not dominate.
_OUTSIDE_FLOOR, _PEAK_FLOOR_VEH = 0.05, 50.0


@dataclass(frozen=True)
class ReceivingFit:
    """The fitted receiving parameters and how well the macro plant then replays the fitting runs."""

    model: RegionModel
    completion_factor: float
    loss: float
    evaluations: int
    runs: list[dict[str, Any]]  # per fitting run: controller, scale, seed, SUMO and macro TTS

    def to_dict(self) -> dict[str, Any]:
        m = self.model
        return {
            "method": "macro replay of the fitting loading runs (Nelder-Mead on log TTS inside and outside)",
            "structure": m.receiving_structure,
            "completion_factor": self.completion_factor,
            "receiving_onset_veh": m.receiving_onset_veh,
            "jam_accumulation_veh": m.jam_accumulation_veh,
            "inner_entry_capacity_veh_h": m.inner_entry_capacity_veh_h,
            "entry_capacity_veh_h": m.entry_capacity_veh_h,
            "inner_receiving_onset_veh": m.inner_receiving_onset_veh,
            "inner_jam_accumulation_veh": m.inner_jam_accumulation_veh,
            "hysteresis": None if m.hysteresis is None else m.hysteresis.to_dict(),
            "loss": self.loss,
            "evaluations": self.evaluations,
            "runs": self.runs,
        }


def _with_parameters(model: RegionModel, x: Sequence[float]) -> RegionModel:
    """``model`` with the receiving parameters ``x`` (5: shared, 7: inner-separate; see
    :data:`RECEIVING_BOUNDS`); the completion factor scales the MFD."""
    onset, span, inner, feeder, factor = (float(v) for v in x[:5])
    separate = {}
    if len(x) == 7:
        separate = {"inner_receiving_onset_veh": float(x[5]), "inner_jam_accumulation_veh": float(x[5] + x[6])}
    return replace(
        model,
        mfd=model.mfd.completion_scaled(factor),
        receiving_onset_veh=onset,
        jam_accumulation_veh=onset + span,
        inner_entry_capacity_veh_h=inner,
        entry_capacity_veh_h=feeder,
        **separate,
    )


def _parameters_of(model: RegionModel, structure: str) -> np.ndarray:
    """The receiving parameters of ``model`` as ``structure`` holds them (completion factor 1, set
    by the caller; an inner-separate search from a shared model starts with the inner origins at
    the feeders' f)."""
    x = [
        model.receiving_onset_veh,
        model.jam_accumulation_veh - model.receiving_onset_veh,
        model.inner_entry_capacity_veh_h,
        model.entry_capacity_veh_h,
        1.0,
    ]
    if structure == "inner-separate":
        onset = model.inner_receiving_onset_veh or model.receiving_onset_veh
        jam = model.inner_jam_accumulation_veh or model.jam_accumulation_veh
        x += [onset, jam - onset]
    return np.array(x, dtype=float)


@dataclass(frozen=True)
class Replay:
    """A job's episodes on the macro plant, per seed: TTS inside and outside [h], the peak total
    meter queue and the peak inner insertion backlog [veh]."""

    inside_h: np.ndarray
    outside_h: np.ndarray
    peak_queue_veh: np.ndarray
    peak_backlog_veh: np.ndarray


def simulate_loading(model: RegionModel, job: dict[str, Any], seeds: Sequence[int], builders: Builders) -> Replay:
    """The job's controller on the macro plant, one episode per seed (see :class:`Replay`)."""
    scenario = Scenario.from_dict(job["scenario"])
    plant = builders.batch_macro_plant(scenario, model)
    peaks = {"queue": np.zeros(len(seeds)), "backlog": np.zeros(len(seeds))}

    def observe(obs: Any) -> None:
        peaks["queue"] = np.maximum(peaks["queue"], np.asarray(obs.feeder_queue_veh).sum(axis=-1))
        peaks["backlog"] = np.maximum(peaks["backlog"], obs.inner_backlog_veh)

    summaries = run_batch_episodes(plant, builders.loading_controller(job), seeds, observe=observe)
    return Replay(
        np.array([s.tts_inside_h for s in summaries]),
        np.array([s.tts_outside_h for s in summaries]),
        peaks["queue"],
        peaks["backlog"],
    )


def simulate_loading_tts(model: RegionModel, job: dict[str, Any], seeds: Sequence[int], builders: Builders):
    """TTS inside and outside [h] of the job's controller on the macro plant, one episode per seed."""
    replay = simulate_loading(model, job, seeds, builders)
    return replay.inside_h, replay.outside_h


def _peak(record: dict[str, Any], column: str) -> float:
    values = (record.get("series") or {}).get(column) or []
    finite = [v for v in values if v is not None]
    return float(max(finite)) if finite else math.nan


def group_runs(
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]], fit_seeds: Sequence[int]
) -> dict[str, dict[str, Any]]:
    """The NPC, fixed-rate and PI runs of ``fit_seeds`` grouped by job (all but the seed):
    {key: {job, seeds, inside, outside, peak_queue, peak_backlog}} (per seed: TTS inside and
    outside [h], the peak meter queue and inner backlog [veh], NaN where the record has none)."""
    groups: dict[str, dict[str, Any]] = {}
    for job, record in runs:
        if int(job["seed"]) not in set(fit_seeds) or job["controller"] not in ("npc", "fixed", "pi"):
            continue
        if job["controller"] == "pi" and job.get("pi_setpoint_veh") is None:
            continue
        common = {k: v for k, v in job.items() if k != "seed"}
        fields = ("inside", "outside", "peak_queue", "peak_backlog")
        g = groups.setdefault(
            json.dumps(common, sort_keys=True), {"job": common, "seeds": [], **{f: [] for f in fields}}
        )
        if int(job["seed"]) in g["seeds"]:
            continue
        g["seeds"].append(int(job["seed"]))
        g["inside"].append(float(record["tts_inside_h"]))
        g["outside"].append(float(record["tts_outside_h"]))
        g["peak_queue"].append(_peak(record, "feeder_queue_veh"))
        g["peak_backlog"].append(_peak(record, "inner_backlog_veh"))
    if not groups:
        raise ValueError(f"no NPC, fixed-rate or PI loading runs of the seeds {list(fit_seeds)}")
    return groups


def _residuals(
    model: RegionModel, groups: dict[str, dict[str, Any]], builders: Builders, peak_weight: float = 0.0
) -> np.ndarray:
    """Log ratios macro / SUMO per run: TTS inside, outside (floored) and, with ``peak_weight`` > 0,
    the peak queue and backlog (floored; only where the SUMO record holds the series) times
    ``peak_weight``."""
    out = []
    for g in groups.values():
        replay = simulate_loading(model, g["job"], g["seeds"], builders)
        ref_in, ref_out = np.array(g["inside"]), np.array(g["outside"])
        floor = _OUTSIDE_FLOOR * (ref_in + ref_out)
        out += [np.log(replay.inside_h / ref_in), np.log((replay.outside_h + floor) / (ref_out + floor))]
        if peak_weight <= 0:
            continue
        for mine, ref in ((replay.peak_queue_veh, g["peak_queue"]), (replay.peak_backlog_veh, g["peak_backlog"])):
            ref = np.array(ref)
            kept = np.isfinite(ref)
            out.append(peak_weight * np.log((mine[kept] + _PEAK_FLOOR_VEH) / (ref[kept] + _PEAK_FLOOR_VEH)))
    return np.concatenate(out)


def replay_loss(
    model: RegionModel,
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]],
    seeds: Sequence[int],
    builders: Builders,
    peak_weight: float = 0.0,
) -> float:
    """The mean squared log ratio of the macro replay to the SUMO runs of ``seeds`` (the receiving
    fit's objective; on held-out seeds, the score that chooses the structure)."""
    return float(np.mean(np.square(_residuals(model, group_runs(runs, seeds), builders, peak_weight))))


def _replay_report(fitted: RegionModel, groups: dict[str, dict[str, Any]], builders: Builders) -> list[dict[str, Any]]:
    """Each fitting run's SUMO TTS beside the fitted model's replay of it."""
    report = []
    for g in groups.values():
        inside, outside = simulate_loading_tts(fitted, g["job"], g["seeds"], builders)
        for i, seed in enumerate(g["seeds"]):
            sumo = g["inside"][i] + g["outside"][i]
            report.append(
                {
                    "controller": g["job"]["controller"],
                    "rate_veh_h": g["job"].get("rate_veh_h"),
                    "demand_scale": g["job"]["scenario"]["demand_scale"],
                    "seed": seed,
                    "sumo_tts_h": sumo,
                    "macro_tts_h": float(inside[i] + outside[i]),
                    "relative_error": float((inside[i] + outside[i]) / sumo - 1.0),
                }
            )
    return report


#: Where the unloading branch's search starts, relative to the critical accumulation: shallow
#: peaks up to 1.5 N_crit unload 5 % above the loading branch, deep ones from 2.2 N_crit 20 % below.
_HYSTERESIS_START = (0.05, 0.2, 1.5, 0.7)
#: Where a fading memory's search starts [s]: the peak relaxes over half an hour.
_MEMORY_START_S = 1800.0
#: How far below its peak N must fall for the unloading branch's full effect [veh] (not fitted).
HYSTERESIS_WIDTH_VEH = 100.0
#: The unloading branch's memory: "peak" (the episode's running peak) or "fading" (fitted time constant).
HYSTERESIS_MEMORIES = ("peak", "fading")


def with_hysteresis(model: RegionModel, x: Sequence[float]) -> RegionModel | None:
    """``model`` with the unloading branch (shallow gain, deep loss, shallow peak [veh], deep minus
    shallow peak [veh], and optionally the memory's time constant [s]); None where those make no
    valid :class:`Hysteresis`."""
    gain, loss, shallow, span = (float(v) for v in x[:4])
    memory = None if len(x) < 5 else abs(float(x[4])) + 60.0
    try:
        h = Hysteresis(gain, loss, shallow, shallow + abs(span) + 1.0, HYSTERESIS_WIDTH_VEH, memory)
    except ValueError:
        return None
    return replace(model, hysteresis=h)


def fit_hysteresis_by_simulation(
    model: RegionModel,
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]],
    fit_seeds: Sequence[int],
    *,
    builders: Builders,
    max_evaluations: int = 150,
    memory: str = "peak",
) -> ReceivingFit:
    """Give ``model`` the unloading branch (:class:`macro.ntm.Hysteresis`) whose macro replay of
    the fitting runs has the lowest :func:`replay_loss` (Nelder-Mead over its four numbers from
    :data:`_HYSTERESIS_START`, and with ``memory`` "fading" the memory's time constant from
    :data:`_MEMORY_START_S`; the receiving parameters and the MFD stay ``model``'s)."""
    if memory not in HYSTERESIS_MEMORIES:
        raise ValueError(f"the unloading branch's memory must be one of {HYSTERESIS_MEMORIES}; got {memory!r}")
    groups = group_runs(runs, fit_seeds)
    n_crit = model.critical_accumulation_veh
    evaluations = 0

    def loss(x: np.ndarray) -> float:
        nonlocal evaluations
        evaluations += 1
        candidate = with_hysteresis(model, x)
        return 10.0 if candidate is None else float(np.mean(_residuals(candidate, groups, builders) ** 2))

    gain, drop, shallow, span = _HYSTERESIS_START
    start = [gain, drop, shallow * n_crit, span * n_crit] + ([_MEMORY_START_S] if memory == "fading" else [])
    result = minimize(
        loss,
        np.array(start),
        method="Nelder-Mead",
        options={"maxfev": max_evaluations, "xatol": 1.0, "fatol": 1e-5},
    )
    fitted = with_hysteresis(model, result.x)
    if fitted is None or not math.isfinite(result.fun):
        raise RuntimeError("the unloading branch's fit ended outside its bounds (non-finite or invalid)")
    return ReceivingFit(
        model=fitted,
        completion_factor=1.0,
        loss=float(result.fun),
        evaluations=evaluations,
        runs=_replay_report(fitted, groups, builders),
    )


def _coarse_grid(n_parameters: int) -> list[np.ndarray]:
    """The starting grid of a search without a start (the shared structure's 5 parameters)."""
    levels = ((0.3, 0.6), (0.2, 0.6), (0.3, 0.8), (0.4, 0.8), (0.35, 0.55), (0.2, 0.5), (0.2, 0.6))
    return [np.array(z) for z in itertools.product(*levels[:n_parameters])]


def fit_receiving_by_simulation(
    model: RegionModel,
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]],
    fit_seeds: Sequence[int],
    *,
    builders: Builders,
    max_evaluations: int = 300,
    structure: str = "shared",
    start: RegionModel | None = None,
    peak_weight: float = 0.0,
) -> ReceivingFit:
    """Choose the receiving parameters of ``model`` so the macro plant replays the fitting runs.

    ``runs``: (job, record) of SUMO loading runs (NPC, fixed rate and PI at a set-point; others
    are ignored); only those of ``fit_seeds`` enter the fit. The loss is :func:`replay_loss`.
    ``structure``: one of :data:`RECEIVING_STRUCTURES`. ``start``: a model whose receiving
    parameters start the search (Nelder-Mead from there); None: the best of a coarse grid.
    ``peak_weight``: the weight of the peak meter queue and inner backlog in the loss (0: TTS
    only). Measured on the default scenario's SUMO runs: at weight 1 the fit matches the peaks
    and misses the held-out TTS (NPC -41 %, PI +20 %, against -7 % / +8 % at weight 0): today's
    structures cannot match both, so the default is 0.
    """
    if structure not in RECEIVING_STRUCTURES:
        raise ValueError(f"receiving structure must be one of {RECEIVING_STRUCTURES}; got {structure!r}")
    groups = group_runs(runs, fit_seeds)
    k = _N_PARAMETERS[structure]
    low = np.array([b[1] for b in RECEIVING_BOUNDS[:k]])
    high = np.array([b[2] for b in RECEIVING_BOUNDS[:k]])

    def to_x(z: np.ndarray) -> np.ndarray:  # z in [0, 1]^k, log-uniform between the bounds
        return np.exp(np.log(low) + np.clip(z, 0.0, 1.0) * (np.log(high) - np.log(low)))

    evaluations = 0

    def loss(z: np.ndarray) -> float:
        nonlocal evaluations
        evaluations += 1
        r = _residuals(_with_parameters(model, to_x(z)), groups, builders, peak_weight)
        penalty = float(np.sum(np.square(np.clip(z, 0, 1) - z)))  # keep the simplex inside the box
        return float(np.mean(r**2)) + penalty

    if start is None:
        grid = _coarse_grid(k)
        z0 = min(grid, key=loss)
    else:
        x0 = _parameters_of(start, structure)
        x0[4] = start.mfd.capacity_veh_h / model.mfd.capacity_veh_h  # the start's level of the MFD
        x0 = np.clip(x0, low, high)
        z0 = (np.log(x0) - np.log(low)) / (np.log(high) - np.log(low))
    result = minimize(
        loss,
        z0,
        method="Nelder-Mead",
        options={"maxfev": max(1, max_evaluations - evaluations), "xatol": 1e-3, "fatol": 1e-5},
    )
    if not math.isfinite(result.fun):
        raise RuntimeError("the receiving fit diverged (non-finite loss)")
    x = to_x(result.x)
    fitted = _with_parameters(model, x)
    return ReceivingFit(
        model=fitted,
        completion_factor=float(x[4]),
        loss=float(result.fun),
        evaluations=evaluations,
        runs=_replay_report(fitted, groups, builders),
    )
