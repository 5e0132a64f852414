"""Training rollouts on Ray (a local Ray with 2 CPUs, the 2x2-block SUMO scenario): the same
trajectories and policy as local worker processes, and workers that die mid-episode."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

import torch
from stable_baselines3.common.vec_env import SubprocVecEnv

from perimeter_dual.core import Scenario
from perimeter_dual.core.site import GridSite
from perimeter_dual.rl import PPOController, train
from perimeter_dual.rl.ray_vec_env import RayVecEnv
from perimeter_dual.rl.spaces import ObservationScales
from perimeter_dual.rl.training import DEFAULT_RECIPE, WORKER_EVENTS_FILE, _EnvFactory

pytestmark = pytest.mark.micro

SMALL = Scenario(
    name="micro-test", site=GridSite(grid_blocks=2, n_inner_od_points=10), demand_scale=0.05, episode_cap_s=3 * 3600.0
)
TINY = {"scenario": SMALL, "state": "2d", "n_envs": 2, "rollout_cycles_per_env": 24, "progress_bar": False}
TINY_RECIPE = DEFAULT_RECIPE.replace(episodes_per_batch=2, net_arch=(16, 16), n_epochs=2, minibatch_size=16)


def _env_fns(plant: str = "micro") -> list[_EnvFactory]:
    return [_EnvFactory(plant, SMALL, "2d", (1, 2, 3), ObservationScales.for_scenario(SMALL)) for _ in range(2)]


def _rollout(venv, steps: int, kill_at: int | None = None, hang_at: int | None = None) -> tuple[np.ndarray, ...]:
    """Observations, rewards and dones of ``steps`` random actions from seed 7 (actor 0 killed at
    ``kill_at``; one worker process stopped, as a stalled SUMO, at ``hang_at``)."""
    import ray

    venv.seed(7)
    observations, rewards, dones = [venv.reset()], [], []
    rng = np.random.default_rng(0)
    for k in range(steps):
        if k == kill_at:
            ray.kill(venv.actors[0])
        if k == hang_at:
            os.kill(min(_ray_worker_pids()), signal.SIGSTOP)
        actions = rng.uniform(-1, 1, size=(2, 1)).astype(np.float32)
        o, r, d, _ = venv.step(actions)
        observations.append(o)
        rewards.append(r)
        dones.append(d)
    return np.array(observations), np.array(rewards), np.array(dones)


@pytest.mark.ray
@pytest.mark.slow  # four 100-step rollouts, a killed and a hung worker waited out (107 s here under load)
@pytest.mark.timeout(1200)
def test_ray_steps_as_worker_processes_do_and_a_killed_worker_is_replayed_or_its_episode_lost() -> None:
    steps = 100  # the 2x2 scenario's episodes end in about 85 cycles: an automatic reset included
    local = SubprocVecEnv(_env_fns(), start_method="spawn")
    try:
        reference = _rollout(local, steps)
    finally:
        local.close()
    assert reference[2].any(), "the rollout must cross an automatic reset"

    venv = RayVecEnv(_env_fns())
    try:
        for got in (_rollout(venv, steps), _rollout(venv, steps, kill_at=90)):
            assert all(np.array_equal(a, b) for a, b in zip(reference, got, strict=True))
        assert [(e["env"], e["outcome"], e["steps_into_episode"] > 0) for e in venv.events] == [(0, "replayed", True)]
        assert "ActorDiedError" in venv.events[0]["error"]
        venv.step_timeout_s = 5.0
        hung = _rollout(venv, steps, hang_at=50)
        assert all(np.array_equal(a, b) for a, b in zip(reference, hung, strict=True))
        assert venv.events[1]["outcome"] == "replayed" and "hung worker" in venv.events[1]["error"]
        venv.step_timeout_s = 600.0

        # With no retries, the killed worker's episode is lost: a truncated transition, reported.
        venv.max_retries = 0
        venv.seed(7)
        venv.reset()
        venv.step(np.zeros((2, 1), dtype=np.float32))
        import ray

        ray.kill(venv.actors[1])
        _, rewards, dones, infos = venv.step(np.zeros((2, 1), dtype=np.float32))
        assert dones[1] and rewards[1] == 0.0 and infos[1]["lost_episode"] and infos[1]["TimeLimit.truncated"]
        assert venv.events[-1]["outcome"] == "lost" and venv.events[-1]["env"] == 1
        o, _, _, _ = venv.step(np.zeros((2, 1), dtype=np.float32))  # the new worker steps its next episode
        assert np.all(np.isfinite(o))
    finally:
        venv.close()


def _parameters(policy_path: Path) -> list[torch.Tensor]:
    return [p.detach().clone() for p in PPOController.from_file(policy_path).policy.parameters()]


@pytest.mark.ray
@pytest.mark.slow  # 49 s here: four small SUMO trainings, two of them on Ray
@pytest.mark.timeout(1200)
def test_training_on_ray_gives_the_policy_of_training_in_worker_processes(tmp_path: Path) -> None:
    results = {
        v: train(out_dir=tmp_path / v, plant="micro", recipe=TINY_RECIPE.replace(episodes=4), vectorisation=v, **TINY)
        for v in ("subprocess", "ray")
    }
    assert results["ray"].updates == results["subprocess"].updates >= 1
    assert results["ray"].episodes == results["subprocess"].episodes
    ray_params, local_params = (_parameters(results[v].policy_path) for v in ("ray", "subprocess"))
    assert all(torch.equal(a, b) for a, b in zip(ray_params, local_params, strict=True))
    assert results["ray"].worker_events == [] and not (tmp_path / "ray" / WORKER_EVENTS_FILE).exists()
    # Stopped after its first update and resumed, on Ray: SUMO replays the episodes that were
    # running, and the run ends with the same policy.
    pieces = {"out_dir": tmp_path / "pieces", "plant": "micro", "vectorisation": "ray", **TINY}
    first = train(recipe=TINY_RECIPE.replace(episodes=4), stop_after_episodes=1, **pieces)
    in_flight = json.loads((tmp_path / "pieces" / "checkpoint.json").read_text())["envs_in_flight"]
    assert first.updates < results["ray"].updates and any(r["actions"] for r in in_flight)
    rest = train(recipe=TINY_RECIPE.replace(episodes=4), **pieces)
    assert rest.resumed and rest.updates == results["ray"].updates
    assert all(torch.equal(a, b) for a, b in zip(_parameters(rest.policy_path), local_params, strict=True))
    for result in results.values():  # where the wall time went: SUMO (2 envs side by side), the updates
        t = result.timing
        # The first reset of each env runs in SB3's setup, before the first rollout: its SUMO time
        # is in plant_s but not in collect_s (under load it can exceed the rollouts' own time).
        assert 0 < t["plant_s"] / 2 <= result.wall_s and 0 < t["collect_s"] <= result.wall_s
        assert 0 < t["update_s"] < result.wall_s


def _ray_worker_pids() -> list[int]:
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                command = Path(f"/proc/{entry}/cmdline").read_bytes()
            except OSError:
                continue
            if command.startswith(b"ray::_EnvWorker"):
                pids.append(int(entry))
    return pids


def _kill_one_worker_once_stepping(killed: list[int], timeout_s: float = 120.0) -> None:
    """SIGKILL one env worker (as a segfault would) a few seconds after the workers are up."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        pids = _ray_worker_pids()
        if len(pids) == 2:
            time.sleep(3.0)  # into the first rollout
            os.kill(min(pids), signal.SIGKILL)
            killed.append(min(pids))
            return
        time.sleep(0.2)


