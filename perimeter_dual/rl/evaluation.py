"""Deterministic evaluations of a PPO policy: on the batched macro plant, or SUMO episodes in worker processes."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from perimeter_dual.core.parallel import run_in_processes
from perimeter_dual.core.runner import run_batch_episodes, run_episode
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.rl.controller import PPOController
from perimeter_dual.rl.plants import batch_macro_plant_factory, plant_factory

__all__ = ["batch_tts_h", "micro_tts_h"]


def batch_tts_h(
    controller: PPOController, scenario: Scenario, seeds: Sequence[int], calibration: Any = None
) -> np.ndarray:
    """TTS [h] per replication seed of one deterministic run of ``controller`` on the batched macro plant
    (with ``calibration``'s model: a name or a resolved calibration; None: the default).

    All seeds run in one batch; an episode that ends early is stepped on, empty (its TTS stays
    within 0.5 veh x the remaining cycles of the exact value), until every episode is over.
    """
    plant = batch_macro_plant_factory(scenario, calibration)()
    try:
        return np.array([s.tts_h for s in run_batch_episodes(plant, controller, seeds)])
    finally:
        plant.close()


def _micro_episode_tts_h(job: dict[str, Any]) -> float:
    """One deterministic SUMO episode (micro, or meso: ``job["plant"]``) of a saved policy (a worker's job)."""
    scenario = Scenario.from_dict(job["scenario"])
    plant = plant_factory(job.get("plant", "micro"), scenario)()
    try:
        return float(run_episode(plant, PPOController.from_file(job["policy"]), int(job["seed"])).summary.tts_h)
    finally:
        plant.close()


def micro_tts_h(
    policy_path: str | Path, scenario: Scenario, seeds: Sequence[int], *, workers: int = 2, plant: str = "micro"
) -> np.ndarray:
    """TTS [h] per replication seed of one deterministic SUMO episode of the saved policy (on
    ``plant``: "micro" or "meso"), each episode in a worker process of its own (at most
    ``workers`` at once)."""
    jobs = [{"policy": str(policy_path), "scenario": scenario.to_dict(), "seed": int(s), "plant": plant} for s in seeds]
    outcomes = run_in_processes(_micro_episode_tts_h, jobs, workers=workers)
    failed = [(job["seed"], payload) for job, (status, payload) in zip(jobs, outcomes) if status != "ok"]
    if failed:
        raise RuntimeError(f"evaluation episodes of {policy_path} failed (seed, message): {failed}")
    return np.array([payload for _, payload in outcomes], dtype=float)
