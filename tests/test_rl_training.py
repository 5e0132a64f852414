"""Training, saving, loading, resuming and fine-tuning PPO on a small macro scenario; policy figures."""

from __future__ import annotations

import dataclasses
import json
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy

from macro.plant import MacroPlant
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode
from perimeter_dual.rl import (
    PPOController,
    TrainResult,
    check_1d_shape,
    plot_policy,
    policy_rates_veh_h,
    read_metadata,
    train,
)
from perimeter_dual.rl.policy import PrivilegedCriticPolicy
from perimeter_dual.rl.policy_io import METADATA_MEMBER, METADATA_SHA256, metadata_sha256
from perimeter_dual.rl.spaces import policy_input
from perimeter_dual.rl.training import DEFAULT_RECIPE, Recipe, actor_parameters

RECIPE_FIELDS = {f.name for f in dataclasses.fields(Recipe)}
SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, endogenous_trips=2500.0, exogenous_trips=1500.0)
TINY = {
    "scenario": SMALL,
    "episodes_per_batch": 4,
    "n_envs": 4,
    "rollout_cycles_per_env": 16,
    "net_arch": (16, 16),
    "n_epochs": 2,
    "minibatch_size": 32,
    "training_seeds": range(1001, 1050),
    "progress_bar": False,
}


def _train(out: Path, episodes: int, **changes: object) -> TrainResult:
    """train() with the TINY settings: recipe fields go into the recipe, the rest to the run."""
    kwargs = {**TINY, **changes}
    recipe = {k: kwargs.pop(k) for k in list(kwargs) if k in RECIPE_FIELDS}
    return train(out_dir=out, recipe=DEFAULT_RECIPE.replace(episodes=episodes, **recipe), **kwargs)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> TrainResult:
    return _train(tmp_path_factory.mktemp("ppo") / "run", 12, state="6d", eval_seeds=(1, 2), eval_every_updates=2)


def test_training_writes_policy_checkpoint_logs_and_evaluations(trained: TrainResult) -> None:
    out = trained.out_dir
    assert trained.policy_path == out / "policy.zip" and trained.policy_path.is_file()
    assert trained.episodes >= 12 and trained.timesteps > 0 and trained.updates >= 1 and not trained.resumed
    assert (out / "checkpoint.zip").is_file()
    state = json.loads((out / "checkpoint.json").read_text())
    assert state["timesteps"] == trained.timesteps and state["episodes"] == trained.episodes
    assert any((out / "tensorboard").rglob("events.out.tfevents.*"))
    evaluations = json.loads((out / "evaluations.json").read_text())
    assert evaluations and evaluations[-1]["seeds"] == [1, 2] and evaluations[-1]["timesteps"] == trained.timesteps
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporaries
    metadata = read_metadata(trained.policy_path)
    assert metadata.state == "6d" and metadata.training["plant"] == "macro"
    assert metadata.normaliser.count > 0 and len(metadata.normaliser.mean) == 6 + 3
    assert metadata.critic_features == ("time", "inner_backlog", "feeder_queue")


def test_ppo_controller_runs_an_episode_deterministically(trained: TrainResult) -> None:
    controller = PPOController.from_file(trained.policy_path)
    first = run_episode(MacroPlant(SMALL), controller, 1)
    second = run_episode(MacroPlant(SMALL), controller, 1)
    assert first.controller == "ppo" and first.summary.trips_completed > 0
    rates = np.array(first.series.metering_rate_veh_h)
    assert np.all((rates >= SMALL.min_rate_veh_h) & (rates <= SMALL.max_rate_veh_h))
    assert first.tts_h == second.tts_h and first.summary.clipped_actions == 0
    # The controller applies the saved normaliser and the policy's mean action.
    from stable_baselines3 import PPO

    model = PPO.load(trained.policy_path, device="cpu")
    metadata = read_metadata(trained.policy_path)
    plant = MacroPlant(SMALL)
    obs = plant.reset(1)
    for _ in range(5):
        obs = plant.step(np.full(SMALL.site.n_feeders, 100.0))
    # With the observation's own critic features (the controller pads zeros: the actor ignores them).
    x = metadata.normaliser.apply(policy_input(obs, "6d", metadata.scales, SMALL, critic_state=True)[None])
    with torch.no_grad():
        mean_action = model.policy.get_distribution(torch.as_tensor(x)).distribution.mean.numpy()[0, 0]
    controller.reset(SMALL)
    expected = 50.0 + 0.5 * (np.clip(mean_action, -1, 1) + 1.0) * 250.0
    np.testing.assert_allclose(controller.act(obs), np.full(SMALL.site.n_feeders, expected), rtol=1e-5)


