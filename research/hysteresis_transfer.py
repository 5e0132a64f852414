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

    python docs/research/hysteresis_transfer.py --store STORE --runs RUNS --out docs/research/hysteresis_transfer

It writes ``OUT.json`` and ``OUT.md`` atomically. ``--calibration calibration-hysteresis-fading``
does the same for the recalibration whose remembered peak fades (``calibrate --hysteresis fading``;
``--out docs/research/hysteresis_transfer_fading``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from paired_runs import Runs, labelled_records, paired_section

from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.store import ResultStore, atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.tables import paired_table, to_markdown
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE

RESULTS = Path(__file__).resolve().parents[1] / "results"
MPC = {"horizon_cycles": 20}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="a store with PI's SUMO episodes (or a new folder)")
    parser.add_argument("--runs", type=Path, required=True, help="folder of the PPO training (resumed)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument(
        "--calibration",
        default="calibration-hysteresis",
        choices=("calibration-hysteresis", "calibration-hysteresis-fading"),
        help="the recalibration (a folder of docs/results): the running peak, or a peak that fades",
    )
    args = parser.parse_args()
    calibration = str(RESULTS / args.calibration / "cal.json")
    name = args.calibration.removeprefix("calibration-")
    trained = train(
        out_dir=args.runs / f"pi_residual_ensemble_{name}",
        action="pi-residual",
        recipe=DEFAULT_RECIPE,
        calibration=calibration,
        randomise="calibration",
        progress_bar=False,
        tensorboard=False,
    )
    policy = f"ppo-pi-residual-ensemble-{name}"
    out: dict[str, Any] = {"calibration": calibration, "policy": str(trained.policy_path), "versions": versions()}
    out["training_wall_s"] = trained.wall_s_total
    store, markdown = ResultStore(args.store), []
    # on macro a run's calibration is the plant's model too: the shipped one, then the new point model
    for plant, model in (("macro", None), ("macro", calibration), ("micro", None)):
        runs: Runs = {"pi": ("pi", model, {}), policy: ("ppo", model, {"policy": str(trained.policy_path)})}
        if plant == "micro":
            runs[f"mpc-{name}"] = ("mpc", calibration, MPC)
        records = labelled_records(plant, DEFAULT_SCENARIO.to_dict(), runs, store)
        where = plant if model is None else f"{plant} (the new point model)"
        out[where] = paired_section(records, list(runs))
        title = f"Against PI, {where} plant, uniform scenario, demand 0.8, seeds 1-10"
        markdown.append(to_markdown(paired_table(records, plant, list(runs)), title))
    atomic_write_json(args.out.with_suffix(".json"), out)
    atomic_write_bytes(args.out.with_suffix(".md"), "\n".join(markdown).encode())


if __name__ == "__main__":
    main()
