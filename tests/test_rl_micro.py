"""The env and the PPO controller on the SUMO plant (a 2x2-block scenario): check_env, transfer, fine-tuning."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

from gymnasium.utils.env_checker import check_env

from micro import MicroPlant
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode
from perimeter_dual.core.site import GridSite
from perimeter_dual.rl import PerimeterEnv, PPOController, plant_factory, read_metadata, train
from perimeter_dual.rl.training import DEFAULT_RECIPE, micro_tts_h

pytestmark = pytest.mark.micro

MICRO_SMALL = Scenario(
    name="micro-test", site=GridSite(grid_blocks=2, n_inner_od_points=10), demand_scale=0.05, episode_cap_s=3 * 3600.0
)
TINY = {"scenario": MICRO_SMALL, "state": "2d", "n_envs": 2, "rollout_cycles_per_env": 24}
TINY.update(progress_bar=False, tensorboard=False)
TINY_RECIPE = DEFAULT_RECIPE.replace(episodes_per_batch=2, net_arch=(16, 16), n_epochs=2, minibatch_size=16)


def test_check_env_passes_on_micro_and_an_episode_ends() -> None:
    env = PerimeterEnv(plant_factory("micro", MICRO_SMALL), state="6d")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    env.reset(options={"replication_seed": 1})
    terminated = truncated = False
    info: dict = {}
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(np.array([0.0], dtype=np.float32))
        assert 0.0 <= reward <= 1.0
    assert terminated and info["tts_h"] > 0
    env.close()


def test_macro_policy_transfers_to_micro_and_fine_tunes_in_worker_processes(tmp_path: Path) -> None:
    macro = train(out_dir=tmp_path / "macro", plant="macro", recipe=TINY_RECIPE.replace(episodes=4), **TINY)
    controller = PPOController.from_file(macro.policy_path)
    result = run_episode(MicroPlant(MICRO_SMALL, mode="micro"), controller, 1)
    assert result.plant == "micro" and result.controller == "ppo" and result.summary.trips_completed > 0
    rates = np.array(result.series.metering_rate_veh_h)
    assert np.all((rates >= 50.0) & (rates <= 300.0))

    tuned = train(
        out_dir=tmp_path / "micro",
        plant="micro",
        recipe=TINY_RECIPE.replace(episodes=2),
        init_policy=macro.policy_path,
        vectorisation="subprocess",
        **TINY,
    )
    metadata = read_metadata(tuned.policy_path)
    assert tuned.episodes >= 2 and tuned.updates >= 1
    assert metadata.training["plant"] == "micro" and metadata.training["vectorisation"] == "subprocess"
    assert metadata.scales == read_metadata(macro.policy_path).scales


@pytest.mark.slow  # 77 s here: eight small SUMO episodes with evaluations between updates
@pytest.mark.timeout(1200)
def test_fine_tuning_on_micro_keeps_the_best_policy_on_validation_seeds(tmp_path: Path) -> None:
    macro = train(out_dir=tmp_path / "macro", plant="macro", recipe=TINY_RECIPE.replace(episodes=4), **TINY)
    tuned = train(
        out_dir=tmp_path / "micro",
        plant="micro",
        recipe=TINY_RECIPE.replace(episodes=2, eval_every_updates=1, keep_best=True),
        init_policy=macro.policy_path,
        eval_seeds=(7, 8),
        **TINY,
    )
    # The source policy is evaluated before the first update, then after each update.
    evaluations = tuned.evaluations
    assert len(evaluations) >= 2 and evaluations[0]["timesteps"] == 0
    assert all(e["seeds"] == [7, 8] and len(e["tts_h"]) == 2 for e in evaluations)
    best = json.loads((tmp_path / "micro" / "best.json").read_text())
    assert best["mean_tts_h"] == min(e["mean_tts_h"] for e in evaluations)
    assert tuned.best_policy_path is not None and tuned.best_policy_path.is_file()
    # The kept policy's score is its own: a fresh evaluation of best.zip gives the same TTS.
    again = micro_tts_h(tuned.best_policy_path, MICRO_SMALL, (7, 8))
    assert again.tolist() == pytest.approx(best["tts_h"], rel=1e-9)
    with pytest.raises(ValueError, match="eval_seeds"):
        train(out_dir=tmp_path / "bad", plant="micro", recipe=TINY_RECIPE.replace(keep_best=True), **TINY)
