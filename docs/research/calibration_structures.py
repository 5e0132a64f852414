"""Issue 15's structure search: candidate region models replayed against the SUMO loading runs.

Every candidate is the shipped plan's calibration (``docs/results/calibration-ensemble/cal.json``)
with some of its parameters changed: the MFD reshaped by a factor at each knot (a function of
N / N_crit of the fitted sample curve, i.e. the file's MFD divided by its completion factor), and
the receiving parameters of :class:`macro.ntm.RegionModel`. The parameter values are the end
points of this session's searches (Nelder-Mead over the replay loss, a random search, hand
settings read off the validation figures); the searches are described in
``docs/research-log.md``. For each candidate the macro plant replays the loading runs of the
fitting seeds (1-5) and the held-out seeds (6-8) under the same controller and trips as SUMO.

Run from the repository root (reuses the calibration's loading-run cache; a missing run is
simulated, 40 runs in all, about 35 minutes on 2 cores)::

    python docs/research/calibration_structures.py --cache CACHE_DIR

Writes ``docs/research/calibration_structures.{json,md}`` atomically.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration.loading import LoadingPlan, pi_loading_jobs, run_loading
from calibration.receiving import replay_loss
from calibration.targets import heldout_fidelity, target_verdicts
from macro.calibration_file import read_calibration
from macro.mfd import PiecewiseLinearMFD
from macro.ntm import RegionModel
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.factory import BUILDERS

HERE = Path(__file__).parent
CALIBRATION = (HERE.parent / "results" / "calibration-ensemble" / "cal.json").resolve()
FIT_SEEDS, HELDOUT_SEEDS = (1, 2, 3, 4, 5), (6, 7, 8)
PLAN = LoadingPlan(
    scales=(0.75, 1.0), seeds=FIT_SEEDS + HELDOUT_SEEDS, fixed_rates_veh_h=(150.0,), heldout_seeds=HELDOUT_SEEDS
)


def _interp(knots: list[float], factors: list[float]) -> Callable[[float], float]:
    return lambda rel: float(np.interp(rel, knots, factors))


def _two_level(uncongested: float, congested: float) -> Callable[[float], float]:
    return lambda rel: uncongested if rel <= 1.0 else congested


#: name -> (what it is, MFD factor of N / N_crit or None for the file's MFD, receiving parameters)
CANDIDATES: dict[str, tuple[str, Callable[[float], float] | None, dict[str, float]]] = {
    "shipped": ("the TTS-only fit, shared receiving (the file itself)", None, {}),
    "capacity-drop": (
        "one factor below N_crit, one above; Nelder-Mead on the TTS loss from 0.95 / 0.85",
        _two_level(0.937, 0.840),
        dict(
            receiving_onset_veh=1780.9,
            jam_accumulation_veh=1980.9,
            inner_entry_capacity_veh_h=7511.6,
            entry_capacity_veh_h=1037.0,
        ),
    ),
    "reshaped-mfd": (
        "factors at 0.5, 1, 1.5, 2 N_crit; Nelder-Mead (450 replays) on the TTS loss",
        _interp([0.5, 1.0, 1.5, 2.0], [0.993, 0.907, 0.837, 0.860]),
        dict(
            receiving_onset_veh=1851.6,
            jam_accumulation_veh=2051.6,
            inner_entry_capacity_veh_h=7514.7,
            entry_capacity_veh_h=1800.0,
        ),
    ),
    "free-inner-entry": (
        "by hand: inner origins insert up to 20,000 veh/h, their own fall 1,500-2,000 veh",
        _two_level(1.05, 1.0),
        dict(
            receiving_onset_veh=1800.0,
            jam_accumulation_veh=2800.0,
            inner_entry_capacity_veh_h=20000.0,
            inner_receiving_onset_veh=1500.0,
            inner_jam_accumulation_veh=2000.0,
        ),
    ),
    "sumo-like-states": (
        "by hand from the PI and NPC overlays: G lifted 3-15 % over 1-1.5 N_crit, inner entry "
        "11,000 veh/h falling 1,300-2,400 veh, feeders falling 2,400-3,200 veh",
        _interp([0.5, 1.0, 1.25, 1.5, 2.0, 2.5], [1.0, 1.03, 1.15, 1.1, 0.93, 1.05]),
        dict(
            receiving_onset_veh=2400.0,
            jam_accumulation_veh=3200.0,
            entry_capacity_veh_h=1800.0,
            inner_entry_capacity_veh_h=11000.0,
            inner_receiving_onset_veh=1300.0,
            inner_jam_accumulation_veh=2400.0,
        ),
    ),
    "peaks-weight-0.1": (
        "from sumo-like-states, Nelder-Mead on TTS + 0.1 x peaks (stopped after 175 iterations)",
        _interp([0.5, 1.0, 1.25, 1.5, 2.0, 2.5], [0.936, 0.903, 1.041, 1.075, 0.998, 1.142]),
        dict(
            receiving_onset_veh=3105.8,
            jam_accumulation_veh=4343.6,
            inner_entry_capacity_veh_h=7591.1,
            entry_capacity_veh_h=1800.0,
            inner_receiving_onset_veh=1629.4,
            inner_jam_accumulation_veh=2607.1,
        ),
    ),
}


def candidate_model(shipped: RegionModel, completion_factor: float, name: str) -> RegionModel:
    """The shipped model with candidate ``name``'s MFD factors and receiving parameters."""
    _, factor, receiving = CANDIDATES[name]
    model = replace(shipped, **receiving)
    if factor is None:
        return model
    mfd = shipped.mfd
    if not isinstance(mfd, PiecewiseLinearMFD):
        raise ValueError("the candidates reshape a piecewise-linear MFD")
    n_crit = mfd.critical_accumulation_veh
    completion = [
        g / completion_factor * factor(n / n_crit)
        for n, g in zip(mfd.accumulation_knots_veh, mfd.completion_knots_veh_h, strict=True)
    ]
    return replace(model, mfd=replace(mfd, completion_knots_veh_h=tuple(completion)))


