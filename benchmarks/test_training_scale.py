"""Learning on SUMO at scale: what a SUMO episode's reset costs, training throughput on 1 and 2
workers (local processes and Ray actors), and a projection of 1,200 micro episodes on a cluster.

Reset cost: one micro episode of the default scenario under PI, timed in its phases (sampling
and writing the trips, ``libsumo.start``, the control cycles, the end: closing SUMO and reading
its tripinfo). A ``libsumo.load`` of the next episode's files into the running SUMO is timed
beside a fresh start. Asserted: the reset and the end together are under 2 % of the episode (so
reusing a SUMO process across episodes has nothing worth its risk to win).

Throughput: PPO from scratch on micro (the default scenario, training seeds 1001-2000), batches
of 2 episodes, for ``EPISODES`` completed episodes on 1 worker process, 2 worker processes
and 2 Ray actors. Reported: episodes and control cycles per wall hour and where the wall time
went (:attr:`~perimeter_dual.rl.training.TrainResult.timing`: SUMO, updates, the rest of the
rollout: forward passes and transport). Asserted (the issue's floor, SUMO-bound on 2 cores): 2
local workers give at least 1.8x the episodes per hour of one.

Projection (written to the file with its model): SB3 PPO steps its envs in lockstep and updates
between rollouts, so with W workers (one env each) and the study's batch of 25 episodes one
update takes ceil(25 / W) episode times (the measured SUMO time per episode over the measured
2-worker lockstep efficiency) plus one update (measured per transition, times 25 episodes'
transitions); 1,200 episodes are 48 updates. Above 25 workers the batch, not the cluster,
bounds the time; the file also gives the time with one episode per worker per update (a batch
of W episodes), which changes the algorithm's batch.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE

pytestmark = [pytest.mark.micro, pytest.mark.slow]

EPISODES = 6
RECIPE = DEFAULT_RECIPE.replace(episodes=EPISODES, episodes_per_batch=2)
STUDY_EPISODES, STUDY_BATCH = 1200, 25


def _timed_pi_episode() -> dict[str, float]:
    """The phases of one micro PI episode [s] (seed 1), and a libsumo.load beside a fresh start."""
    import libsumo

    from micro import MicroPlant, write_episode_files
    from micro.sumo_tools import sumo_binary
    from perimeter_dual.experiments.factory import build_controller

    plant, controller = MicroPlant(DEFAULT_SCENARIO), build_controller("pi", DEFAULT_SCENARIO)
    t0 = time.perf_counter()
    observation = plant.reset(1)
    controller.reset(DEFAULT_SCENARIO)
    t1 = time.perf_counter()
    step_s = []
    while not (observation.done or observation.truncated):
        start = time.perf_counter()
        observation = plant.step(controller.act(observation))
        step_s.append(time.perf_counter() - start)
    t2 = time.perf_counter()
    plant.close()
    # the last step ends the episode (SUMO closes, its tripinfo is read): the excess over a median step
    end_s = step_s[-1] - float(np.median(step_s))
    with tempfile.TemporaryDirectory() as folder:
        first = write_episode_files(DEFAULT_SCENARIO, 2, directory=Path(folder) / "a")
        following = write_episode_files(DEFAULT_SCENARIO, 3, directory=Path(folder) / "b")
        start = time.perf_counter()
        libsumo.start([str(sumo_binary("sumo")), *first.sumo_args])
        start_s = time.perf_counter() - start
        libsumo.simulation.step(600.0)
        start = time.perf_counter()
        libsumo.load(list(following.sumo_args))
        load_s = time.perf_counter() - start
        libsumo.close()
    return {
        "reset_s": t1 - t0,
        "cycles_s": t2 - t1 - end_s,
        "end_s": end_s,
        "episode_s": t2 - t0,
        "cycles": float(len(step_s)),
        "libsumo_start_s": start_s,
        "libsumo_load_s": load_s,
    }


def test_a_sumo_reset_costs_a_small_share_of_its_episode(write_result):
    timing = _timed_pi_episode()
    share = (timing["reset_s"] + timing["end_s"]) / timing["episode_s"]
    write_result("sumo_reset_cost", {**timing, "reset_and_end_share": share})
    print(timing, share)
    assert share < 0.02, timing


def _throughput(vectorisation: str, n_envs: int, out: Path) -> dict[str, float]:
    result = train(
        out_dir=out,
        plant="micro",
        recipe=RECIPE,
        n_envs=n_envs,
        vectorisation=vectorisation,
        progress_bar=False,
        tensorboard=False,
        resume=False,
    )
    hours = result.wall_s / 3600.0
    t = result.timing
    rest = max(t["collect_s"] - t["plant_s"] / n_envs, 0.0)
    return {
        "vectorisation": vectorisation,
        "workers": n_envs,
        "episodes": result.episodes,
        "timesteps": result.timesteps,
        "updates": result.updates,
        "wall_s": result.wall_s,
        "episodes_per_hour": result.episodes / hours,
        "cycles_per_hour": result.timesteps / hours,
        **t,
        "sumo_share": t["plant_s"] / n_envs / result.wall_s,
        "update_share": t["update_s"] / result.wall_s,
        "rollout_rest_share": rest / result.wall_s,
        "worker_events": len(result.worker_events),
    }


def _projection(one: dict[str, float], two: dict[str, float]) -> dict[str, object]:
    """Hours for the study's 1,200 micro episodes on W workers, from the measured costs (module docstring)."""
    episode_s = one["plant_s"] / one["episodes"]  # SUMO time of one episode on a worker of its own
    lockstep = (two["episodes_per_hour"] / one["episodes_per_hour"]) / 2.0
    update_per_cycle_s = two["update_s"] / max(two["timesteps"], 1)
    cycles_per_episode = two["timesteps"] / max(two["episodes"], 1)
    update_s = update_per_cycle_s * cycles_per_episode * STUDY_BATCH
    updates = STUDY_EPISODES // STUDY_BATCH
    rows = []
    for workers in (8, 64, 256):
        batch25 = updates * (math.ceil(STUDY_BATCH / workers) * episode_s / lockstep + update_s)
        rollouts = math.ceil(STUDY_EPISODES / workers)
        batch_w = rollouts * (episode_s / lockstep + update_per_cycle_s * cycles_per_episode * workers)
        rows.append({"workers": workers, "hours_batch_25": batch25 / 3600.0, "hours_batch_w": batch_w / 3600.0})
    return {
        "model": "updates x (ceil(batch / W) x episode_s / lockstep_efficiency + update_s(batch))",
        "episode_s": episode_s,
        "lockstep_efficiency": lockstep,
        "update_s_per_25_episodes": update_s,
        "rows": rows,
    }


def test_training_throughput_on_one_and_two_workers(tmp_path, write_result):
    rows = [
        _throughput("subprocess", 1, tmp_path / "one"),
        _throughput("subprocess", 2, tmp_path / "two"),
        _throughput("ray", 2, tmp_path / "ray"),
    ]
    one, two, ray_two = rows
    speedup = two["episodes_per_hour"] / one["episodes_per_hour"]
    numbers = {
        "rows": rows,
        "speedup_2_workers": speedup,
        "speedup_2_ray_actors": ray_two["episodes_per_hour"] / one["episodes_per_hour"],
        "cycles_speedup_2_workers": two["cycles_per_hour"] / one["cycles_per_hour"],
        "projection_1200_micro_episodes": _projection(one, two),
    }
    write_result("training_scale", numbers)
    print(numbers)
    assert all(r["episodes"] >= EPISODES for r in rows)
    assert speedup >= 1.8, numbers