def test_resume_continues_the_step_and_episode_counts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Without TensorBoard nothing is written outside the run's folder (SB3's default logger
    # would make an empty folder under the system's temporary directory on every learn()).
    system_tmp = tmp_path / "system-tmp"
    system_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(system_tmp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    first = _train(tmp_path / "run", 6, state="1d", tensorboard=False)
    second = _train(tmp_path / "run", 14, state="1d", tensorboard=False)
    assert second.resumed and second.episodes >= 14
    assert second.timesteps > first.timesteps and second.updates > first.updates
    # The resumed call only collected what the first had not: fewer steps than the total.
    steps_per_update = TINY["n_envs"] * TINY["rollout_cycles_per_env"]  # type: ignore[operator]
    assert second.timesteps - first.timesteps <= (second.updates - first.updates + 1) * steps_per_update
    assert second.wall_s_total > first.wall_s_total
    # Called again with a budget it has reached, it trains no more and returns the same policy,
    # its file untouched (results stored under the file's SHA-256 stay current).
    policy_bytes = second.policy_path.read_bytes()
    third = _train(tmp_path / "run", 14, state="1d", tensorboard=False)
    assert third.policy_path.read_bytes() == policy_bytes
    assert third.resumed and (third.episodes, third.timesteps, third.updates) == (
        second.episodes,
        second.timesteps,
        second.updates,
    )
    with pytest.raises(ValueError, match="cannot resume"):
        _train(tmp_path / "run", 20, state="2d", tensorboard=False)
    assert list(system_tmp.glob("SB3-*")) == []


def test_a_run_in_pieces_stops_between_updates_and_goes_on_to_its_budget(tmp_path: Path) -> None:
    run = {"state": "1d", "tensorboard": False, "eval_seeds": (1,), "eval_every_updates": 1}
    first = _train(tmp_path / "run", 16, stop_after_episodes=4, **run)
    assert not first.complete and first.budget_episodes == 16 and 4 <= first.episodes < 16
    training = read_metadata(first.policy_path).training
    assert (training["episodes"], training["episodes_budget"]) == (first.episodes, 16)
    # and every result of the partial policy says so
    trained = PPOController.from_file(first.policy_path).info()["trained"]
    assert trained == {"plant": "macro", "episodes": first.episodes, "episodes_budget": 16}
    # It stopped right after an update, whose evaluation is the last: no evaluation is repeated.
    assert len(first.evaluations) == first.updates
    assert len({e["timesteps"] for e in first.evaluations}) == len(first.evaluations)
    again = _train(tmp_path / "run", 16, stop_after_episodes=4, **run)  # reached: nothing more to do
    assert (again.episodes, again.updates) == (first.episodes, first.updates) and not again.complete
    rest = _train(tmp_path / "run", 16, **run)
    assert rest.resumed and rest.complete and rest.episodes >= 16 and rest.updates > first.updates
    with pytest.raises(ValueError, match="stop_after_episodes must be an integer >= 1"):
        _train(tmp_path / "bad", 16, stop_after_episodes=0, **run)


def _parameters(path: Path) -> list[torch.Tensor]:
    return [p.detach().clone() for p in PPO.load(path, device="cpu").policy.parameters()]


def test_a_sumo_style_run_in_pieces_is_the_uninterrupted_run(tmp_path: Path) -> None:
    """Envs in worker processes (here in-process, "serial"): the checkpoint keeps every env's
    running episode, and the resumed run replays it and goes on with the same random draws, so
    that stopping anywhere gives the policy of the run that never stopped."""
    run = {"state": "1d", "tensorboard": False, "vectorisation": "serial", "n_envs": 2, "eval_seeds": (1,)}
    whole = _train(tmp_path / "whole", 10, eval_every_updates=2, **run)
    first = _train(tmp_path / "pieces", 10, stop_after_episodes=3, eval_every_updates=2, **run)
    state = json.loads((tmp_path / "pieces" / "checkpoint.json").read_text())
    assert len(state["envs_in_flight"]) == 2 and any(r["actions"] for r in state["envs_in_flight"])  # mid-episode
    assert state["timesteps"] == first.timesteps and state["episodes"] == first.episodes
    pieces = _train(tmp_path / "pieces", 10, eval_every_updates=2, **run)
    assert pieces.resumed and (pieces.episodes, pieces.timesteps, pieces.updates) == (
        whole.episodes,
        whole.timesteps,
        whole.updates,
    )
    for a, b in zip(_parameters(whole.policy_path), _parameters(pieces.policy_path), strict=True):
        assert torch.equal(a, b)
    assert [e["mean_tts_h"] for e in pieces.evaluations] == [e["mean_tts_h"] for e in whole.evaluations]


def test_a_policy_file_behind_its_checkpoint_is_rewritten(tmp_path: Path) -> None:
    run = {"state": "1d", "tensorboard": False}
    first = _train(tmp_path / "run", 16, stop_after_episodes=4, **run)
    older = first.policy_path.read_bytes()
    second = _train(tmp_path / "run", 16, stop_after_episodes=8, **run)
    first.policy_path.write_bytes(older)  # as if the second call had been killed after its checkpoint
    again = _train(tmp_path / "run", 16, stop_after_episodes=8, **run)
    assert (again.episodes, again.timesteps) == (second.episodes, second.timesteps)
    assert read_metadata(again.policy_path).training["timesteps"] == second.timesteps
    assert not torch.equal(_parameters(again.policy_path)[0], _parameters_of(older, tmp_path)[0])


def _parameters_of(policy_bytes: bytes, folder: Path) -> list[torch.Tensor]:
    path = folder / "older.zip"
    path.write_bytes(policy_bytes)
    return _parameters(path)


def test_an_env_resumes_its_episode_from_its_record() -> None:
    from perimeter_dual.rl.env import PerimeterEnv
    from perimeter_dual.rl.plants import plant_factory

    def env() -> PerimeterEnv:
        return PerimeterEnv(plant_factory("macro", SMALL, "placeholder"), replication_seeds=range(1001, 1050))

    original = env()
    original.reset(seed=7)
    for a in (0.5, -0.25, 1.0):
        where = original.step(np.array([a], dtype=np.float32))[0]
    record = json.loads(json.dumps(original.in_flight()))
    copy = env()
    observation, _ = copy.reset(seed=99, options={"resume": record})
    np.testing.assert_array_equal(observation, where)
    assert copy.replication_seed == original.replication_seed and copy.in_flight() == original.in_flight()
    for a in (-1.0, 0.0):
        mine, theirs = copy.step(np.array([a])), original.step(np.array([a]))
        np.testing.assert_array_equal(mine[0], theirs[0])
        assert mine[1:4] == theirs[1:4]
    copy.reset(), original.reset()  # the generators go on alike: the next episode is the same
    assert copy.replication_seed == original.replication_seed
    with pytest.raises(ValueError, match="must be an in_flight"):
        copy.reset(options={"resume": {"replication_seed": 3}})
    with pytest.raises(ValueError, match="takes no other option"):
        copy.reset(options={"resume": record, "replication_seed": 3})


def _forget_episodes_in_flight(checkpoint: Path) -> None:
    """Make ``checkpoint`` one of an earlier version: without its envs' episodes."""
    with zipfile.ZipFile(checkpoint) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    doc = json.loads(members[METADATA_MEMBER])
    for key in ("envs_in_flight", "running_returns", "random_generators"):
        del doc["training"]["checkpoint"][key]
    doc[METADATA_SHA256] = metadata_sha256(doc)  # as that version would have written it
    members[METADATA_MEMBER] = json.dumps(doc).encode()
    with zipfile.ZipFile(checkpoint, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def test_a_resumed_run_of_an_earlier_checkpoint_draws_new_replication_seeds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A checkpoint without its envs' episodes (an earlier version's): SB3's load seeds the envs
    again, and a resumed run must not replay the first piece's replication seeds."""
    from perimeter_dual.rl.env import PerimeterEnv

    drawn: list[int] = []
    reset = PerimeterEnv.reset

    def recording_reset(self: PerimeterEnv, **kwargs: object) -> object:
        out = reset(self, **kwargs)  # type: ignore[arg-type]
        drawn.append(self.replication_seed)
        return out

    monkeypatch.setattr(PerimeterEnv, "reset", recording_reset)
    run = {"state": "1d", "tensorboard": False, "vectorisation": "serial", "n_envs": 2}
    first = _train(tmp_path / "run", 12, stop_after_episodes=2, **run)
    first_seeds, drawn[:] = list(drawn), []
    _forget_episodes_in_flight(tmp_path / "run" / "checkpoint.zip")
    _train(tmp_path / "run", 12, stop_after_episodes=first.episodes + 2, **run)
    assert drawn[:2] != first_seeds[:2], (first_seeds, drawn)


def test_training_on_the_calibrated_macro_plant(tmp_path: Path) -> None:
    """The env's plant is the calibrated model: the policy records it, and a resume with another model is refused."""
    from macro.calibration_file import SHIPPED_CALIBRATION
    from perimeter_dual.rl.training import batch_tts_h

    result = _train(tmp_path / "cal", 4, state="1d", tensorboard=False, calibration=SHIPPED_CALIBRATION)
    training = read_metadata(result.policy_path).training
    assert training["calibration"] == str(SHIPPED_CALIBRATION)
    assert training["region_model_fingerprint"] is not None
    with pytest.raises(ValueError, match="region_model_fingerprint"):
        _train(tmp_path / "cal", 8, state="1d", tensorboard=False, calibration="placeholder")
    # the calibrated plant is another plant: the same policy gives another TTS
    controller = PPOController.from_file(result.policy_path)
    calibrated = batch_tts_h(controller, SMALL, [1], str(SHIPPED_CALIBRATION))
    placeholder = batch_tts_h(controller, SMALL, [1], "placeholder")
    assert batch_tts_h(controller, SMALL, [1]).tolist() == calibrated.tolist()  # the default: shipped
    assert abs(calibrated[0] - placeholder[0]) > 1.0


def test_fine_tuning_starts_from_the_saved_policy(trained: TrainResult, tmp_path: Path) -> None:
    source = read_metadata(trained.policy_path)
    other = SMALL.replace(demand_scale=1.3)  # the states keep the source's scales on another scenario
    tuned = _train(
        tmp_path / "tuned", 4, state="6d", scenario=other, init_policy=trained.policy_path, tensorboard=False
    )
    metadata = read_metadata(tuned.policy_path)
    # The normaliser went on from the source's statistics instead of starting at zero.
    assert metadata.normaliser.count > source.normaliser.count
    assert metadata.scales == source.scales
    assert metadata.training["init_policy"] == str(trained.policy_path)
    assert metadata.training["scenario"]["demand_scale"] == 1.3
    with pytest.raises(ValueError, match="state"):
        _train(tmp_path / "bad", 4, state="1d", init_policy=trained.policy_path, tensorboard=False)
    # Fine-tuning explores as much as the source did at the end of its training, at a fixed noise.
    source_log_std = PPO.load(trained.policy_path, device="cpu").policy.log_std.item()
    tuned_policy = PPO.load(tuned.policy_path, device="cpu").policy
    assert tuned_policy.log_std.item() == pytest.approx(source_log_std)
    assert metadata.training["log_std_init"] == metadata.training["log_std_final"] == pytest.approx(source_log_std)


def _actor_and_critic_weights(path: Path) -> tuple[torch.Tensor, torch.Tensor]:
    policy = PPO.load(path, device="cpu").policy
    actor = torch.cat([p.detach().flatten() for p in actor_parameters(policy)])
    critic = torch.cat(
        [p.detach().flatten() for m in (policy.mlp_extractor.value_net, policy.value_net) for p in m.parameters()]
    )
    return actor, critic


def test_critic_warmup_trains_the_critic_only(trained: TrainResult, tmp_path: Path) -> None:
    source_actor, source_critic = _actor_and_critic_weights(trained.policy_path)
    # Every update of this run is a warm-up one: the actor is the source's, the critic moved.
    warm = _train(
        tmp_path / "warm", 8, state="6d", init_policy=trained.policy_path, tensorboard=False, critic_warmup_updates=50
    )
    assert warm.updates >= 1
    actor, critic = _actor_and_critic_weights(warm.policy_path)
    assert torch.equal(actor, source_actor) and not torch.allclose(critic, source_critic)
    # With one warm-up update out of several, the actor moves after it.
    after = _train(
        tmp_path / "after", 12, state="6d", init_policy=trained.policy_path, tensorboard=False, critic_warmup_updates=1
    )
    assert after.updates >= 2 and not torch.equal(_actor_and_critic_weights(after.policy_path)[0], source_actor)
    assert read_metadata(after.policy_path).training["critic_warmup_updates"] == 1
    with pytest.raises(ValueError, match="critic_warmup_updates"):
        _train(tmp_path / "bad", 4, state="6d", critic_warmup_updates=-1)


def test_the_actor_reads_the_state_and_the_critic_also_the_critic_features(trained: TrainResult) -> None:
    policy = PPO.load(trained.policy_path, device="cpu").policy
    assert isinstance(policy, PrivilegedCriticPolicy) and policy.actor_state_dim == 6
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.uniform(-1, 1, size=(5, 9)), dtype=torch.float32)
    y = x.clone()
    y[:, 6:] = torch.as_tensor(rng.uniform(-1, 1, size=(5, 3)), dtype=torch.float32)
    with torch.no_grad():
        same_actions = torch.equal(policy.get_distribution(x).mode(), policy.get_distribution(y).mode())
        values_differ = not torch.allclose(policy.predict_values(x), policy.predict_values(y))
    assert same_actions and values_differ
    # Without the privileged critic the input is the study's state.
    plain = _train(trained.out_dir.parent / "plain", 4, state="2d", tensorboard=False, privileged_critic=False)
    assert read_metadata(plain.policy_path).critic_features == ()
    assert PPOController.from_file(plain.policy_path).rate_for_states(np.array([0.1, 0.0])).shape == ()


