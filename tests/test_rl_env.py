"""The gymnasium env, the batched VecEnv, the state/action/reward mapping (macro plant)."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

import gymnasium as gym
from gymnasium.utils.env_checker import check_env

from perimeter_dual.controllers import FixedRate
from perimeter_dual.core import DEFAULT_SCENARIO, DemandProfile, Observation, Scenario
from perimeter_dual.core.runner import run_episode
from perimeter_dual.rl import (
    MACRO_ENV_ID,
    BatchPlantVecEnv,
    ObservationScales,
    PerimeterEnv,
    action_to_rate_veh_h,
    batch_macro_plant_factory,
    plant_factory,
    rate_to_action,
    reward_from_completed,
    state_vector,
)

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, endogenous_trips=2500.0, exogenous_trips=1500.0)


def test_importing_the_package_loads_no_rl_library() -> None:
    code = (
        "import sys, perimeter_dual, perimeter_dual.controllers; "
        "print(sorted({'torch', 'gymnasium', 'stable_baselines3'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("state", ["1d", "2d", "6d"])
def test_check_env_passes_on_macro_without_warnings(state: str) -> None:
    env = gym.make(MACRO_ENV_ID, state=state)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (int(state[0]),)
    env.close()
    # The training input: the state followed by the critic-only features, all in [0, 1].
    env = gym.make(MACRO_ENV_ID, state=state, critic_state=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (int(state[0]) + 3,)
    env.close()


def test_action_mapping_covers_the_bounds_and_clips() -> None:
    s = DEFAULT_SCENARIO
    rates = action_to_rate_veh_h(np.array([-5.0, -1.0, 0.0, 1.0, 7.0]), s)
    np.testing.assert_allclose(rates, [50.0, 50.0, 175.0, 300.0, 300.0])
    np.testing.assert_allclose(rate_to_action(np.array([50.0, 175.0, 300.0]), s), [-1.0, 0.0, 1.0])
    env = PerimeterEnv(plant_factory("macro", SMALL), state="1d")
    env.reset(seed=0)
    for action, expected in ((-3.0, 50.0), (3.0, 300.0), (0.5, 237.5)):
        info = env.step(np.array([action], dtype=np.float32))[4]
        assert info["metering_rate_veh_h"] == pytest.approx(expected)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))


def test_state_vector_order_and_scales() -> None:
    s = DEFAULT_SCENARIO
    scales = ObservationScales.for_scenario(s)
    assert scales.inner_density_veh_km == pytest.approx(2 * 1000 / 7.5)
    assert scales.feeder_density_veh_km == pytest.approx(6000 * s.demand_scale / s.site.feeder_link_length_km)
    peak = DemandProfile(s).peak_future_demand()
    obs = Observation(
        time_s=0.0,
        accumulation_veh=0.0,
        inner_density_veh_km=scales.inner_density_veh_km / 4,
        feeder_density_veh_km=scales.feeder_density_veh_km * 3,  # saturates at 1
        feeder_queue_veh=np.zeros(s.site.n_feeders),
        trips_completed_veh=0.0,
        production_veh_km_h=0.0,
        future_demand_veh=np.array([0.0, peak[1] / 2, 0.0, peak[3] / 5]),
        trips_generated_veh=0.0,
        trips_finished_veh=0.0,
        done=False,
    )
    np.testing.assert_allclose(state_vector(obs, "6d", scales), [0.25, 1.0, 0.5, 0.2, 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(state_vector(obs, "2d", scales), [0.25, 1.0], rtol=1e-6)
    assert reward_from_completed(scales.reward_veh / 2, scales) == pytest.approx(0.5)
    assert reward_from_completed(scales.reward_veh * 2, scales) == pytest.approx(1.0)


def _rollout(env: PerimeterEnv, actions: np.ndarray, **reset_kwargs: object) -> tuple[np.ndarray, np.ndarray, dict]:
    obs, info = env.reset(**reset_kwargs)
    states, rewards = [obs], []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(np.array([a], dtype=np.float32))
        states.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.array(states), np.array(rewards), info


def test_env_is_deterministic_under_a_seed() -> None:
    env = PerimeterEnv(plant_factory("macro", SMALL), state="6d", replication_seeds=range(100, 200))
    actions = np.sin(np.arange(SMALL.n_control_cycles) / 3.0)
    s1, r1, i1 = _rollout(env, actions, seed=7)
    s2, r2, i2 = _rollout(env, actions, seed=7)
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(r1, r2)
    assert i1["replication_seed"] == i2["replication_seed"] and 100 <= i1["replication_seed"] < 200
    seeds_drawn = {env.reset(seed=k)[1]["replication_seed"] for k in range(8)}
    assert len(seeds_drawn) > 1  # different env seeds draw different replications
    assert np.all((s1 >= 0) & (s1 <= 1)) and np.all((r1 >= 0) & (r1 <= 1))


def test_env_episode_equals_run_episode_of_the_same_replication() -> None:
    rate = 120.0
    env = PerimeterEnv(plant_factory("macro", DEFAULT_SCENARIO), state="1d")
    _, rewards, info = _rollout(
        env,
        np.full(DEFAULT_SCENARIO.n_control_cycles, float(rate_to_action(rate, DEFAULT_SCENARIO))),
        options={"replication_seed": 3},
    )
    result = run_episode(plant_factory("macro", DEFAULT_SCENARIO)(), FixedRate(rate), 3)
    assert info["tts_h"] == pytest.approx(result.tts_h, rel=1e-8)  # float32 action: rate to ~1e-6 veh/h
    assert len(rewards) == len(result.series.time_s)
    completed = np.array(result.series.completion_rate_veh_s) * DEFAULT_SCENARIO.control_cycle_s
    np.testing.assert_allclose(rewards, completed / env.scales.reward_veh, rtol=1e-6)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"replication": 3})


def test_truncation_at_the_episode_cap() -> None:
    env = PerimeterEnv(plant_factory("macro", SMALL), state="2d")
    env.reset(seed=1)
    terminated = truncated = False
    steps = 0
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(np.array([-1.0], dtype=np.float32))  # 50 veh/h: never clears
        steps += 1
    assert truncated and not terminated and steps == SMALL.n_control_cycles


def test_vec_env_equals_single_env_for_the_same_replications() -> None:
    n_envs, n_steps = 3, 2 * SMALL.n_control_cycles
    vec = BatchPlantVecEnv(
        batch_macro_plant_factory(SMALL, "placeholder"), n_envs, state="6d", replication_seeds=range(10, 40), seed=5
    )
    # Different actions per env so episodes end at different cycles (several cohorts).
    actions = np.stack([np.cos(np.arange(n_steps) / (2.0 + k)) * (0.5 + 0.25 * k) for k in range(n_envs)], axis=1)
    obs = vec.reset_with_seeds([11, 12, 13])
    trajectories: list[list[dict]] = [
        [{"seed": s, "states": [obs[k]], "rewards": [], "actions": []}] for k, s in enumerate([11, 12, 13])
    ]
    max_cohorts = 1
    for t in range(n_steps):
        obs, rewards, dones, infos = vec.step(actions[t][:, None])
        max_cohorts = max(max_cohorts, vec.n_cohorts)
        for k in range(n_envs):
            current = trajectories[k][-1]
            current["actions"].append(actions[t, k])
            current["rewards"].append(rewards[k])
            if dones[k]:
                current["states"].append(infos[k]["terminal_observation"])
                current["tts_h"] = infos[k]["tts_h"]
                assert infos[k]["replication_seed"] == current["seed"]
                trajectories[k].append(
                    {"seed": int(vec.current_replication_seeds[k]), "states": [obs[k]], "rewards": [], "actions": []}
                )
            else:
                current["states"].append(obs[k])
    assert max_cohorts > 1
    single = PerimeterEnv(plant_factory("macro", SMALL, "placeholder"), state="6d")
    compared = 0
    for k in range(n_envs):
        for segment in trajectories[k]:
            states, rewards, info = _rollout(
                single, np.array(segment["actions"]), options={"replication_seed": segment["seed"]}
            )
            np.testing.assert_allclose(np.array(segment["states"]), states, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(np.array(segment["rewards"]), rewards, rtol=1e-6, atol=1e-7)
            if "tts_h" in segment:
                assert info["tts_h"] == pytest.approx(segment["tts_h"], rel=1e-9)
                compared += 1
    assert compared >= n_envs  # every env finished at least one episode and started another


def test_vec_env_seed_draws_are_reproducible() -> None:
    def seeds_after(seed: int) -> list[int]:
        vec = BatchPlantVecEnv(batch_macro_plant_factory(SMALL), 4, state="1d", seed=seed)
        vec.reset()
        return vec.current_replication_seeds.tolist()

    assert seeds_after(3) == seeds_after(3)
    assert seeds_after(3) != seeds_after(4)
