"""PPO from scratch on SUMO (micro) toward the study's 1,200 episodes, in pieces (issue 17).

The same run as ``perimeter-dual train --plant micro --episodes 1200 --envs 2 --eval-seeds 11 12 13
--out RUNS --stop-after N`` (train's default recipe with the study's budget; its schedules run over
all 1,200 episodes): each call goes on from the run's checkpoint to N episodes in total, then the
partial policy runs on micro seeds 1-10, paired by seed against PI. The learning curve is the
run's own evaluations on seeds 11-13 (outside the judged seeds)::

    python -m research.micro_scratch --store STORE --stop-after N --out docs/research/micro_scratch_restarted

The run's folder (``--runs``) is by default :data:`RUN_DIR`, ``runs/micro-scratch`` in the
checkout, which git ignores: its checkpoint (``checkpoint.zip`` and ``checkpoint.json``, with the
envs' running episodes), ``evaluations.json`` and tensorboard files stay on the machine that trains
(until issue 32 they were committed under ``docs/research/runs/micro-scratch``). From its checkpoint
at 208 episodes on, the checkpoint keeps the episodes running in its worker processes, so a piece
may stop anywhere: the run is the one that never stopped. (Its earlier resumes, at 130, 156 and 208,
started new episodes: the run differs from the lost one from 156 on.)

To regenerate the checkpoint where it is lost, run the same command on an empty ``--runs`` folder
(``--stop-after 418`` for the last committed piece): the code of today resumes exactly, so that run
is the one that never stopped. It is expected to equal the committed one up to that one's first
inexact resume (130 episodes; the restarted run equalled the lost one at 52 and 104) and is another
sample of the same recipe after it.

Each piece of 96 episodes takes about 50 minutes on this 2-core machine. It writes
``OUT_<episodes>.json`` and ``.md`` atomically (one pair per piece, named by the episodes the judged
policy had).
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
from research import ROOT, paired_runs

BUDGET_EPISODES = 1200
SELECTION_SEEDS = (11, 12, 13)
#: The run's folder: checkpoint, evaluations, partial policy (ignored by git; see the module docstring).
RUN_DIR = ROOT / "runs" / "micro-scratch"
#: The run's recipe: train's default with the study's budget.
RECIPE = DEFAULT_RECIPE.replace(episodes=BUDGET_EPISODES)


def _train(
    runs: Path, stop_after: int | None, scenario: Scenario, recipe: Recipe, selection_seeds: tuple[int, ...]
) -> TrainResult:
    return train(
        out_dir=runs,
        plant="micro",
        scenario=scenario,
        recipe=recipe,
        n_envs=2,
        eval_seeds=selection_seeds,
        stop_after_episodes=stop_after,
        progress_bar=False,
    )


def _curve(result: TrainResult) -> list[dict[str, Any]]:
    """Each evaluation on the selection seeds: episodes trained by then and the mean TTS [h]."""
    return [{"episodes": e["episodes"], "mean_tts_h": e["mean_tts_h"]} for e in result.evaluations]


def piece(
    runs: Path,
    store: ResultStore,
    stop_after: int | None,
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    recipe: Recipe = RECIPE,
    selection_seeds: tuple[int, ...] = SELECTION_SEEDS,
    seeds: tuple[int, ...] = paired_runs.SEEDS,
) -> tuple[dict[str, Any], str]:
    """Train the run in ``runs`` on to ``stop_after`` episodes (None: to its budget), then judge its
    policy against PI on micro ``seeds``: the piece's record and its table (markdown)."""
    result = _train(runs, stop_after, scenario, recipe, selection_seeds)
    label = f"ppo-micro-scratch-{result.episodes}"
    labelled = {"pi": ("pi", None, {}), label: ("ppo", None, {"policy": str(result.policy_path)})}
    records = paired_runs.labelled_records("micro", scenario.to_dict(), labelled, store, seeds)
    out = {
        "policy": str(result.policy_path),
        "episodes": result.episodes,
        "budget_episodes": result.budget_episodes,
        "complete": result.complete,
        "updates": result.updates,
        "training_wall_s": result.wall_s_total,
        "learning_curve_seeds_11_13": _curve(result),
        "micro": paired_runs.paired_section(records, list(labelled)),
        "versions": versions(),
    }
    title = (
        f"PPO from scratch on micro after {result.episodes} of {result.budget_episodes} episodes, "
        f"micro seeds {paired_runs.seed_text(seeds)}"
    )
    return out, to_markdown(paired_table(records, "micro", list(labelled)), f"Against PI, {title}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=RUN_DIR, help="the training run's folder (resumed)")
    parser.add_argument("--store", type=Path, required=True, help="a result store (episodes read, not rerun)")
    parser.add_argument("--stop-after", type=int, default=None, help="episodes in total this call trains to")
    parser.add_argument("--out", type=Path, required=True, help="OUT_<episodes>.json and .md are written")
    args = parser.parse_args(argv)
    out, markdown = piece(args.runs, ResultStore(args.store), args.stop_after)
    stem = args.out.with_name(f"{args.out.name}_{out['episodes']}")
    atomic_write_json(stem.with_suffix(".json"), out)
    atomic_write_bytes(stem.with_suffix(".md"), markdown.encode())
    print(markdown)


if __name__ == "__main__":
    main()
