"""Issue 16 with issue 15's state-matched model: per-gate control on SUMO when the model matches SUMO's states.

On the skewed scenario (the default with ``feeder_skew=3`` on the north side), seeds 1-10:

- ``mpc-gates-sls``: the per-gate MPC (horizon 20) whose prediction model is the
  "sumo-like-states" candidate of ``calibration_structures.py`` (``cal-sumo-like-states.json``,
  its PI peaks within 10 % of SUMO's, its TTS 16-24 % low);
- ``ppo-balanced-sls``: PPO with the balanced action design (train's default recipe, 2,400
  episodes, seed 1) trained on that model, resumable from ``RUNS/ppo_balanced_sls``;

beside PI, pi-balanced and mpc-gates with the shipped calibration, each paired by seed against PI
and against pi-balanced. Run from the repository root; pass the per-gate benchmark's store
(``BENCH_DIR/per_gate/store``) so its episodes are read, not rerun::

    python -m research.per_gate_state_matched --store BENCH_DIR/per_gate/store --runs BENCH_DIR/per_gate \
        --out docs/research/per_gate_state_matched

It writes ``OUT.json`` and ``OUT.md`` atomically. On the macro plant a run's calibration is the
plant's model too, so ``mpc-gates-sls`` there runs on the state-matched model and is not paired
with PI (which runs on the shipped one); the policy runs on the shipped model.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import ResultStore, atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import fairness_table, paired_difference, paired_table, to_markdown
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE, Recipe
from research import RESULTS_DIR
from research.paired_runs import seed_text

SKEWED = DEFAULT_SCENARIO.replace(feeder_skew=3.0, skewed_side="north")
CALIBRATION = str(RESULTS_DIR / "cal-sumo-like-states.json")
SEEDS = tuple(range(1, 11))
MPC = {"horizon_cycles": 20}


def _runs(policy: str) -> dict[str, tuple[str, str | None, dict[str, Any]]]:
    """{label: (controller, calibration, options)}."""
    return {
        "pi": ("pi", None, {}),
        "pi-balanced": ("pi-balanced", None, {}),
        "mpc-gates": ("mpc-gates", None, MPC),
        "mpc-gates-sls": ("mpc-gates", CALIBRATION, MPC),
        "ppo-balanced-sls": ("ppo", None, {"policy": policy}),
    }


def _records(
    plant: str,
    runs: dict[str, tuple[str, str | None, dict[str, Any]]],
    store: ResultStore,
    scenario: Scenario,
    seeds: tuple[int, ...],
) -> list[EpisodeRecord]:
    """Every run on every seed, each record's controller replaced by its label."""
    jobs = [
        (label, RunSpec(plant, c, s, scenario.to_dict(), cal, o)) for label, (c, cal, o) in runs.items() for s in seeds
    ]
    records = run_specs([spec for _, spec in jobs], workers=2, store=store)
    return [replace(r, controller=label) for (label, _), r in zip(jobs, records)]


def _section(records: list[EpisodeRecord], labels: list[str]) -> dict[str, Any]:
    by: dict[str, dict[int, float]] = {}
    for r in records:
        if r.is_complete:
            by.setdefault(r.controller, {})[r.seed] = r.tts_h
    paired = {k: paired_difference(by[k], by["pi"]).to_dict() for k in labels if k != "pi" and k in by}
    return {
        "tts_h": by,
        "status": {k: [str(r.status) for r in records if r.controller == k] for k in labels},
        "teleports": {k: [r.teleports for r in records if r.controller == k] for k in labels},
        "paired_vs_pi": paired,
        "vs_pi_balanced": {
            k: paired_difference(by[k], by["pi-balanced"]).to_dict()
            for k in ("mpc-gates-sls", "ppo-balanced-sls")
            if k in by
        },
    }


def study(
    store: ResultStore,
    runs_dir: Path,
    *,
    scenario: Scenario = SKEWED,
    seeds: tuple[int, ...] = SEEDS,
    recipe: Recipe = DEFAULT_RECIPE,
) -> tuple[dict[str, Any], str]:
    """Train PPO balanced on the state-matched model (resumed from ``runs_dir``), then run every
    controller on macro and SUMO ``seeds``: the record and its tables (markdown)."""
    trained = train(
        out_dir=runs_dir / "ppo_balanced_sls",
        scenario=scenario,
        action="balanced",
        recipe=recipe,
        calibration=CALIBRATION,
        progress_bar=False,
        tensorboard=False,
    )
    runs = _runs(str(trained.policy_path))
    out: dict[str, Any] = {"calibration": CALIBRATION, "policy": str(trained.policy_path), "versions": versions()}
    out["training_wall_s"] = trained.wall_s_total
    markdown = []
    for plant in ("macro", "micro"):
        labels = [k for k in runs if not (plant == "macro" and k == "mpc-gates-sls")]
        records = _records(plant, {k: runs[k] for k in labels}, store, scenario, seeds)
        out[plant] = _section(records, labels)
        title = f"{plant} plant, skewed scenario, seeds {seed_text(seeds)}"
        markdown.append(to_markdown(paired_table(records, plant, labels), f"Against PI, {title}"))
        markdown.append(to_markdown(fairness_table(records, plant, labels), f"Table IV, {title}"))
    return out, "\n".join(markdown)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="the per-gate benchmark's store (or a new folder)")
    parser.add_argument("--runs", type=Path, required=True, help="folder of the PPO training (resumed)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    args = parser.parse_args(argv)
    out, markdown = study(ResultStore(args.store), args.runs)
    atomic_write_json(args.out.with_suffix(".json"), out)
    atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())


if __name__ == "__main__":
    main()
