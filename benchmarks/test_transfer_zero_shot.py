"""Policies that transfer: macro-trained PPO judged zero-shot on ten SUMO seeds, paired against PI.

1. Train PPO (6D, train's default recipe) on the calibrated macro plant (the shipped
   calibration): on its point model, and across its ensemble and demands (``randomise="both"``:
   each episode draws an ensemble member, a demand factor 0.8..1.2 and a peakedness 1..3).
2. On macro seeds 1-10: both policies against PI (the ensemble-trained one must still beat PI
   there), and the wall time of the ensemble training (under 5 minutes on this machine).
3. On micro (SUMO) seeds 1-10, no training on SUMO: PI, both policies and the MPC with the
   calibrated model (horizon 20), each paired against PI by seed with its 95 % interval.

Asserted (what the package claims): every SUMO episode at the default demand completed, and
every controller is paired with PI on all ten seeds. Judged and written as targets and verdicts
in ``transfer_zero_shot.json`` (the targets of issue 15, not yet met when this was written): on
macro, the ensemble-trained policy beats PI and trains in under 300 s; on micro seeds 1-10 its
mean TTS is at most PI's with the upper end of the paired 95 % interval at most +1 % of PI's
mean, and the MPC is no worse than PI (mean difference <= 0). Also written:
TTS per seed of every controller, the paired table (``transfer_zero_shot/paired_pi.md``) and
the trajectory-fidelity table of the macro model under each controller on the same seeds.

``--calibration FILE`` judges another calibration than the shipped one (its ensemble is trained
across). ``--profile quick`` (default): micro seeds 1-10 at the default demand (about 30 min on
2 cores).
``--profile full``: also at the study's own demand (``demand_scale`` 1.0), where PI congests.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macro.calibration_file import resolve
from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import (
    group_tts,
    paired_difference,
    paired_table,
    to_markdown,
    trajectory_table,
)
from perimeter_dual.rl import read_metadata, train
from perimeter_dual.rl.training import DEFAULT_RECIPE

SEEDS = tuple(range(1, 11))
DEMANDS = {"quick": (None,), "full": (None, 1.0)}
MPC_OPTIONS = {"horizon_cycles": 20}
CONTROLLERS = ["pi", "mpc", "ppo_point", "ppo_ensemble"]
#: The ensemble training's wall-time target on this 2-core machine [s].
TRAINING_TARGET_S = 300.0


@pytest.fixture(scope="module")
def run_dir(results_dir: Path) -> Path:
    out = results_dir / "transfer_zero_shot"
    out.mkdir(parents=True, exist_ok=True)
    return out


def _policies(run_dir: Path, calibration: str) -> tuple[dict[str, str], dict[str, float]]:
    """{name: policy path} of the point-model and the ensemble-trained policy, and their training
    wall times [s] (resumed from their folders when the benchmark is rerun)."""
    paths, walls = {}, {}
    sha = resolve(calibration, DEFAULT_SCENARIO).sha256[:10]  # a folder per calibration: no resume across them
    for name, randomise in (("ppo_point", "none"), ("ppo_ensemble", "both")):
        start = time.perf_counter()
        result = train(
            out_dir=run_dir / f"{name}-{sha}",
            randomise=randomise,
            recipe=DEFAULT_RECIPE,
            calibration=calibration,
            progress_bar=False,
            tensorboard=False,
        )
        paths[name], walls[name] = str(result.policy_path), result.wall_s_total
        walls[f"{name}_this_call_s"] = time.perf_counter() - start
    return paths, walls


def _records(
    plant: str, scenario: Scenario, policies: dict[str, str], store: ResultStore, calibration: str
) -> list[EpisodeRecord]:
    runs = [("pi", {}), ("mpc", MPC_OPTIONS), *[("ppo", {"policy": p}) for p in policies.values()]]
    specs = [RunSpec(plant, c, s, scenario.to_dict(), calibration, o) for c, o in runs for s in SEEDS]
    records = run_specs(specs, workers=2, store=store)
    labels = {p: name for name, p in policies.items()}
    # the two PPO policies are told apart by their file, not their state design
    return [
        r if r.controller != "ppo" else replace(r, controller=labels[r.controller_options["policy"]]) for r in records
    ]


def _verdicts(by: dict[tuple[str, str], dict[int, float]], plant: str) -> dict[str, Any]:
    pi = by[(plant, "pi")]
    out: dict[str, Any] = {}
    for name in ("ppo_point", "ppo_ensemble", "mpc"):
        d = paired_difference(by.get((plant, name), {}), pi)
        if d is None:
            continue
        out[name] = d.to_dict()
    ensemble = out.get("ppo_ensemble")
    if ensemble is not None:
        ensemble["target"] = "mean <= PI's and upper 95 % bound <= +1 % of PI's mean"
        ensemble["target_met"] = bool(
            ensemble["mean_h"] <= 0 and ensemble["ci95_h"][1] <= 0.01 * np.mean(list(pi.values()))
        )
    if "mpc" in out:
        out["mpc"]["target"] = "no worse than PI (mean difference <= 0)"
        out["mpc"]["target_met"] = bool(out["mpc"]["mean_h"] <= 0)
    return out


def _demand_result(
    micro: list[EpisodeRecord], macro: list[EpisodeRecord], label: str, run_dir: Path, name: str
) -> dict[str, Any]:
    """The SUMO episodes of one demand: TTS, status, teleports and unfinished trips per seed, the
    paired table against PI, the trajectory fidelity of the macro model, and the verdicts."""
    paired = paired_table(micro, "micro", CONTROLLERS)
    trajectory = trajectory_table([*micro, *macro], CONTROLLERS)
    (run_dir / f"{name}.md").write_text(
        to_markdown(paired, f"Zero-shot on SUMO seeds 1-10, {label}: paired against PI (negative = lower TTS)")
        + "\n"
        + to_markdown(trajectory, f"Trajectory fidelity of the macro model under each controller, {label}")
    )
    by_micro = group_tts(micro)
    return {
        "tts_h": {c: v for (_, c), v in by_micro.items()},
        **{field: _per_seed(micro, field) for field in ("status", "teleports", "incomplete_trips")},
        "paired_vs_pi": {"header": paired[0], "rows": paired[1]},
        "trajectory": {"header": trajectory[0], "rows": trajectory[1]},
        "verdicts": _verdicts(by_micro, "micro"),
    }


def _per_seed(records: list[EpisodeRecord], field: str) -> dict[str, list[Any]]:
    """{controller: [value per seed]} ("incomplete_trips": generated - completed)."""

    def value(r: EpisodeRecord) -> Any:
        if field == "incomplete_trips":
            return r.trips_generated - r.trips_completed
        return str(r.status) if field == "status" else getattr(r, field)

    return {c: [value(r) for r in records if r.controller == c] for c in CONTROLLERS}


def test_zero_shot_transfer_to_sumo_against_pi(
    profile: str, calibration: str, run_dir: Path, write_result: Any
) -> None:
    store = ResultStore(run_dir / "store")
    policies, walls = _policies(run_dir, calibration)
    record: dict[str, Any] = {"seeds": list(SEEDS), "calibration": calibration, "training_wall_s": walls}
    record["policies"] = {
        k: {"path": p, "trained_across": read_metadata(p).training["randomise"]} for k, p in policies.items()
    }
    macro = _records("macro", DEFAULT_SCENARIO, policies, store, calibration)
    by_macro = group_tts(macro)
    record["macro"] = {"tts_h": {c: v for (_, c), v in by_macro.items()}, "verdicts": _verdicts(by_macro, "macro")}
    record["demands"] = {}
    for demand in DEMANDS[profile]:
        scenario = DEFAULT_SCENARIO if demand is None else DEFAULT_SCENARIO.replace(demand_scale=demand)
        label = f"demand_scale {scenario.demand_scale:g}"
        micro = _records("micro", scenario, policies, store, calibration)
        macro_here = macro if demand is None else _records("macro", scenario, policies, store, calibration)
        name = f"paired_pi_{scenario.demand_scale:g}"
        record["demands"][label] = _demand_result(micro, macro_here, label, run_dir, name)
    ensemble_macro = record["macro"]["verdicts"]["ppo_ensemble"]
    record["macro"]["targets"] = {
        "ensemble policy beats PI on macro seeds 1-10 (mean difference < 0)": bool(ensemble_macro["mean_h"] < 0),
        f"ensemble training under {TRAINING_TARGET_S:.0f} s": bool(walls["ppo_ensemble"] < TRAINING_TARGET_S),
    }
    write_result("transfer_zero_shot", record)

    default = record["demands"][f"demand_scale {DEFAULT_SCENARIO.demand_scale:g}"]
    assert all(s == "completed" for statuses in default["status"].values() for s in statuses), default["status"]
    for name in CONTROLLERS[1:]:  # every controller paired with PI on all ten seeds
        assert len(default["verdicts"][name]["seeds"]) == len(SEEDS), (name, default["verdicts"][name])
