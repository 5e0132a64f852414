"""PPO from scratch on SUMO (micro) toward the study's 1,200 episodes, in pieces (issue 17).

The same run as ``perimeter-dual train --plant micro --episodes 1200 --envs 2 --eval-seeds 11 12 13
--out RUNS --stop-after N`` (train's default recipe with the study's budget; its schedules run over
all 1,200 episodes): each call goes on from the run's checkpoint to N episodes in total, then the
partial policy runs on micro seeds 1-10, paired by seed against PI. The learning curve is the
run's own evaluations on seeds 11-13 (outside the judged seeds)::

    python docs/research/micro_scratch.py --store STORE --stop-after N --out docs/research/micro_scratch

The run's folder (``--runs``) is by default :data:`RUN_DIR`, inside the repository: its checkpoint is
committed at the end of a session, so that the next session goes on from it (the machine keeps
nothing else between sessions; a first run kept outside was lost after 260 episodes). From its
checkpoint at 208 episodes on, the checkpoint keeps the episodes running in its worker processes,
so a piece may stop anywhere: the run is the one that never stopped. (Its earlier resumes, at 130, 156
and 208, started new episodes: the run differs from the lost one from 156 on.)

Each piece of 96 episodes takes about 50 minutes on this 2-core machine. It writes
``OUT_<episodes>.json`` and ``.md`` atomically (one pair per piece, named by the episodes the judged
policy had).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from paired_runs import labelled_records, paired_section

from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.store import ResultStore, atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.tables import paired_table, to_markdown
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE, TrainResult

BUDGET_EPISODES = 1200
SELECTION_SEEDS = (11, 12, 13)
#: The run's folder: checkpoint, evaluations, partial policy (committed; see the module docstring).
RUN_DIR = Path(__file__).parent / "runs" / "micro-scratch"


def _train(runs: Path, stop_after: int | None) -> TrainResult:
    return train(
        out_dir=runs,
        plant="micro",
        recipe=DEFAULT_RECIPE.replace(episodes=BUDGET_EPISODES),
        n_envs=2,
        eval_seeds=SELECTION_SEEDS,
        stop_after_episodes=stop_after,
        progress_bar=False,
    )


def _curve(result: TrainResult) -> list[dict[str, Any]]:
    """Each evaluation on the selection seeds: episodes trained by then and the mean TTS [h]."""
    return [{"episodes": e["episodes"], "mean_tts_h": e["mean_tts_h"]} for e in result.evaluations]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=RUN_DIR, help="the training run's folder (resumed)")
    parser.add_argument("--store", type=Path, required=True, help="a result store (episodes read, not rerun)")
    parser.add_argument("--stop-after", type=int, default=None, help="episodes in total this call trains to")
    parser.add_argument("--out", type=Path, required=True, help="OUT_<episodes>.json and .md are written")
    args = parser.parse_args()
    result = _train(args.runs, args.stop_after)
    label = f"ppo-micro-scratch-{result.episodes}"
    runs = {"pi": ("pi", None, {}), label: ("ppo", None, {"policy": str(result.policy_path)})}
    records = labelled_records("micro", DEFAULT_SCENARIO.to_dict(), runs, ResultStore(args.store))
    out = {
        "policy": str(result.policy_path),
        "episodes": result.episodes,
        "budget_episodes": result.budget_episodes,
        "complete": result.complete,
        "updates": result.updates,
        "training_wall_s": result.wall_s_total,
        "learning_curve_seeds_11_13": _curve(result),
        "micro": paired_section(records, list(runs)),
        "versions": versions(),
    }
    title = f"PPO from scratch on micro after {result.episodes} of {BUDGET_EPISODES} episodes, micro seeds 1-10"
    markdown = to_markdown(paired_table(records, "micro", list(runs)), f"Against PI, {title}")
    stem = args.out.with_name(f"{args.out.name}_{result.episodes}")
    atomic_write_json(stem.with_suffix(".json"), out)
    atomic_write_bytes(stem.with_suffix(".md"), markdown.encode())
    print(markdown)


if __name__ == "__main__":
    main()