def test_exploration_noise_and_learning_rate_follow_their_schedules(trained: TrainResult, tmp_path: Path) -> None:
    # The default run anneals the log standard deviation from 0 to -2 and the learning rate
    # from 5e-4 to 2.5e-5 over its budget: the saved policy sits near the ends of both.
    model = PPO.load(trained.policy_path, device="cpu")
    training = read_metadata(trained.policy_path).training
    fraction = (trained.episodes - TINY["episodes_per_batch"]) / 12  # the last update's share of the budget
    assert training["log_std_init"] == 0.0 and training["log_std_final"] == -2.0
    assert -2.0 <= model.policy.log_std.item() <= -2.0 * min(fraction, 1.0) + 1e-6
    assert model.learning_rate < 5e-4
    # Learned noise (None) is SB3's: it starts at log_std_init and moves with the gradient.
    learned = _train(tmp_path / "learned", 8, state="1d", tensorboard=False, log_std_final=None)
    assert PPO.load(learned.policy_path, device="cpu").policy.log_std.item() != pytest.approx(-2.0, abs=0.5)
    with pytest.raises(ValueError, match="learning_rate_final"):
        _train(tmp_path / "bad", 4, state="1d", learning_rate_final=1e-3)
    with pytest.raises(ValueError, match="log_std_final"):
        _train(tmp_path / "bad", 4, state="1d", log_std_final=float("nan"))


