"""Training that cannot mislabel (issue 33, rows 1-4): a macro run in pieces is the uninterrupted
run; a folder belongs to one config; one training at a time writes to a folder; a budget too
small for one PPO update is refused."""

from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

import torch
from stable_baselines3 import PPO

from perimeter_dual.cli import main
from perimeter_dual.core import Scenario
from perimeter_dual.rl.checkpoint import CONFIG_FILE, FolderLock
from perimeter_dual.rl.config import DEFAULT_RECIPE, TrainConfig, TrainConfigError
from perimeter_dual.rl.trainer import TrainResult, train

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, endogenous_trips=2500.0, exogenous_trips=1500.0)
RECIPE = DEFAULT_RECIPE.replace(episodes_per_batch=4, net_arch=(16, 16), n_epochs=2, minibatch_size=32)
RUN = {
    "scenario": SMALL,
    "n_envs": 4,
    "rollout_cycles_per_env": 16,
    "training_seeds": range(1001, 1050),
    "progress_bar": False,
    "tensorboard": False,
    "calibration": "placeholder",
    "state": "1d",
}


def _train(out: Path, episodes: int, **changes: object) -> TrainResult:
    recipe = RECIPE.replace(episodes=episodes, **changes.pop("recipe", {}))  # type: ignore[arg-type]
    return train(out_dir=out, recipe=recipe, **{**RUN, **changes})


def _parameters(path: Path) -> list[torch.Tensor]:
    return [p.detach().clone() for p in PPO.load(path, device="cpu").policy.parameters()]


@pytest.mark.parametrize("randomise", ["none", "demand"])
def test_a_macro_run_in_pieces_is_the_uninterrupted_run(tmp_path: Path, randomise: str) -> None:
    """Row 1: the batched macro plant's checkpoint keeps its cohorts' running episodes (seeds,
    variants, actions), and the resumed run replays them: the same counts, evaluations and policy."""
    run = {"eval_seeds": (1,), "randomise": randomise, "recipe": {"eval_every_updates": 2}}
    whole = _train(tmp_path / "whole", 12, **run)
    first = _train(tmp_path / "pieces", 12, stop_after_episodes=5, **run)
    assert not first.complete and first.updates < whole.updates
    state = json.loads((tmp_path / "pieces" / "checkpoint.json").read_text())
    assert any(c["actions"] for c in state["batch_in_flight"]["cohorts"])  # stopped mid-episode
    pieces = _train(tmp_path / "pieces", 12, **run)
    assert pieces.resumed and (pieces.episodes, pieces.timesteps, pieces.updates) == (
        whole.episodes,
        whole.timesteps,
        whole.updates,
    )
    for a, b in zip(_parameters(whole.policy_path), _parameters(pieces.policy_path), strict=True):
        assert torch.equal(a, b)
    assert [e["mean_tts_h"] for e in pieces.evaluations] == [e["mean_tts_h"] for e in whole.evaluations]


def test_a_folder_belongs_to_one_config(tmp_path: Path) -> None:
    """Rows 2: resuming, or asking a finished folder, with another seed or gamma is refused with
    the fields named; the budget may change; the folder records its config."""
    first = _train(tmp_path / "run", 8, stop_after_episodes=4)
    assert json.loads((tmp_path / "run" / CONFIG_FILE).read_text())["gamma"] == 0.9
    with pytest.raises(ValueError, match=r"another training config \(gamma 0\.9 -> 0\.5; seed 1 -> 7\)"):
        _train(tmp_path / "run", 8, seed=7, recipe={"gamma": 0.5})
    done = _train(tmp_path / "run", 10)  # a larger budget goes on
    assert done.complete and done.updates > first.updates
    policy = done.policy_path.read_bytes()
    for changes, field in (({"seed": 2}, "seed 1 -> 2"), ({"recipe": {"gamma": 0.8}}, "gamma 0.9 -> 0.8")):
        with pytest.raises(ValueError, match=field):
            _train(tmp_path / "run", 10, **changes)  # type: ignore[arg-type]
    assert done.policy_path.read_bytes() == policy


def _hold_lock(
    folder: str, ready: multiprocessing.synchronize.Event, release: multiprocessing.synchronize.Event
) -> None:
    lock = FolderLock(Path(folder)).acquire()
    ready.set()
    release.wait(30)
    lock.release()


def test_one_training_at_a_time_writes_to_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Row 3: while another process trains into --out, a second training there is refused in one
    line; a lock left by a dead process does not stick."""
    out = tmp_path / "run"
    out.mkdir()
    context = multiprocessing.get_context("spawn")
    ready, release = context.Event(), context.Event()
    holder = context.Process(target=_hold_lock, args=(str(out), ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        with pytest.raises(RuntimeError, match="another training writes to it now"):
            _train(out, 4)
        argv = ["train", "--plant", "macro", "--episodes", "25", "--out", str(out), "--no-progress"]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "another training writes to it now" in err
    finally:
        release.set()
        holder.join(30)
    ready, never = context.Event(), context.Event()
    killed = context.Process(target=_hold_lock, args=(str(out), ready, never))
    killed.start()
    assert ready.wait(30)
    killed.kill()  # dies holding the lock
    killed.join(30)
    assert _train(out, 4).episodes >= 4


def test_a_budget_too_small_for_one_update_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Row 4: --episodes 25 --envs 1000 would stop before an update collects its 3,000 transitions."""
    argv = ["train", "--plant", "macro", "--episodes", "25", "--envs", "1000", "--out", str(tmp_path / "x")]
    assert main([*argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--episodes 25 is too small for one PPO update" in err
    assert "1000 envs x 3 cycles = 3000 transitions" in err and "--episodes >= 31" in err
    with pytest.raises(TrainConfigError, match="episodes 2 is too small") as refused:
        TrainConfig(
            out_dir=tmp_path, recipe=RECIPE.replace(episodes=2), n_envs=8, rollout_cycles_per_env=16, scenario=SMALL
        )
    assert refused.value.field == "episodes"
