"""A pi-residual policy kept near PI (``train --residual-reach``): does a narrower reach transfer (issue 15)?

Issue 15's target is a macro-trained policy whose mean TTS on SUMO seeds 1-10 is at most PI's and
whose paired 95 % interval ends at most +1 % of PI's mean (+19 h) above it. Two controllers that
act alike on SUMO still differ by about 24 h per seed, so even a policy that is PI in all but name
has an interval of about +-17 h on ten seeds: the target asks for a policy that is no worse than
PI and moves away from it no more than that. The best policy so far, PI's own split corrected
across the recalibration's ensemble (``pi_residual.py``'s ``uniform-ensemble-homogeneous``, a reach
of 100 veh/h per gate), came out at -8 h [-55, +38]: the mean was there, the spread was not (its
difference from PI varies by about 65 h per seed).

So the same policy is trained with its correction narrowed to ``REACHES`` veh/h per gate (train's
default recipe, 2,400 macro episodes, seed 1, ``--randomise calibration`` across the ensemble of
``docs/results/calibration-ensemble/cal.json``) and judged zero-shot, paired by seed against PI,
on macro and on SUMO seeds 1-10. Reach 100 is the earlier policy, retrained. **Chosen before any
SUMO run: reach 25 (a quarter) is the claim; the others show the trend.** Run from the repository
root::

    python docs/research/residual_reach.py --store STORE --runs RUNS --out docs/research/residual_reach [--seeds ...]

``--seeds`` (default 1-10) judges on other SUMO seeds (for a confirmation on seeds that chose
nothing). It writes ``OUT.json`` and ``OUT.md`` atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from paired_runs import SEEDS, Runs, labelled_records, paired_section

from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.store import ResultStore, atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.tables import paired_table, to_markdown
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE, TrainResult

#: The recalibration with its ensemble of region models (issue 15; the shipped file holds none).
ENSEMBLE = str(Path(__file__).resolve().parents[1] / "results" / "calibration-ensemble" / "cal.json")
#: The reaches trained [veh/h per gate]; CLAIM is the one chosen before any SUMO run.
REACHES = (25.0, 50.0, 100.0)
CLAIM = 25.0


def _train(reach: float, runs: Path) -> TrainResult:
    return train(
        out_dir=runs / f"residual_reach_{reach:g}",
        scenario=DEFAULT_SCENARIO,
        action="pi-residual-homogeneous",
        residual_veh_h=reach,
        recipe=DEFAULT_RECIPE,
        calibration=ENSEMBLE,
        randomise="calibration",
        progress_bar=False,
        tensorboard=False,
    )


def _label(reach: float) -> str:
    return f"ppo-reach-{reach:g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="a result store (episodes read, not rerun)")
    parser.add_argument("--runs", type=Path, required=True, help="folder of the PPO trainings (resumed)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), help="SUMO and macro seeds judged")
    args = parser.parse_args()
    trained = {reach: _train(reach, args.runs) for reach in REACHES}
    seeds = tuple(args.seeds)
    runs: Runs = {"pi": ("pi", None, {})}
    runs |= {_label(r): ("ppo", None, {"policy": str(t.policy_path)}) for r, t in trained.items()}
    labels = list(runs)
    out: dict[str, Any] = {
        "claim": _label(CLAIM),
        "seeds": list(seeds),
        "policies": {_label(r): str(t.policy_path) for r, t in trained.items()},
        "training_wall_s": {_label(r): t.wall_s_total for r, t in trained.items()},
        "versions": versions(),
    }
    store, markdown = ResultStore(args.store), []
    span = f"seeds {min(seeds)}-{max(seeds)}" if seeds == tuple(range(min(seeds), max(seeds) + 1)) else "seeds"
    for plant in ("macro", "micro"):
        records = labelled_records(plant, DEFAULT_SCENARIO.to_dict(), runs, store, seeds)
        out[plant] = paired_section(records, labels)
        title = f"Against PI, {plant} plant, uniform scenario, {span} (claim: {_label(CLAIM)})"
        markdown.append(to_markdown(paired_table(records, plant, labels), title))
    atomic_write_json(args.out.with_suffix(".json"), out)
    atomic_write_bytes(args.out.with_suffix(".md"), "\n".join(markdown).encode())


if __name__ == "__main__":
    main()
