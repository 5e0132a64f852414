"""PPO with per-class and per-gate actions: the layout, the envs, training, saving and acting."""

from __future__ import annotations

import json
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

from gymnasium.utils.env_checker import check_env

from macro.plant import MacroPlant
from perimeter_dual.cli import build_parser, main
from perimeter_dual.cli.train import PI_RESIDUAL_ACTIONS as CLI_PI_RESIDUAL_ACTIONS
from perimeter_dual.controllers.builders import pi_gains_for
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode
from perimeter_dual.experiments.factory import build_controller
from perimeter_dual.rl import PPOController, read_metadata, train
from perimeter_dual.rl.env import PerimeterEnv
from perimeter_dual.rl.plants import batch_macro_plant_factory, plant_factory
from perimeter_dual.rl.spaces import ACTIONS, PI_RESIDUAL_ACTIONS, ActionLayout
from perimeter_dual.rl.training import DEFAULT_RECIPE
from perimeter_dual.rl.vec_env import BatchPlantVecEnv

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, endogenous_trips=2500.0, exogenous_trips=1500.0)
SKEWED = SMALL.replace(feeder_skew=3.0)
TINY = DEFAULT_RECIPE.replace(episodes=8, episodes_per_batch=4, net_arch=(16, 16), n_epochs=2, minibatch_size=32)


def _train(out: Path, action: str, **changes: object) -> Path:
    kwargs = {
        "scenario": SKEWED,
        "n_envs": 4,
        "rollout_cycles_per_env": 16,
        "training_seeds": range(1001, 1050),
        "progress_bar": False,
        "tensorboard": False,
        **changes,
    }
    return train(out_dir=out, action=action, recipe=TINY, calibration="placeholder", **kwargs).policy_path  # type: ignore[arg-type]


def test_layouts_of_the_action_designs() -> None:
    n = SKEWED.site.intersections_per_side
    homogeneous = ActionLayout.for_scenario("homogeneous", SKEWED)
    per_class = ActionLayout.for_scenario("per-class", SKEWED)
    per_gate = ActionLayout.for_scenario("per-gate", SKEWED)
    assert (homogeneous.n_actions, homogeneous.n_gate_features) == (1, 0)
    assert per_class.n_actions == 2 and per_class.classes[0] == tuple(range(2 * n, 3 * n))  # north first
    assert per_gate.n_actions == per_gate.n_gate_features == SKEWED.site.n_feeders
    assert ActionLayout.from_dict(json.loads(json.dumps(per_class.to_dict()))) == per_class
    assert ActionLayout.for_scenario("per-class", SMALL).n_actions == 1  # uniform: one class
    balanced = ActionLayout.for_scenario("balanced", SKEWED)
    assert (balanced.n_actions, balanced.n_gate_features) == (1, 0)
    env = PerimeterEnv(plant_factory("macro", SKEWED, "placeholder"), state="6d", action="balanced")
    env.reset(options={"replication_seed": 1})
    for _ in range(20):
        env.step(np.array([-1.0]))
    rates = balanced.rates(np.array([0.0]), env._observation, SKEWED, 50.0, 300.0)
    assert rates.sum() == pytest.approx(SKEWED.site.n_feeders * 175.0)  # the total of a = 0, split by the queues
    assert rates[2 * n : 3 * n].mean() > rates.mean()  # the north queues get more
    with pytest.raises(ValueError, match="action must be one of homogeneous, balanced, per-class, per-gate"):
        ActionLayout.for_scenario("per-side", SKEWED)
    with pytest.raises(ValueError, match=r"split the gates 0\.\.n-1"):
        ActionLayout("per-gate", ((0, 1), (1, 2)), (1.0, 1.0))


def test_per_class_env_passes_check_env_and_keeps_each_class_total() -> None:
    env = PerimeterEnv(plant_factory("macro", SKEWED, "placeholder"), state="6d", action="per-class")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    assert env.action_space.shape == (2,) and env.observation_space.shape == (8,)
    env.reset(options={"replication_seed": 3})
    for _ in range(15):  # let queues build
        env.step(np.array([-1.0, -1.0]))
    before = env._observation
    heavy, light = (np.asarray(c) for c in env.layout.classes)
    rates = env.layout.rates(np.array([0.5, -0.5]), before, SKEWED, 50.0, 300.0)
    assert rates[heavy].sum() == pytest.approx(len(heavy) * 237.5)  # a = 0.5 -> 237.5 veh/h per gate
    assert rates[light].sum() == pytest.approx(len(light) * 112.5)
    with pytest.raises(ValueError, match=r"action must be 2 finite number\(s\)"):
        env.step(np.array([0.1]))


