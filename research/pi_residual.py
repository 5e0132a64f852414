"""Residual learning on PI (``train --action pi-residual``): does a policy that only corrects PI transfer to SUMO?

PPO's learned rate does not transfer (issues 15 and 16): on SUMO, PI's feedback total is robust to
the macro-micro gap and a policy's learned total is not. A pi-residual policy keeps PI's law in the
loop: PI commands a total, the policy moves it by up to 100 veh/h per gate, and queue balancing
splits it over the gates (a = 0 throughout is ``pi-balanced`` exactly). The policies, train's
default recipe (6D, 2,400 macro episodes, seed 1), resumable under ``RUNS``:

- ``skewed``: on the skewed scenario (``feeder_skew=3``, north), the shipped calibration;
- ``skewed-sls``: the same on issue 15's state-matched model (``cal-sumo-like-states.json``);
- ``uniform-ensemble``: on the default (uniform) scenario, across the ensemble of issue 15's
  recalibration (``docs/results/calibration-ensemble/cal.json``, ``--randomise calibration``),
  issue 15's zero-shot setting;
- ``uniform-ensemble-1.0``: the same at the study's own demand (``--demand-scale 1.0``), where PI
  itself congests;
- ``uniform-sls``: on the default (uniform) scenario, on the state-matched model alone;
- ``uniform-sls-hysteresis``: the same on the state-matched model with an unloading branch
  (``cal-sumo-like-states+hysteresis.json``);
- ``uniform-span``: across the blends of the recalibration and the state-matched model
  (``cal-structure-span.json``, ``calibration_structures.py span``, ``--randomise calibration``);
- ``uniform-ensemble-homogeneous``, ``uniform-sls-homogeneous``, ``uniform-span-homogeneous``: the
  same three uniform settings with ``--action pi-residual-homogeneous``: the correction applied to
  every gate alike, as PI does, so that a = 0 is PI itself. On the uniform scenario queue balancing
  is a change of PI in its own right (the per-gate benchmark, ``docs/results/per-gate/``, found
  pi-balanced worse than PI on SUMO); these ask whether what the policies learned holds without it.

All these calibrations have the same critical accumulation (1,100.8 veh), so each policy's PI is
the shipped PI.

Each is paired by seed against PI and against pi-balanced on macro and on SUMO seeds 1-10; the two
lowest on SUMO (``CONFIRM``) also on SUMO seeds 1-20. Run from the repository root; pass a store
that holds the per-gate benchmark's and the training ladder's episodes so that PI's and
pi-balanced's are read, not rerun::

    python -m research.pi_residual --store STORE --runs RUNS --out docs/research/pi_residual [--train NAME]

``--train NAME`` only trains that policy (to run the trainings side by side). It writes
``OUT.json`` and ``OUT.md`` atomically.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.tables import fairness_table, paired_table, to_markdown
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE, Recipe, TrainResult
from research import DOCS_RESULTS, RESULTS_DIR, paired_runs
from research.paired_runs import Runs

SKEWED = DEFAULT_SCENARIO.replace(feeder_skew=3.0, skewed_side="north")
STATE_MATCHED = str(RESULTS_DIR / "cal-sumo-like-states.json")
#: The same with an unloading branch (``calibration_structures.py``: 5 of the 8 held-out targets met).
STATE_MATCHED_HYSTERESIS = str(RESULTS_DIR / "cal-sumo-like-states+hysteresis.json")
#: Blends between the recalibration (TTS) and the state-matched model (states) as an ensemble.
STRUCTURE_SPAN = str(RESULTS_DIR / "cal-structure-span.json")
#: The recalibration with its ensemble of region models (issue 15; the shipped file holds none).
ENSEMBLE = str(DOCS_RESULTS / "calibration-ensemble" / "cal.json")
STUDY_DEMAND = DEFAULT_SCENARIO.replace(demand_scale=1.0)
#: An evaluation: (scenario, its baselines, the policies judged on it).
Evaluation = tuple[Scenario, tuple[str, ...], tuple[str, ...]]
#: The scenarios of the evaluation: name: (scenario, its baselines, the policies judged on it).
EVALUATIONS: dict[str, Evaluation] = {
    "skewed": (SKEWED, ("pi", "pi-balanced"), ("skewed", "skewed-sls")),
    "uniform": (
        DEFAULT_SCENARIO,
        ("pi", "pi-balanced"),
        (
            "uniform-ensemble",
            "uniform-sls",
            "uniform-sls-hysteresis",
            "uniform-span",
            "uniform-ensemble-homogeneous",
            "uniform-sls-homogeneous",
            "uniform-span-homogeneous",
        ),
    ),
    "uniform-1.0": (STUDY_DEMAND, ("pi",), ("uniform-ensemble-1.0",)),
}
#: name: (scenario, calibration, randomise); a name ending in "-homogeneous" trains
#: ``--action pi-residual-homogeneous`` (a = 0 is PI), the others ``pi-residual`` (a = 0 is pi-balanced).
POLICIES: dict[str, tuple[Scenario, str | None, str]] = {
    "skewed": (SKEWED, None, "none"),
    "skewed-sls": (SKEWED, STATE_MATCHED, "none"),
    "uniform-ensemble": (DEFAULT_SCENARIO, ENSEMBLE, "calibration"),
    "uniform-ensemble-1.0": (STUDY_DEMAND, ENSEMBLE, "calibration"),
    "uniform-sls": (DEFAULT_SCENARIO, STATE_MATCHED, "none"),
    "uniform-sls-hysteresis": (DEFAULT_SCENARIO, STATE_MATCHED_HYSTERESIS, "none"),
    "uniform-span": (DEFAULT_SCENARIO, STRUCTURE_SPAN, "calibration"),
    "uniform-ensemble-homogeneous": (DEFAULT_SCENARIO, ENSEMBLE, "calibration"),
    "uniform-sls-homogeneous": (DEFAULT_SCENARIO, STATE_MATCHED, "none"),
    "uniform-span-homogeneous": (DEFAULT_SCENARIO, STRUCTURE_SPAN, "calibration"),
}


def train_policy(
    name: str, runs: Path, policy: tuple[Scenario, str | None, str], recipe: Recipe = DEFAULT_RECIPE
) -> TrainResult:
    """Train (or resume) policy ``name`` in ``runs/pi_residual_NAME``; ``policy``: its (scenario,
    calibration, randomise), as :data:`POLICIES` holds them."""
    scenario, calibration, randomise = policy
    return train(
        out_dir=runs / f"pi_residual_{name}",
        scenario=scenario,
        action="pi-residual-homogeneous" if name.endswith("-homogeneous") else "pi-residual",
        recipe=recipe,
        calibration=calibration,
        randomise=randomise,
        progress_bar=False,
        tensorboard=False,
    )


def _evaluate(
    scenario_name: str,
    evaluation: Evaluation,
    policies: dict[str, str],
    store: ResultStore,
    seeds: tuple[int, ...],
    out: dict,
    markdown: list,
) -> None:
    scenario, baselines, names = evaluation
    runs: dict[str, tuple[str, dict[str, Any]]] = {b: (b, {}) for b in baselines}
    runs |= {f"ppo-pi-residual-{n}": ("ppo", {"policy": policies[n]}) for n in names}
    labels = list(runs)
    labelled: Runs = {label: (c, None, o) for label, (c, o) in runs.items()}  # the shipped calibration
    for plant in ("macro", "micro"):
        records = paired_runs.labelled_records(plant, scenario.to_dict(), labelled, store, seeds)
        out[f"{plant}_{scenario_name}"] = paired_runs.paired_section(records, labels, ("pi", "pi-balanced"))
        title = f"{plant} plant, {scenario_name} scenario, seeds {paired_runs.seed_text(seeds)}"
        markdown.append(to_markdown(paired_table(records, plant, labels), f"Against PI, {title}"))
        markdown.append(to_markdown(fairness_table(records, plant, labels), f"Table IV, {title}"))


#: The policies whose SUMO means came out lowest on seeds 1-10, run again on seeds 1-20 (PI too):
#: ten seeds give an interval of about +-45 h, as wide as the differences between the policies.
CONFIRM = ("uniform-span", "uniform-ensemble-homogeneous")
CONFIRM_SEEDS = tuple(range(1, 21))


def _confirm(
    scenario: Scenario,
    names: tuple[str, ...],
    policies: dict[str, str],
    store: ResultStore,
    seeds: tuple[int, ...],
    out: dict,
    markdown: list,
) -> None:
    runs: Runs = {"pi": ("pi", None, {})}
    runs |= {f"ppo-pi-residual-{n}": ("ppo", None, {"policy": policies[n]}) for n in names}
    records = paired_runs.labelled_records("micro", scenario.to_dict(), runs, store, seeds)
    out[f"micro_uniform_seeds_{seeds[0]}_{seeds[-1]}"] = paired_runs.paired_section(records, list(runs))
    title = f"Against PI, micro plant, uniform scenario, seeds {paired_runs.seed_text(seeds)}"
    markdown.append(to_markdown(paired_table(records, "micro", list(runs)), title))


def study(
    store: ResultStore,
    runs_dir: Path,
    *,
    policies: dict[str, tuple[Scenario, str | None, str]] = POLICIES,
    evaluations: dict[str, Evaluation] = EVALUATIONS,
    confirm: tuple[str, ...] = CONFIRM,
    seeds: tuple[int, ...] = paired_runs.SEEDS,
    confirm_seeds: tuple[int, ...] = CONFIRM_SEEDS,
    recipe: Recipe = DEFAULT_RECIPE,
) -> tuple[dict[str, Any], str]:
    """Train every policy (resumed from ``runs_dir``), judge them on each evaluation's scenario on
    macro and SUMO ``seeds``, and the ``confirm`` ones against PI on SUMO ``confirm_seeds`` on the
    scenario of ``evaluations["uniform"]``: the record and its tables (markdown)."""
    trained = {name: train_policy(name, runs_dir, policy, recipe) for name, policy in policies.items()}
    out: dict[str, Any] = {
        "policies": {n: str(t.policy_path) for n, t in trained.items()},
        "training_wall_s": {n: t.wall_s_total for n, t in trained.items()},
        "versions": versions(),
    }
    markdown: list[str] = []
    for name, evaluation in evaluations.items():
        _evaluate(name, evaluation, out["policies"], store, seeds, out, markdown)
    _confirm(evaluations["uniform"][0], confirm, out["policies"], store, confirm_seeds, out, markdown)
    return out, "\n".join(markdown)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="a result store (episodes read, not rerun)")
    parser.add_argument("--runs", type=Path, required=True, help="folder of the PPO trainings (resumed)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument("--train", choices=tuple(POLICIES), help="only train this policy")
    args = parser.parse_args(argv)
    if args.train:
        train_policy(args.train, args.runs, POLICIES[args.train])
        return
    out, markdown = study(ResultStore(args.store), args.runs)
    atomic_write_json(args.out.with_suffix(".json"), out)
    atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())


if __name__ == "__main__":
    main()
