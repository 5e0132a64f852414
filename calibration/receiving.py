"""The region's receiving capacity, fitted by simulating the loading runs on the macro plant.

The fitted MFD says how fast trips leave; the receiving capacity says how fast they can get
in. In SUMO most of what waits outside a congested region is not a feeder queue but trips that
cannot be inserted at their inner origin (the region's own links are full), so the per-cycle
data rarely show a supply-limited feeder. Instead the four receiving parameters of the NTM
(:class:`macro.ntm.RegionModel`: the onset and the jam accumulation of the falling receiving
capacity, the entry capacity of the inner origins and of one unmetered feeder) are chosen so
that the macro plant, driven by the same trips and the same controller as each SUMO loading
run of the fitting seeds, reproduces its TTS inside and outside the region. Held-out seeds stay
out of the fit; :mod:`calibration.validate` scores them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.optimize import minimize

from calibration.builders import Builders
from macro.ntm import RegionModel
from perimeter_dual.core.runner import run_batch_episodes
from perimeter_dual.core.scenario import Scenario

__all__ = [
    "RECEIVING_BOUNDS",
    "ReceivingFit",
    "fit_receiving_by_simulation",
    "group_runs",
    "simulate_loading_tts",
]

#: Search box of the fitted parameters: (name, low, high). The span is jam - onset [veh]; at
#: least 200 veh keeps the receiving fraction a slope the MPC's solver can follow. The
#: completion factor multiplies the fitted MFD's G(N) (its critical accumulation stays): the
#: per-cycle samples give the curve's shape, the replay its level along a whole episode.
RECEIVING_BOUNDS: tuple[tuple[str, float, float], ...] = (
    ("receiving_onset_veh", 500.0, 5000.0),
    ("receiving_span_veh", 200.0, 5000.0),
    ("inner_entry_capacity_veh_h", 2000.0, 200000.0),
    ("entry_capacity_veh_h", 200.0, 1800.0),
    ("completion_factor", 0.8, 1.2),
)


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
            "completion_factor": self.completion_factor,
            "receiving_onset_veh": m.receiving_onset_veh,
            "jam_accumulation_veh": m.jam_accumulation_veh,
            "inner_entry_capacity_veh_h": m.inner_entry_capacity_veh_h,
            "entry_capacity_veh_h": m.entry_capacity_veh_h,
            "loss": self.loss,
            "evaluations": self.evaluations,
            "runs": self.runs,
        }


def _with_parameters(model: RegionModel, x: Sequence[float]) -> RegionModel:
    onset, span, inner, feeder, factor = (float(v) for v in x)
    return replace(
        model,
        mfd=model.mfd.completion_scaled(factor),
        receiving_onset_veh=onset,
        jam_accumulation_veh=onset + span,
        inner_entry_capacity_veh_h=inner,
        entry_capacity_veh_h=feeder,
    )


def simulate_loading_tts(model: RegionModel, job: dict[str, Any], seeds: Sequence[int], builders: Builders):
    """TTS inside and outside [h] of the job's controller on the macro plant, one episode per seed."""
    scenario = Scenario.from_dict(job["scenario"])
    plant = builders.batch_macro_plant(scenario, model)
    summaries = run_batch_episodes(plant, builders.loading_controller(job), seeds)
    return np.array([s.tts_inside_h for s in summaries]), np.array([s.tts_outside_h for s in summaries])


def group_runs(
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]], fit_seeds: Sequence[int]
) -> dict[str, dict[str, Any]]:
    """The NPC, fixed-rate and PI runs of ``fit_seeds`` grouped by job (all but the seed):
    {key: {job, seeds, inside, outside}} (TTS inside and outside [h] of each seed's run)."""
    groups: dict[str, dict[str, Any]] = {}
    for job, record in runs:
        if int(job["seed"]) not in set(fit_seeds) or job["controller"] not in ("npc", "fixed", "pi"):
            continue
        if job["controller"] == "pi" and job.get("pi_setpoint_veh") is None:
            continue
        common = {k: v for k, v in job.items() if k != "seed"}
        g = groups.setdefault(
            json.dumps(common, sort_keys=True), {"job": common, "seeds": [], "inside": [], "outside": []}
        )
        if int(job["seed"]) in g["seeds"]:
            continue
        g["seeds"].append(int(job["seed"]))
        g["inside"].append(float(record["tts_inside_h"]))
        g["outside"].append(float(record["tts_outside_h"]))
    if not groups:
        raise ValueError(f"no NPC, fixed-rate or PI loading runs of the fitting seeds {list(fit_seeds)}")
    return groups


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


def fit_receiving_by_simulation(
    model: RegionModel,
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]],
    fit_seeds: Sequence[int],
    *,
    builders: Builders,
    max_evaluations: int = 300,
) -> ReceivingFit:
    """Choose the receiving parameters of ``model`` so the macro plant replays the fitting runs.

    ``runs``: (job, record) of SUMO loading runs (NPC, fixed rate and PI at a set-point; others
    are ignored); only those of ``fit_seeds`` enter the fit. The loss is the mean squared log ratio of macro
    to SUMO TTS, inside and outside the region separately (vehicle-hours outside get a floor
    of 5% of the run's TTS, so a run that hardly queues does not dominate).
    """
    groups = group_runs(runs, fit_seeds)
    low = np.array([b[1] for b in RECEIVING_BOUNDS])
    high = np.array([b[2] for b in RECEIVING_BOUNDS])

    def to_x(z: np.ndarray) -> np.ndarray:  # z in [0, 1]^5, log-uniform between the bounds
        return np.exp(np.log(low) + np.clip(z, 0.0, 1.0) * (np.log(high) - np.log(low)))

    def residuals(x: np.ndarray) -> np.ndarray:
        m = _with_parameters(model, x)
        out = []
        for g in groups.values():
            inside, outside = simulate_loading_tts(m, g["job"], g["seeds"], builders)
            ref_in, ref_out = np.array(g["inside"]), np.array(g["outside"])
            floor = 0.05 * (ref_in + ref_out)
            out.append(np.log(inside / ref_in))
            out.append(np.log((outside + floor) / (ref_out + floor)))
        return np.concatenate(out)

    evaluations = 0

    def loss(z: np.ndarray) -> float:
        nonlocal evaluations
        evaluations += 1
        r = residuals(to_x(z))
        penalty = float(np.sum(np.square(np.clip(z, 0, 1) - z)))  # keep the simplex inside the box
        return float(np.mean(r**2)) + penalty

    # a coarse start: the best of a small grid, then Nelder-Mead
    grid = [
        np.array([a, b, c, d, e])
        for a in (0.3, 0.6)
        for b in (0.2, 0.6)
        for c in (0.3, 0.8)
        for d in (0.4, 0.8)
        for e in (0.35, 0.55)
    ]
    start = min(grid, key=loss)
    result = minimize(
        loss,
        start,
        method="Nelder-Mead",
        options={"maxfev": max(1, max_evaluations - len(grid)), "xatol": 1e-3, "fatol": 1e-5},
    )
    x = to_x(result.x)
    fitted = _with_parameters(model, x)
    report = _replay_report(fitted, groups, builders)
    if not math.isfinite(result.fun):
        raise RuntimeError("the receiving fit diverged (non-finite loss)")
    return ReceivingFit(
        model=fitted, completion_factor=float(x[4]), loss=float(result.fun), evaluations=evaluations, runs=report
    )
