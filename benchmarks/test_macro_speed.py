"""Macro throughput: episodes per second, single and batched (1024), with the same PI law."""

from __future__ import annotations

import time

import numpy as np

from macro import BatchMacroPlant, MacroOptions, MacroPlant, default_region_model
from perimeter_dual.controllers import PIController, pi_gains_from_mfd
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode

#: A full-size micro episode of the study's demand takes minutes here (the SUMO probe measured
#: 30 to 800 simulated s per wall s over an 18,000 s cap); 60 s is a conservative lower bound.
MICRO_EPISODE_WALL_S_LOWER_BOUND = 60.0


def _batched(scenario, model, controller, batch: int, demand: str) -> tuple[float, float]:
    plant = BatchMacroPlant(scenario, model, MacroOptions(demand=demand))
    start = time.perf_counter()
    obs = plant.reset(np.arange(1, batch + 1))
    controller.reset(scenario)
    while not (plant.truncated or np.all(plant.finished)):
        obs = plant.step(controller.act(obs))
    wall = time.perf_counter() - start
    return wall, float(np.mean([s.tts_h for s in plant.summaries()]))


def test_macro_throughput(write_result, profile):
    scenario, model = Scenario(), default_region_model()
    controller = PIController(pi_gains_from_mfd(model.critical_accumulation_veh, scenario.control_cycle_s))
    n_single = 10 if profile == "quick" else 50
    start = time.perf_counter()
    single_tts = [run_episode(MacroPlant(scenario, model), controller, seed).tts_h for seed in range(1, n_single + 1)]
    single_wall = (time.perf_counter() - start) / n_single
    batch = 1024
    trips_wall, trips_tts = _batched(scenario, model, controller, batch, "trips")
    expected_wall, _ = _batched(scenario, model, controller, batch, "expected")
    numbers = {
        "single_episode_wall_s": single_wall,
        "single_episodes_per_s": 1.0 / single_wall,
        "batch_size": batch,
        "batched_sampled_trips_episodes_per_s": batch / trips_wall,
        "batched_expected_demand_episodes_per_s": batch / expected_wall,
        "batched_episode_wall_s": trips_wall / batch,
        "speedup_vs_micro_lower_bound": MICRO_EPISODE_WALL_S_LOWER_BOUND / (trips_wall / batch),
        "mean_tts_h_single_first10": float(np.mean(single_tts[:10])),
        "mean_tts_h_batched": trips_tts,
    }
    write_result("macro_speed", numbers)
    print(numbers)
    # the batch is the same model: first seeds agree with the single episodes
    assert abs(np.mean(single_tts[:10]) - trips_tts) / trips_tts < 0.05
    # the target: a batched macro episode at least 10,000x cheaper than a micro one
    assert numbers["speedup_vs_micro_lower_bound"] >= 10_000
    assert numbers["batched_expected_demand_episodes_per_s"] >= 1000
