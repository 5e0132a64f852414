"""Transfer from macro to micro: a macro-pretrained PPO policy fine-tuned on SUMO, against PI.

1. Train PPO (6D) on the calibrated macro plant (the shipped calibration), train's default budget.
2. Fine-tune it on the SUMO plant (micro) for ``MICRO_EPISODES`` episodes in 2 worker processes
   with :func:`~perimeter_dual.rl.fine_tune` (:data:`~perimeter_dual.rl.training.MICRO_FINE_TUNING`:
   batches of 4 episodes, a fixed exploration noise of log std -1, learning rate 2e-4, the
   first update trains the critic only). The policy is evaluated on the validation seeds 4..6
   before the first update and after every second one; the best of those (lowest mean TTS) is
   the fine-tuned policy.
3. Train PPO from scratch on micro with the same micro budget, settings and selection.
4. Evaluate PI, the macro policy as it is (zero-shot), the fine-tuned and the from-scratch
   policy on the test seeds 1..3, which neither training nor selection used; PI, zero-shot and
   fine-tuned also on seeds 7..10 (recorded: a few per cent is within three seeds' noise).

Asserts what the package claims: the fine-tuned policy stays within 10 % of PI on the seven
unseen seeds (the upper end of the paired 95 % interval), and from scratch does not reach PI's
mean TTS on seeds 1..3 within the same micro budget (fine-tuning saves SUMO episodes). The
study's finding (PPO beats PI on micro) is judged, not asserted: ``verdicts`` in
``rl_transfer.json`` holds, for the zero-shot and the fine-tuned policy, the paired difference
against PI on the unseen seeds with its 95 % interval and whether it reproduces the finding
(the whole interval below zero). Also written: TTS per seed of each, every validation
evaluation (so the micro episodes each needed to reach PI's validation TTS), wall times, and
the paired table against PI (``rl_transfer/paired_pi_<profile>.md``).

``--profile quick`` (default): 24 micro episodes each (about 65 min on 2 cores).
``--profile full``: 48 micro episodes each.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macro.calibration_file import SHIPPED_CALIBRATION
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import paired_difference, paired_table, to_markdown
from perimeter_dual.rl import fine_tune, train
from perimeter_dual.rl.training import DEFAULT_RECIPE, MICRO_FINE_TUNING, VALIDATION_SEEDS, TrainResult

TEST_SEEDS = (1, 2, 3)
#: More seeds no run saw (recorded, not asserted): three seeds cannot tell a few per cent apart.
MORE_TEST_SEEDS = (7, 8, 9, 10)
MICRO_EPISODES = {"quick": 24, "full": 48}


@pytest.fixture(scope="module")
def run_dir(results_dir: Path) -> Path:
    out = results_dir / "rl_transfer"
    out.mkdir(parents=True, exist_ok=True)
    return out


def _micro_tts(controller: str, options: dict[str, Any], seeds: tuple[int, ...], store: ResultStore) -> list[float]:
    specs = [
        RunSpec("micro", controller, seed, DEFAULT_SCENARIO.to_dict(), str(SHIPPED_CALIBRATION), options)
        for seed in seeds
    ]
    records = run_specs(specs, workers=2, store=store)
    failed = [r for r in records if r.status == "failed"]
    assert not failed, f"micro episodes failed: {[r.message for r in failed]}"
    return [r.tts_h for r in records]


def _episodes_to_reach(result: TrainResult, target_h: float) -> int | None:
    """Micro episodes of the first validation evaluation at or below ``target_h`` (None: never)."""
    return next((e["episodes"] for e in result.evaluations if e["mean_tts_h"] <= target_h), None)


def test_transfer_to_micro_against_pi(profile: str, run_dir: Path, write_result: Any) -> None:
    # Runs resume from their folders and stored episodes: an interrupted benchmark goes on.
    store = ResultStore(run_dir / f"store-{profile}")
    macro = train(
        out_dir=run_dir / "macro",
        plant="macro",
        state="6d",
        recipe=DEFAULT_RECIPE,
        calibration=SHIPPED_CALIBRATION,
        progress_bar=False,
    )
    budget = MICRO_EPISODES[profile]
    recipe = MICRO_FINE_TUNING.replace(episodes=budget)
    common = {"n_envs": 2, "progress_bar": False, "tensorboard": False}
    fine = fine_tune(out_dir=run_dir / f"fine-tuned-{profile}", init_policy=macro.policy_path, recipe=recipe, **common)
    # The same settings from a fresh network (its noise goes from log std 0 to the fine-tuning's).
    scratch = train(
        out_dir=run_dir / f"scratch-{profile}",
        plant="micro",
        state="6d",
        recipe=recipe.replace(fine_tune_log_std=None, log_std_final=recipe.fine_tune_log_std),
        eval_seeds=VALIDATION_SEEDS,
        **common,
    )
    assert fine.best_policy_path is not None and scratch.best_policy_path is not None

    pi_validation = float(np.mean(_micro_tts("pi", {}, VALIDATION_SEEDS, store)))
    policies = {
        "ppo_macro_zero_shot": macro.policy_path,
        "ppo_fine_tuned": fine.best_policy_path,
        "ppo_from_scratch": scratch.best_policy_path,
    }
    tts = {"pi": _micro_tts("pi", {}, TEST_SEEDS, store)}
    tts.update({k: _micro_tts("ppo", {"policy": str(p)}, TEST_SEEDS, store) for k, p in policies.items()})
    pi_mean = float(np.mean(tts["pi"]))
    more = {"pi": _micro_tts("pi", {}, MORE_TEST_SEEDS, store)}
    more.update(
        {
            k: _micro_tts("ppo", {"policy": str(policies[k])}, MORE_TEST_SEEDS, store)
            for k in ("ppo_macro_zero_shot", "ppo_fine_tuned")
        }
    )
    unseen = {k: [*tts[k], *v] for k, v in more.items()}
    paired = paired_table(
        [
            EpisodeRecord.from_json(
                {"plant": "micro", "controller": k, "seed": seed, "tts_h": value, "status": "completed"}
            )
            for k, values in unseen.items()
            for seed, value in zip((*TEST_SEEDS, *MORE_TEST_SEEDS), values)
        ],
        "micro",
        list(unseen),
    )
    (run_dir / f"paired_pi_{profile}.md").write_text(
        to_markdown(paired, "Against PI on micro seeds 1-3 and 7-10 (paired by seed; negative = lower TTS)")
    )
    record = {
        "scenario": DEFAULT_SCENARIO.to_dict(),
        "calibration": str(SHIPPED_CALIBRATION),
        "test_seeds": list(TEST_SEEDS),
        "validation_seeds": list(VALIDATION_SEEDS),
        "micro_training": dataclasses.asdict(recipe),
        "macro_episodes": macro.episodes,
        "macro_training_wall_s": macro.wall_s_total,
        "micro_episodes_budget": budget,
        "pi_validation_mean_tts_h": pi_validation,
        **{
            name: {
                "micro_episodes": r.episodes,
                "wall_s": r.wall_s_total,
                "updates": r.updates,
                "validation": r.evaluations,
                "micro_episodes_to_reach_pi_validation": _episodes_to_reach(r, pi_validation),
            }
            for name, r in (("fine_tuned", fine), ("from_scratch", scratch))
        },
        "tts_h": tts,
        "mean_tts_h": {k: float(np.mean(v)) for k, v in tts.items()},
        "reaches_pi_mean": {k: float(np.mean(v)) <= pi_mean for k, v in tts.items() if k != "pi"},
        "unseen_seeds": [*TEST_SEEDS, *MORE_TEST_SEEDS],
        "unseen_tts_h": unseen,
        "unseen_mean_tts_h": {k: float(np.mean(v)) for k, v in unseen.items()},
        "unseen_paired_vs_pi": {"header": paired[0], "rows": paired[1]},
    }
    by_seed = {k: dict(zip(record["unseen_seeds"], v)) for k, v in unseen.items()}
    versus_pi = {k: paired_difference(by_seed[k], by_seed["pi"]) for k in ("ppo_macro_zero_shot", "ppo_fine_tuned")}
    record["verdicts"] = {
        "finding": "PPO beats PI on the microscopic plant (the study: -10.5 %), here macro-trained and transferred",
        **{k: {**d.to_dict(), "reproduced": d.verdict == "lower"} for k, d in versus_pi.items() if d is not None},
    }
    write_result("rl_transfer", record)
    fine = versus_pi["ppo_fine_tuned"]
    assert fine is not None and len(fine.seeds) == len(record["unseen_seeds"])
    bound = 0.10 * fine.reference_mean_h
    assert fine.high_h < bound, (
        f"the fine-tuned policy must stay within 10 % of PI on the unseen seeds (upper 95 % bound "
        f"{fine.high_h:+.0f} h, PI mean {fine.reference_mean_h:.0f} h)"
    )
    assert not record["reaches_pi_mean"]["ppo_from_scratch"], (
        f"from scratch reached PI's mean within {scratch.episodes} micro episodes: fine-tuning saved nothing"
    )
