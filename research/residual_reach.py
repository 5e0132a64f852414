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

    python -m research.residual_reach --store STORE --runs RUNS --out docs/research/residual_reach [--seeds ...]

``--seeds`` (default 1-10) judges on other SUMO seeds (for a confirmation on seeds that chose
nothing). It writes ``OUT.json`` and ``OUT.md`` atomically.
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
from perimeter_dual.rl.training import DEFAULT_RECIPE, Recipe, TrainResult
from research import DOCS_RESULTS, paired_runs
from research.paired_runs import Runs

#: The recalibration with its ensemble of region models (issue 15; the shipped file holds none).
ENSEMBLE = str(DOCS_RESULTS / "calibration-ensemble" / "cal.json")
#: The reaches trained [veh/h per gate]; CLAIM is the one chosen before any SUMO run.
REACHES = (25.0, 50.0, 100.0)
CLAIM = 25.0


def _train(reach: float, runs: Path, scenario: Scenario, recipe: Recipe) -> TrainResult:
    return train(
        out_dir=runs / f"residual_reach_{reach:g}",
        scenario=scenario,
        action="pi-residual-homogeneous",
        residual_veh_h=reach,
        recipe=recipe,
        calibration=ENSEMBLE,
        randomise="calibration",
        progress_bar=False,
        tensorboard=False,
    )


def _label(reach: float) -> str:
    return f"ppo-reach-{reach:g}"


def reach_study(
    store: ResultStore,
    runs_dir: Path,
    seeds: tuple[int, ...] = paired_runs.SEEDS,
    *,
    reaches: tuple[float, ...] = REACHES,
    scenario: Scenario = DEFAULT_SCENARIO,
    recipe: Recipe = DEFAULT_RECIPE,
) -> tuple[dict[str, Any], str]:
    """Train a policy at each of ``reaches`` (resumed from ``runs_dir``), then pair each against PI
    on macro and SUMO ``seeds``: the record and its tables (markdown)."""
    trained = {reach: _train(reach, runs_dir, scenario, recipe) for reach in reaches}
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
    markdown = []
    span = f"seeds {min(seeds)}-{max(seeds)}" if seeds == tuple(range(min(seeds), max(seeds) + 1)) else "seeds"
    for plant in ("macro", "micro"):
        records = paired_runs.labelled_records(plant, scenario.to_dict(), runs, store, seeds)
        out[plant] = paired_runs.paired_section(records, labels)
        title = f"Against PI, {plant} plant, uniform scenario, {span} (claim: {_label(CLAIM)})"
        markdown.append(to_markdown(paired_table(records, plant, labels), title))
    return out, "\n".join(markdown)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="a result store (episodes read, not rerun)")
    parser.add_argument("--runs", type=Path, required=True, help="folder of the PPO trainings (resumed)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=list(paired_runs.SEEDS), help="SUMO and macro seeds judged"
    )
    args = parser.parse_args(argv)
    out, markdown = reach_study(ResultStore(args.store), args.runs, tuple(args.seeds))
    atomic_write_json(args.out.with_suffix(".json"), out)
    atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())


if __name__ == "__main__":
    main()