@pytest.mark.parametrize("action", ["per-gate", "pi-residual", "pi-residual-homogeneous"])
def test_batched_and_single_per_gate_envs_give_the_same_episode(action: str) -> None:
    layout = ActionLayout.for_scenario(action, SKEWED, pi_gains_for(SKEWED, "placeholder"))
    vec = BatchPlantVecEnv(batch_macro_plant_factory(SKEWED, "placeholder"), 1, state="2d", action=layout)
    single = PerimeterEnv(plant_factory("macro", SKEWED, "placeholder"), state="2d", action=layout)
    states = [vec.reset_with_seeds([7])[0]]
    single_states = [single.reset(options={"replication_seed": 7})[0]]
    rng = np.random.default_rng(0)
    over = False
    while not over:  # to the episode's end (the VecEnv's terminal state is in its info)
        action = rng.uniform(-1, 1, size=layout.n_actions)
        state, _, done, info = vec.step(action[None, :])
        states.append(info[0]["terminal_observation"] if done[0] else state[0])
        single_state, _, terminated, truncated, _ = single.step(action)
        single_states.append(single_state)
        over = terminated or truncated
        assert bool(done[0]) == over
    np.testing.assert_allclose(np.array(states), np.array(single_states), rtol=1e-6, atol=1e-7)


def test_a_per_class_policy_trains_saves_and_acts_per_gate(tmp_path: Path) -> None:
    path = _train(tmp_path / "run", "per-class")
    metadata = read_metadata(path)
    assert metadata.action is not None and metadata.action.kind == "per-class"
    assert metadata.training["action"] == "per-class" and metadata.actor_dimension == 8
    with zipfile.ZipFile(path) as archive:
        assert json.loads(archive.read("perimeter_dual.json"))["format"] == 2
    controller = PPOController.from_file(path)
    first = run_episode(MacroPlant(SKEWED), controller, 2)
    again = run_episode(MacroPlant(SKEWED), PPOController.from_file(path), 2)
    assert first.summary == again.summary and first.controller_info["action"] == "per-class"
    assert first.summary.status == "completed"
    with pytest.raises(ValueError, match="use act"):
        controller.rate_for_states(np.zeros(6))
    with pytest.raises(ValueError, match="it was trained with action='per-class'"):
        _train(tmp_path / "run", "per-gate")  # resuming with another action design is refused


def test_a_zero_pi_residual_is_pi_balanced_and_its_action_moves_pi_rate() -> None:
    gains = pi_gains_for(SKEWED, "placeholder")
    layout = ActionLayout.for_scenario("pi-residual", SKEWED, gains)
    assert (layout.n_actions, layout.n_gate_features, layout.residual_veh_h) == (1, 1, 100.0)
    assert ActionLayout.from_dict(json.loads(json.dumps(layout.to_dict()))) == layout
    reference = run_episode(MacroPlant(SKEWED), build_controller("pi-balanced", SKEWED, calibration="placeholder"), 4)
    env = PerimeterEnv(plant_factory("macro", SKEWED, "placeholder"), state="6d", action=layout)
    state, _ = env.reset(options={"replication_seed": 4})
    assert state.shape == (7,) and state[-1] == 1.0  # PI's first command: every gate at the upper bound
    rates_up = []
    over = False
    while not over:
        rates_up.append(layout.rates(np.array([1.0]), env._observation, SKEWED, 50.0, 300.0, env._feedback).sum())
        state, _, terminated, truncated, info = env.step(np.array([0.0]))
        over = terminated or truncated
    assert info["tts_h"] == reference.tts_h  # a = 0 throughout: pi-balanced exactly
    pi_totals = [SKEWED.site.n_feeders * r for r in reference.series.metering_rate_veh_h]
    assert all(up >= pi - 1e-6 for up, pi in zip(rates_up, pi_totals))
    assert any(up > pi + 1.0 for up, pi in zip(rates_up, pi_totals))  # a = +1 lets in more where PI allows
    with pytest.raises(ValueError, match="needs pi_gains"):
        ActionLayout.for_scenario("pi-residual", SKEWED)
    with pytest.raises(ValueError, match="only a pi-residual action layout has pi_gains"):
        ActionLayout("balanced", layout.classes, pi_gains=gains)
    with pytest.raises(ValueError, match="pi_gains must have the fields"):
        ActionLayout.from_dict({**layout.to_dict(), "pi_gains": {"kp_per_h": 1.0}})
    with pytest.raises(ValueError, match="needs the PIFeedback"):
        layout.rates(np.array([0.0]), env._observation, SKEWED, 50.0, 300.0)


def test_a_zero_homogeneous_pi_residual_is_pi_and_its_action_moves_every_gate_alike() -> None:
    gains = pi_gains_for(SKEWED, "placeholder")
    layout = ActionLayout.for_scenario("pi-residual-homogeneous", SKEWED, gains)
    assert (layout.n_actions, layout.n_gate_features) == (1, 1)
    assert ActionLayout.from_dict(json.loads(json.dumps(layout.to_dict()))) == layout
    reference = run_episode(MacroPlant(SKEWED), build_controller("pi", SKEWED, calibration="placeholder"), 4)
    balanced = run_episode(MacroPlant(SKEWED), build_controller("pi-balanced", SKEWED, calibration="placeholder"), 4)
    env = PerimeterEnv(plant_factory("macro", SKEWED, "placeholder"), state="6d", action=layout)
    env.reset(options={"replication_seed": 4})
    over, moved = False, []
    while not over:
        down = layout.rates(np.array([-0.5]), env._observation, SKEWED, 50.0, 300.0, env._feedback)
        assert np.all(down == down[0])  # one rate for every gate
        moved.append(float(down[0]))
        _, _, terminated, truncated, info = env.step(np.array([0.0]))
        over = terminated or truncated
    assert info["tts_h"] == reference.tts_h != balanced.tts_h  # a = 0 throughout: pi exactly
    pi_rates = reference.series.metering_rate_veh_h
    assert all(m == pytest.approx(max(r - 50.0, 50.0)) for m, r in zip(moved, pi_rates))