@pytest.mark.ray
@pytest.mark.slow  # a Ray training with a worker killed and its episode replayed (28 s here under load)
@pytest.mark.timeout(1200)
def test_training_survives_a_worker_killed_mid_episode_and_reports_it(tmp_path: Path) -> None:
    killed: list[int] = []
    killer = threading.Thread(target=_kill_one_worker_once_stepping, args=(killed,), daemon=True)
    killer.start()
    recipe = TINY_RECIPE.replace(episodes=6)
    result = train(out_dir=tmp_path / "ray", plant="micro", recipe=recipe, vectorisation="ray", **TINY)
    killer.join()
    assert killed, "no Ray env worker was found to kill"
    assert result.episodes >= recipe.episodes and result.policy_path.is_file()
    events = json.loads((tmp_path / "ray" / WORKER_EVENTS_FILE).read_text())
    assert events == result.worker_events and len(events) >= 1
    assert all(e["outcome"] == "replayed" for e in events)  # nothing lost: the episode was replayed


def test_ray_address_needs_ray_vectorisation_and_meso_trains(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="ray_address needs vectorisation 'ray'"):
        train(out_dir=tmp_path / "x", plant="micro", recipe=TINY_RECIPE, ray_address="auto", **TINY)
    result = train(out_dir=tmp_path / "meso", plant="meso", recipe=TINY_RECIPE.replace(episodes=2), **TINY)
    assert result.episodes >= 2 and result.updates >= 1
