"""Issue 15 with the recalibration that chose an unloading branch: MPC and residual PPO across it, zero-shot on SUMO.

``perimeter-dual calibrate`` (the issue-15 plan, the cache of ``docs/results/calibration-ensemble``)
chooses among the shared, inner-separate and hysteresis structures by held-out replay loss; it chose
the hysteresis (``docs/results/calibration-hysteresis/cal.json``, 8 ensemble members). On the
default (uniform) scenario, SUMO seeds 1-10, each paired by seed against PI (the shipped
calibration's set-point and gains, 1,100.8 veh: the new file's critical accumulation is the same):

- ``mpc-hysteresis``: the aggregate MPC (horizon 20) on the new point model;
- ``ppo-pi-residual-ensemble-hysteresis``: PPO with the pi-residual action (train's default recipe,
  2,400 macro episodes, seed 1) trained across the new file's ensemble (``--randomise calibration``),
  resumable from ``RUNS/pi_residual_ensemble_hysteresis``;

and the policy on the macro plant, with the shipped model and with the new point model, for
reference. Run from the repository root; pass a store with PI's SUMO episodes
(``pi_residual.py``'s) so that they are read, not rerun::

    python -m research.hysteresis_transfer --store STORE --runs RUNS --out docs/research/hysteresis_transfer

It writes ``OUT.json`` and ``OUT.md`` atomically. ``--calibration calibration-hysteresis-fading``
does the same for the recalibration whose remembered peak fades (``calibrate --hysteresis fading``;
``--out docs/research/hysteresis_transfer_fading``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.tables import paired_table, to_markdown
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE, Recipe
from research import DOCS_RESULTS, paired_runs
from research.paired_runs import Runs

MPC = {"horizon_cycles": 20}
CALIBRATIONS = ("calibration-hysteresis", "calibration-hysteresis-fading")


def transfer(
    store: ResultStore,
    runs_dir: Path,
    calibration_name: str = CALIBRATIONS[0],
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    seeds: tuple[int, ...] = paired_runs.SEEDS,
    recipe: Recipe = DEFAULT_RECIPE,
) -> tuple[dict[str, Any], str]:
    """Train the residual policy across the ensemble of ``docs/results/CALIBRATION_NAME/cal.json``
    (resumed from ``runs_dir``), then pair it and the MPC on that model against PI on ``seeds``:
    on macro (the shipped model, then the new point model) and on SUMO. The record and its tables."""
    calibration = str(DOCS_RESULTS / calibration_name / "cal.json")
    name = calibration_name.removeprefix("calibration-")
    trained = train(
        out_dir=runs_dir / f"pi_residual_ensemble_{name}",
        scenario=scenario,
        action="pi-residual",
        recipe=recipe,
        calibration=calibration,
        randomise="calibration",
        progress_bar=False,
        tensorboard=False,
    )
    policy = f"ppo-pi-residual-ensemble-{name}"
    out: dict[str, Any] = {"calibration": calibration, "policy": str(trained.policy_path), "versions": versions()}
    out["training_wall_s"] = trained.wall_s_total
    markdown = []
    # on macro a run's calibration is the plant's model too: the shipped one, then the new point model
    for plant, model in (("macro", None), ("macro", calibration), ("micro", None)):
        labelled: Runs = {"pi": ("pi", model, {}), policy: ("ppo", model, {"policy": str(trained.policy_path)})}
        if plant == "micro":
            labelled[f"mpc-{name}"] = ("mpc", calibration, MPC)
        records = paired_runs.labelled_records(plant, scenario.to_dict(), labelled, store, seeds)
        where = plant if model is None else f"{plant} (the new point model)"
        out[where] = paired_runs.paired_section(records, list(labelled))
        title = (
            f"Against PI, {where} plant, uniform scenario, demand {scenario.demand_scale:g}, "
            f"seeds {paired_runs.seed_text(seeds)}"
        )
        markdown.append(to_markdown(paired_table(records, plant, list(labelled)), title))
    return out, "\n".join(markdown)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="a store with PI's SUMO episodes (or a new folder)")
    parser.add_argument("--runs", type=Path, required=True, help="folder of the PPO training (resumed)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument(
        "--calibration",
        default=CALIBRATIONS[0],
        choices=CALIBRATIONS,
        help="the recalibration (a folder of docs/results): the running peak, or a peak that fades",
    )
    args = parser.parse_args(argv)
    out, markdown = transfer(ResultStore(args.store), args.runs, args.calibration)
    atomic_write_json(args.out.with_suffix(".json"), out)
    atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())


if __name__ == "__main__":
    main()