def test_a_pi_residual_policy_trains_saves_and_records_its_pi(tmp_path: Path) -> None:
    path = _train(tmp_path / "run", "pi-residual")
    layout = read_metadata(path).action
    assert layout is not None and layout.kind == "pi-residual"
    assert layout.pi_gains == pi_gains_for(SKEWED, "placeholder")
    first = run_episode(MacroPlant(SKEWED), PPOController.from_file(path), 2)
    again = run_episode(MacroPlant(SKEWED), PPOController.from_file(path), 2)
    assert first.summary == again.summary and first.controller_info["action"] == "pi-residual"
    assert first.summary.status == "completed"


def test_a_homogeneous_policy_file_keeps_format_1(tmp_path: Path) -> None:
    path = _train(tmp_path / "run", "homogeneous", scenario=SMALL)
    with zipfile.ZipFile(path) as archive:
        doc = json.loads(archive.read("perimeter_dual.json"))
    assert doc["format"] == 1 and "action" not in doc and "action" not in doc["training"]
    assert read_metadata(path).action is None


def test_fine_tuning_keeps_the_source_action_design(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _train(tmp_path / "run", "per-class")
    args = ["train", "--plant", "macro", "--init", str(path), "--out", str(tmp_path / "ft"), "--no-progress"]
    assert main([*args, "--action", "per-gate"]) == 2
    assert "has action 'per-class'; --action is 'per-gate'" in capsys.readouterr().err


def test_train_offers_every_action_design() -> None:
    train_parser = build_parser()._subparsers._group_actions[0].choices["train"]  # type: ignore[union-attr]
    action = next(a for a in train_parser._actions if a.dest == "action")
    assert tuple(action.choices) == ACTIONS
    assert CLI_PI_RESIDUAL_ACTIONS == PI_RESIDUAL_ACTIONS


def test_a_narrower_residual_reach_moves_pi_less_and_is_kept(tmp_path: Path) -> None:
    gains = pi_gains_for(SKEWED, "placeholder")
    narrow = ActionLayout.for_scenario("pi-residual-homogeneous", SKEWED, gains, residual_veh_h=25.0)
    env = PerimeterEnv(plant_factory("macro", SKEWED, "placeholder"), state="6d", action=narrow)
    env.reset(options={"replication_seed": 4})
    for _ in range(12):
        env.step(np.array([0.0]))
    pi_rate = narrow.rates(np.array([0.0]), env._observation, SKEWED, 50.0, 300.0, env._feedback)[0]
    down = narrow.rates(np.array([-1.0]), env._observation, SKEWED, 50.0, 300.0, env._feedback)[0]
    assert down == pytest.approx(max(pi_rate - 25.0, 50.0)) and down < pi_rate
    path = _train(tmp_path / "run", "pi-residual-homogeneous", residual_veh_h=25.0)
    layout = read_metadata(path).action
    assert layout is not None and layout.residual_veh_h == 25.0
    with zipfile.ZipFile(path) as archive:
        assert json.loads(archive.read("perimeter_dual.json"))["training"]["residual_veh_h"] == 25.0
    with pytest.raises(ValueError, match=r"trained with residual_veh_h=25\.0, this call asks for 50\.0"):
        _train(tmp_path / "run", "pi-residual-homogeneous", residual_veh_h=50.0)
    default = _train(tmp_path / "default", "pi-residual-homogeneous")
    with zipfile.ZipFile(default) as archive:  # the default reach leaves the record as it was
        assert "residual_veh_h" not in json.loads(archive.read("perimeter_dual.json"))["training"]


@pytest.mark.parametrize(
    ("reach", "action", "message"),
    [
        (0.0, "pi-residual", "residual_veh_h must be a finite number > 0"),
        (float("nan"), "pi-residual", "residual_veh_h must be a finite number > 0"),
        (25.0, "per-gate", "residual_veh_h is the reach of a pi-residual action"),
    ],
)
def test_a_bad_residual_reach_is_refused(tmp_path: Path, reach: float, action: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _train(tmp_path / "run", action, residual_veh_h=reach)


def test_the_cli_refuses_a_residual_reach_without_a_pi_residual_action(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--plant", "macro", "--out", str(tmp_path / "run"), "--no-progress"]
    assert main([*args, "--residual-reach", "25"]) == 2
    refused = "--residual-reach is the reach of a new pi-residual or pi-residual-homogeneous policy"
    assert refused in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*args, "--action", "pi-residual", "--residual-reach", "-1"])
    assert "--residual-reach must be a finite number > 0; got '-1'" in capsys.readouterr().err
