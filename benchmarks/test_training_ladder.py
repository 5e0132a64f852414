"""The training ladder: PPO trained on macro, on meso and along the curriculum macro -> meso -> micro,
each judged on SUMO (micro seeds 1-10, no training saw them), paired against PI.

1. **macro**: PPO (6D, train's default recipe, 2,400 episodes) on the calibrated macro plant
   (the shipped calibration).
2. **meso from scratch**: the same recipe for the study's budget of 1,200 episodes on SUMO's
   mesoscopic plant (its shipped calibration, ``micro/data/meso_default.json``), 2 worker
   processes, evaluated on meso seeds 4-6 every second update (a learning curve: the final
   policy is the one judged, none is selected on those seeds).
3. **the curriculum**: the macro policy fine-tuned on meso
   (:data:`~perimeter_dual.rl.training.MESO_FINE_TUNING`: 240 episodes in batches of 8), then
   its best on the validation seeds fine-tuned on micro
   (:data:`~perimeter_dual.rl.training.MICRO_FINE_TUNING`: 24 SUMO episodes); each rung keeps
   the best of its evaluations on its plant's seeds 11-13 (``SELECTION_SEEDS``, outside the
   judged seeds 1-10), the source policy included.
4. ``--profile full`` also trains from scratch on micro with the 1,200-episode recipe, stopped
   after ``MICRO_SCRATCH_EPISODES`` (a partial run, resumable to 1,200 by calling it again with
   a larger stop or none: ``perimeter-dual train --plant micro --stop-after N``).
5. Every policy and PI on micro seeds 1-10 and on meso seeds 1-10: paired differences against
   PI with their 95 % intervals (``training_ladder/paired_pi_{micro,meso}.md``), and against
   the macro policy on micro (does a rung on SUMO's own plants add anything?).

Asserted (what the package claims): every micro and meso episode completed; the meso run
reached its 1,200 episodes; the meso policy learned (its last validation mean TTS on meso is
below its first). Judged and written as verdicts in ``training_ladder.json`` (issue 17's
question, not asserted): each policy against PI on micro ("lower" when the whole interval is
below zero) and which of macro, meso and the curriculum transfers best (the lowest mean).

About 2 h on 2 cores (quick): 1,200 meso episodes about 60 min, the curriculum about 40 min,
60 micro evaluation episodes about 30 min; everything resumes from its folder and the store.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macro.calibration_file import SHIPPED_CALIBRATION
from micro.meso import shipped_meso_parameters
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import paired_difference, paired_table, to_markdown
from perimeter_dual.rl import MESO_FINE_TUNING, MICRO_FINE_TUNING, fine_tune, plot_learning_curves, train
from perimeter_dual.rl.training import DEFAULT_RECIPE, VALIDATION_SEEDS, TrainResult

SEEDS = tuple(range(1, 11))
#: Our recipe for the study's budget of 1,200 episodes (its schedules run over those 1,200).
SCRATCH_RECIPE = DEFAULT_RECIPE.replace(episodes=1200)
#: Micro from scratch (full profile only): where this run stops on its way to 1,200 episodes.
MICRO_SCRATCH_EPISODES = 96
#: Where the curriculum's rungs select their policy: seeds the judgement on 1-10 never sees.
SELECTION_SEEDS = (11, 12, 13)
COMMON = {"progress_bar": False, "tensorboard": False}


@pytest.fixture(scope="module")
def run_dir(results_dir: Path) -> Path:
    out = results_dir / "training_ladder"
    out.mkdir(parents=True, exist_ok=True)
    return out


def _train_rungs(run_dir: Path, profile: str) -> dict[str, TrainResult]:
    """Every training run of the ladder (each resumes from its folder)."""
    macro = train(
        out_dir=run_dir / "macro", plant="macro", recipe=DEFAULT_RECIPE, calibration=SHIPPED_CALIBRATION, **COMMON
    )
    meso = train(
        out_dir=run_dir / "meso-scratch",
        plant="meso",
        recipe=SCRATCH_RECIPE,
        n_envs=2,
        eval_seeds=VALIDATION_SEEDS,
        **COMMON,
    )
    on_meso = fine_tune(
        init_policy=macro.policy_path,
        out_dir=run_dir / "curriculum-meso",
        plant="meso",
        recipe=MESO_FINE_TUNING,
        eval_seeds=SELECTION_SEEDS,
        **COMMON,
    )
    assert on_meso.best_policy_path is not None
    on_micro = fine_tune(
        init_policy=on_meso.best_policy_path,
        out_dir=run_dir / "curriculum-micro",
        plant="micro",
        recipe=MICRO_FINE_TUNING,
        eval_seeds=SELECTION_SEEDS,
        **COMMON,
    )
    rungs = {"macro": macro, "meso": meso, "curriculum_meso": on_meso, "curriculum": on_micro}
    if profile == "full":
        rungs["micro_scratch"] = train(
            out_dir=run_dir / "micro-scratch",
            plant="micro",
            recipe=SCRATCH_RECIPE,
            n_envs=2,
            stop_after_episodes=MICRO_SCRATCH_EPISODES,
            eval_seeds=SELECTION_SEEDS,
            **COMMON,
        )
    return rungs


def _policy(result: TrainResult) -> Path:
    """The policy a rung hands on: the kept best where it keeps one, else the final one."""
    return result.best_policy_path if result.best_policy_path is not None else result.policy_path


def _tts(
    plant: str, policies: dict[str, Path], store: ResultStore, seeds: tuple[int, ...] = SEEDS
) -> dict[str, dict[int, float]]:
    """PI and every policy on ``plant`` at ``seeds``: TTS [h] by seed (every episode must complete)."""
    runs = [("pi", {})] + [(f"ppo_{name}", {"policy": str(path)}) for name, path in policies.items()]
    specs = [
        RunSpec(plant, "ppo" if name.startswith("ppo_") else name, seed, DEFAULT_SCENARIO.to_dict(), None, options)
        for name, options in runs
        for seed in seeds
    ]
    records = run_specs(specs, workers=2, store=store)
    failed = [
        f"{s.controller} seed {s.seed}: {r.status} {r.message}"
        for s, r in zip(specs, records)
        if r.status != "completed"
    ]
    assert not failed, f"{plant} episodes that did not complete: {failed}"
    names = [name for name, _ in runs for _ in seeds]
    tts: dict[str, dict[int, float]] = {name: {} for name, _ in runs}
    for name, spec, record in zip(names, specs, records):
        tts[name][spec.seed] = record.tts_h
    return tts


def _pi_mean_h(plant: str, seeds: tuple[int, ...], store: ResultStore) -> float:
    return float(np.mean(list(_tts(plant, {}, store, seeds)["pi"].values())))


def _learning_curves(rungs: dict[str, TrainResult], store: ResultStore, path: Path) -> dict[str, dict[str, float]]:
    """The figure of every run's evaluations during training, with PI on the same seeds; returns PI's means."""
    references = {
        "meso": {
            "PI, meso seeds 4-6": _pi_mean_h("meso", VALIDATION_SEEDS, store),
            "PI, meso seeds 11-13": _pi_mean_h("meso", SELECTION_SEEDS, store),
        },
        "micro": {"PI, micro seeds 11-13": _pi_mean_h("micro", SELECTION_SEEDS, store)},
    }
    micro_runs = {"curriculum, micro rung (seeds 11-13)": rungs["curriculum"].evaluations}
    if "micro_scratch" in rungs:
        micro_runs["micro from scratch (seeds 11-13)"] = rungs["micro_scratch"].evaluations
    panels = {
        "meso": {
            "meso from scratch (seeds 4-6)": rungs["meso"].evaluations,
            "curriculum, meso rung (seeds 11-13)": rungs["curriculum_meso"].evaluations,
        },
        "micro": micro_runs,
    }
    plot_learning_curves(panels, path, references_h=references)
    return references


def _paired_markdown(plant: str, tts: dict[str, dict[int, float]]) -> str:
    records = [
        EpisodeRecord.from_json({"plant": plant, "controller": k, "seed": s, "tts_h": v, "status": "completed"})
        for k, by_seed in tts.items()
        for s, v in by_seed.items()
    ]
    table = paired_table(records, plant, list(tts))
    return to_markdown(table, f"Against PI on {plant} seeds 1-10 (paired by seed; negative = lower TTS)")


def _training_record(result: TrainResult) -> dict[str, Any]:
    return {
        "folder": result.out_dir.name,
        "episodes": result.episodes,
        "budget_episodes": result.budget_episodes,
        "complete": result.complete,
        "updates": result.updates,
        "wall_s_total": result.wall_s_total,
        "validation": result.evaluations,
        "best_evaluation": result.best_evaluation,
    }


def _verdicts(micro: dict[str, dict[int, float]], meso: dict[str, dict[int, float]]) -> dict[str, Any]:
    policies = [k for k in micro if k != "pi"]
    versus_pi = {k: paired_difference(micro[k], micro["pi"]) for k in policies}
    versus_macro = {k: paired_difference(micro[k], micro["ppo_macro"]) for k in policies if k != "ppo_macro"}
    on_meso = {k: paired_difference(meso[k], meso["pi"]) for k in policies}
    best = min(policies, key=lambda k: versus_pi[k].mean_h)  # type: ignore[union-attr]
    return {
        "question": "which of macro, meso and the curriculum transfers best to SUMO (micro seeds 1-10, vs PI)",
        "micro_vs_pi": {k: d.to_dict() for k, d in versus_pi.items() if d is not None},
        "micro_vs_macro_policy": {k: d.to_dict() for k, d in versus_macro.items() if d is not None},
        "meso_vs_pi": {k: d.to_dict() for k, d in on_meso.items() if d is not None},
        "transfers_best": best,
        "beats_pi_on_micro": {k: d.verdict == "lower" for k, d in versus_pi.items() if d is not None},
    }


def test_training_ladder_on_micro(profile: str, run_dir: Path, write_result: Any) -> None:
    rungs = _train_rungs(run_dir, profile)
    meso_run = rungs["meso"]
    assert meso_run.complete and meso_run.episodes >= SCRATCH_RECIPE.episodes
    policies = {name: _policy(result) for name, result in rungs.items()}
    store = ResultStore(run_dir / "store")
    micro = _tts("micro", policies, store)
    meso = _tts("meso", policies, store)
    references = _learning_curves(rungs, store, run_dir / "learning_curves.png")
    (run_dir / "paired_pi_micro.md").write_text(_paired_markdown("micro", micro))
    (run_dir / "paired_pi_meso.md").write_text(_paired_markdown("meso", meso))
    record = {
        "scenario": DEFAULT_SCENARIO.to_dict(),
        "calibration": str(SHIPPED_CALIBRATION),
        "meso_parameters": shipped_meso_parameters().to_dict(),
        "seeds": list(SEEDS),
        "meso_curve_seeds": list(VALIDATION_SEEDS),
        "selection_seeds": list(SELECTION_SEEDS),
        "training": {name: _training_record(result) for name, result in rungs.items()},
        "policies": {name: str(path) for name, path in policies.items()},
        "micro_tts_h": micro,
        "meso_tts_h": meso,
        "micro_mean_tts_h": {k: float(np.mean(list(v.values()))) for k, v in micro.items()},
        "meso_mean_tts_h": {k: float(np.mean(list(v.values()))) for k, v in meso.items()},
        "pi_on_evaluation_seeds_h": references,
        "verdicts": _verdicts(micro, meso),
    }
    write_result("training_ladder", record)
    curve = [e["mean_tts_h"] for e in meso_run.evaluations]
    assert len(curve) >= 2 and curve[-1] < curve[0], (
        f"PPO on meso did not learn: validation mean TTS {curve[0]:.0f} h at first, {curve[-1]:.0f} h at the end"
    )