def evaluate(model: RegionModel, runs: list) -> dict[str, Any]:
    """Replay losses (fitting and held-out seeds), held-out fidelity per run kind, target verdicts."""
    fidelity = heldout_fidelity(model, runs, HELDOUT_SEEDS, BUILDERS)
    return {
        "fidelity": fidelity,
        "fit_loss": replay_loss(model, runs, FIT_SEEDS, BUILDERS),
        "heldout_loss": replay_loss(model, runs, HELDOUT_SEEDS, BUILDERS),
        "targets": target_verdicts(fidelity),
        "targets_met": sum(bool(v["met"]) for v in target_verdicts(fidelity)),
    }


def markdown(rows: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| candidate | replay loss fit / held-out | held-out TTS error fixed / NPC / PI "
        "| PI peak queue SUMO / macro [veh] | PI peak inner backlog SUMO / macro [veh] | targets met |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        kinds = r["fidelity"]
        errors = " / ".join(f"{kinds[k].mean_error:+.1%}" for k in ("fixed 150 veh/h", "npc", "pi"))
        pi = kinds["pi"]
        lines.append(
            f"| {name} | {r['fit_loss']:.4f} / {r['heldout_loss']:.4f} | {errors} "
            f"| {pi.sumo_peak_queue_veh:,.0f} / {pi.macro_peak_queue_veh:,.0f} "
            f"| {pi.sumo_peak_backlog_veh:,.0f} / {pi.macro_peak_backlog_veh:,.0f} "
            f"| {r['targets_met']} of {len(r['targets'])} |"
        )
    lines += ["", *(f"- **{name}**: {CANDIDATES[name][0]}" for name in rows)]
    return "\n".join(lines) + "\n"


def main_runs(scenario: Scenario, data: dict[str, Any], cache: Path) -> list:
    """The plan's loading runs and its PI runs at the file's critical accumulation (from ``cache``)."""
    runs = [*run_loading(scenario, PLAN, builders=BUILDERS, cache_dir=cache)]
    pi_jobs = pi_loading_jobs(scenario, PLAN, data["fit"]["critical_accumulation_veh"])
    return runs + run_loading(scenario, None, jobs=pi_jobs, builders=BUILDERS, cache_dir=cache)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="the calibration's loading-run cache")
    args = parser.parse_args()
    data = read_calibration(CALIBRATION)
    scenario = Scenario.from_dict(data["scenario"])
    shipped = RegionModel.from_dict(data["region_model"])
    factor = float(data["fit"]["receiving"]["completion_factor"])
    runs = main_runs(scenario, data, args.cache)
    rows = {name: evaluate(candidate_model(shipped, factor, name), runs) for name in CANDIDATES}
    stored = {
        name: {
            **{k: v for k, v in r.items() if k != "fidelity"},
            "heldout": {k: asdict(f) for k, f in r["fidelity"].items()},
        }
        for name, r in rows.items()
    }
    atomic_write_json(HERE / "calibration_structures.json", {"versions": versions(), "candidates": stored})
    table = markdown(rows)
    (HERE / "calibration_structures.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
