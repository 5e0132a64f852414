"""The env and the PPO controller on the SUMO plant (a 2x2-block scenario): check_env, transfer, fine-tuning."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from micro import MicroPlant
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode
from perimeter_dual.rl import PerimeterEnv, PPOController, plant_factory, read_metadata, train

pytestmark = pytest.mark.micro

MICRO_SMALL = Scenario(
    name="micro-test", grid_blocks=2, n_inner_od_points=10, demand_scale=0.05, episode_cap_s=3 * 3600.0
)
TINY = {
    "scenario": MICRO_SMALL,
    "state": "2d",
    "episodes_per_batch": 2,
    "n_envs": 2,
    "rollout_cycles_per_env": 24,
    "net_arch": (16, 16),
    "n_epochs": 2,
    "minibatch_size": 16,
    "progress_bar": False,
    "tensorboard": False,
}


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
    macro = train(out_dir=tmp_path / "macro", plant="macro", episodes=4, **TINY)  # type: ignore[arg-type]
    controller = PPOController.from_file(macro.policy_path)
    result = run_episode(MicroPlant(MICRO_SMALL, mode="micro"), controller, 1)
    assert result.plant == "micro" and result.controller == "ppo" and result.summary.trips_completed > 0
    rates = np.array(result.series.metering_rate_veh_h)
    assert np.all((rates >= 50.0) & (rates <= 300.0))

    tuned = train(
        out_dir=tmp_path / "micro",
        plant="micro",
        episodes=2,
        init_policy=macro.policy_path,
        vectorisation="subprocess",
        **TINY,  # type: ignore[arg-type]
    )
    metadata = read_metadata(tuned.policy_path)
    assert tuned.episodes >= 2 and tuned.updates >= 1
    assert metadata.training["plant"] == "micro" and metadata.training["vectorisation"] == "subprocess"
    assert metadata.scales == read_metadata(macro.policy_path).scales
