"""PPO on several regions (issue 35): trained on a multi-region macro plant (here the 2013
two-region system, as a calibration of its own), reproducible from its seed, its returns the
episodes' TTS, run as the registry's ppo-regions, and a policy of another partition or layout
refused in one line."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.regions_calibrate import RegionsCalibration
from macro.regions_2013 import two_region_2013_demand, two_region_2013_network
from perimeter_dual.controllers.regions import run_regions_episode
from perimeter_dual.core.registry import build_regions_controller
from perimeter_dual.experiments.regions_compare import check_policy_partition, default_controllers
from perimeter_dual.rl.regions_env import RegionsVecEnv
from perimeter_dual.rl.regions_ppo import RegionsTraining, train_regions_ppo

TINY = RegionsTraining(timesteps=512, n_envs=4, n_steps=64, seed=3)


def _calibration(fingerprint: str = "a" * 64) -> RegionsCalibration:
    return RegionsCalibration(fingerprint, two_region_2013_network(), two_region_2013_demand(0.0), 60.0, ())


def _tts(policy, seeds=(1, 2)) -> list[float]:
    controller = build_regions_controller("ppo-regions", {"policy": policy})
    plant = _calibration().plant(demand_scale=1.0, noise_sigma=0.1)
    return [s.tts_h for s in run_regions_episode(plant, controller, list(seeds))]


@pytest.fixture(scope="module")
def first(tmp_path_factory: pytest.TempPathFactory):
    return train_regions_ppo(_calibration(), tmp_path_factory.mktemp("ppo") / "a", TINY)


def test_a_policy_trains_the_same_from_its_seed_and_runs_as_ppo_regions(first, tmp_path) -> None:
    again = train_regions_ppo(_calibration(), tmp_path / "b", TINY)
    other = train_regions_ppo(_calibration(), tmp_path / "c", RegionsTraining(timesteps=512, n_envs=4, n_steps=64))
    assert _tts(first) == _tts(again)
    assert _tts(first) != _tts(other)
    assert "ppo-regions" in default_controllers({"ppo-regions": {"policy": first}})
    assert "ppo-regions" not in default_controllers()
    check_policy_partition({"ppo-regions": {"policy": first}}, "a" * 64)
    with pytest.raises(ValueError, match="trained on another partition"):
        check_policy_partition({"ppo-regions": {"policy": first}}, "b" * 64)
    with pytest.raises(ValueError, match="ppo-regions needs a policy"):
        build_regions_controller("ppo-regions")
    with pytest.raises(ValueError, match="takes no option"):
        build_regions_controller("greedy", {"policy": first})


def test_a_batchs_returns_are_its_episodes_tts() -> None:
    calibration = _calibration()
    venv = RegionsVecEnv(lambda: calibration.plant(noise_sigma=0.1), 3, seed=5)
    venv.reset()
    returns = None
    while returns is None:
        _, _, dones, infos = venv.step(np.zeros((3, venv.layout.action_dimension)))
        if dones[0]:
            returns = [(i["episode"]["r"], i["episode"]["tts_h"]) for i in infos]
    scale = venv.layout.critical.sum()
    for reward_sum, tts_h in returns:  # the cycles' trapezoid against the plant's 12 s sub-steps
        assert -reward_sum * scale == pytest.approx(tts_h, rel=0.01)


def test_a_policy_of_another_layout_is_refused(first) -> None:
    controller = build_regions_controller("ppo-regions", {"policy": first})
    plant = _calibration().plant(u_bounds=(0.0, 1.0))  # trained on u in [0.1, 1]
    with pytest.raises(ValueError, match=r"trained for another partition \(u_bounds"):
        controller.reset(plant)
