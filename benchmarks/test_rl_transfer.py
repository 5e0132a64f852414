"""Transfer from macro to micro: a macro-pretrained PPO policy fine-tuned on SUMO, against PI.

1. Train PPO (6D) on the calibrated macro plant (the shipped calibration) with the profile's
   budget.
2. Fine-tune it on the SUMO plant (micro) for ``MICRO_EPISODES`` episodes, in 2 worker
   processes, in batches of 4 episodes per PPO update.
3. Train PPO from scratch on micro for the same number of micro episodes and the same settings.
4. Evaluate PI, the macro policy as it is (zero-shot), the fine-tuned and the from-scratch
   policy on micro seeds 1..3 (never used in training).

Asserts the issue's claim: the fine-tuned policy beats PI on micro seeds 1..3 (on each seed),
and it needs fewer micro episodes than training from scratch to reach PI's mean TTS (from
scratch reaching it within the budget would fail this). Writes ``rl_transfer.json``: TTS per
seed of each, the micro episodes each policy used, wall times.

``--profile quick`` (default): train's default budget on macro (2,400 episodes), 8 micro
episodes each (about 25 min on 2 cores). ``--profile full``: 24 micro episodes each.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macro.calibration_file import SHIPPED_CALIBRATION
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_EPISODES

EVAL_SEEDS = (1, 2, 3)
#: The macro policy: train's default budget in both profiles (it costs minutes; the micro episodes cost most).
MACRO_EPISODES = {"quick": DEFAULT_EPISODES, "full": DEFAULT_EPISODES}
MICRO_EPISODES = {"quick": 8, "full": 24}
EPISODES_PER_BATCH = 4


@pytest.fixture(scope="module")
def run_dir(results_dir: Path) -> Path:
    out = results_dir / "rl_transfer"
    out.mkdir(parents=True, exist_ok=True)
    return out


def _micro_tts(controller: str, options: dict[str, Any], store: ResultStore) -> list[float]:
    specs = [
        RunSpec("micro", controller, seed, DEFAULT_SCENARIO.to_dict(), str(SHIPPED_CALIBRATION), options)
        for seed in EVAL_SEEDS
    ]
    records = run_specs(specs, workers=2, store=store)
    failed = [r for r in records if r.get("status") == "failed"]
    assert not failed, f"micro episodes failed: {[r.get('message') for r in failed]}"
    return [float(r["tts_h"]) for r in records]


def test_fine_tuned_policy_beats_pi_on_micro(profile: str, run_dir: Path, write_result: Any) -> None:
    # Runs resume from their folders and stored episodes: an interrupted benchmark goes on.
    store = ResultStore(run_dir / f"store-{profile}")
    macro = train(
        out_dir=run_dir / f"macro-{profile}",
        plant="macro",
        state="6d",
        episodes=MACRO_EPISODES[profile],
        calibration=SHIPPED_CALIBRATION,
        progress_bar=False,
    )
    micro_budget = MICRO_EPISODES[profile]
    common = {
        "plant": "micro",
        "episodes": micro_budget,
        "episodes_per_batch": EPISODES_PER_BATCH,
        "n_envs": 2,
        "progress_bar": False,
        "tensorboard": False,
    }
    fine = train(out_dir=run_dir / f"fine-tuned-{profile}", state="6d", init_policy=macro.policy_path, **common)
    scratch = train(out_dir=run_dir / f"scratch-{profile}", state="6d", **common)

    tts = {
        "pi": _micro_tts("pi", {}, store),
        "ppo_macro_zero_shot": _micro_tts("ppo", {"policy": str(macro.policy_path)}, store),
        "ppo_fine_tuned": _micro_tts("ppo", {"policy": str(fine.policy_path)}, store),
        "ppo_from_scratch": _micro_tts("ppo", {"policy": str(scratch.policy_path)}, store),
    }
    pi_mean = float(np.mean(tts["pi"]))
    record = {
        "scenario": DEFAULT_SCENARIO.to_dict(),
        "calibration": str(SHIPPED_CALIBRATION),
        "eval_seeds": list(EVAL_SEEDS),
        "macro_episodes": macro.episodes,
        "macro_training_wall_s": macro.wall_s_total,
        "micro_episodes_budget": micro_budget,
        "fine_tuned": {"micro_episodes": fine.episodes, "wall_s": fine.wall_s_total, "updates": fine.updates},
        "from_scratch": {
            "micro_episodes": scratch.episodes,
            "wall_s": scratch.wall_s_total,
            "updates": scratch.updates,
        },
        "tts_h": tts,
        "mean_tts_h": {k: float(np.mean(v)) for k, v in tts.items()},
        "reaches_pi_mean": {k: float(np.mean(v)) <= pi_mean for k, v in tts.items() if k != "pi"},
    }
    write_result("rl_transfer", record)
    fine_tts, pi = np.array(tts["ppo_fine_tuned"]), np.array(tts["pi"])
    worse = [(s, round(f), round(p)) for s, f, p in zip(EVAL_SEEDS, fine_tts, pi) if f >= p]
    assert not worse, f"the fine-tuned policy does not beat PI on micro (seed, PPO h, PI h): {worse}"
    assert not record["reaches_pi_mean"]["ppo_from_scratch"], (
        f"from scratch reached PI's mean within {scratch.episodes} micro episodes: fine-tuning saved nothing"
    )