def test_policy_figures_for_every_state_design(trained: TrainResult, tmp_path: Path) -> None:
    controller = PPOController.from_file(trained.policy_path)
    path = plot_policy(controller, tmp_path / "fig" / "policy_6d.png", scenario=SMALL)
    assert path.is_file() and path.stat().st_size > 1000
    rates = policy_rates_veh_h(controller, np.linspace(0, 100, 11), feeder_density_veh_km=50.0)
    assert rates.shape == (11,) and np.all((rates >= 50) & (rates <= 300))
    for design in ("1d", "2d"):
        small = PPOController(
            _untrained_policy(int(design[0])),
            state=design,
            scales=controller.scales,
            normaliser=controller.normaliser.identity(int(design[0])),
            min_rate_veh_h=50.0,
            max_rate_veh_h=300.0,
        )
        out = plot_policy(small, tmp_path / f"policy_{design}.png", scenario=SMALL)
        assert out.is_file() and out.stat().st_size > 1000


def _untrained_policy(dim: int) -> ActorCriticPolicy:
    return ActorCriticPolicy(
        gym.spaces.Box(0.0, 1.0, shape=(dim,), dtype=np.float32),
        gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32),
        lambda _: 1e-3,
        net_arch=[8],
    )


def test_1d_shape_check_accepts_the_study_shape_and_rejects_others() -> None:
    d = np.linspace(0.0, 120.0, 121)
    study = np.clip(300.0 - (d - 20.0) / 40.0 * 250.0, 50.0, 300.0)
    shape = check_1d_shape(d, study, min_rate_veh_h=50.0, max_rate_veh_h=300.0)
    assert shape.is_study_shape
    assert shape.threshold_low_veh_km == pytest.approx(20.0, abs=1.0)
    assert shape.threshold_high_veh_km == pytest.approx(60.0, abs=1.0)
    bump = study.copy()
    bump[70:80] += 30.0
    assert not check_1d_shape(d, bump, min_rate_veh_h=50.0, max_rate_veh_h=300.0).is_study_shape
    never_min = np.clip(study, 120.0, None)
    assert not check_1d_shape(d, never_min, min_rate_veh_h=50.0, max_rate_veh_h=300.0).is_study_shape
    assert not check_1d_shape(d, study[::-1], min_rate_veh_h=50.0, max_rate_veh_h=300.0).is_study_shape
    # A slow climb (1 veh/h per grid point) from 240 to 300 veh/h is a rise of 60, not of 1.
    climb = study.copy()
    climb[:61] = np.minimum(240.0 + d[:61], 300.0)
    slow = check_1d_shape(d, climb, min_rate_veh_h=50.0, max_rate_veh_h=300.0)
    assert slow.max_increase_veh_h == pytest.approx(60.0) and not slow.is_study_shape


def test_learning_curves_draw_every_run_and_refuse_an_empty_panel(tmp_path: Path) -> None:
    from perimeter_dual.rl.figures import plot_learning_curves

    curve = [{"episodes": 0, "mean_tts_h": 2100.0}, {"episodes": 40, "mean_tts_h": 2050.0}]
    path = plot_learning_curves(
        {"meso": {"a": curve, "b": curve[:1]}, "micro": {"c": curve}},
        tmp_path / "curves.png",
        references_h={"meso": {"PI": 2000.0}},
    )
    assert path.is_file() and path.stat().st_size > 0
    with pytest.raises(ValueError, match="at least one run"):
        plot_learning_curves({"meso": {}}, tmp_path / "empty.png")
