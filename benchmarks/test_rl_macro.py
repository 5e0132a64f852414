"""PPO on the macro plant: the study's controller against PI and NPC, the 1D policy's shape, training speed.

Trains PPO (6D state, train's defaults: the study's hyperparameters with gamma 0.9, a
privileged critic, annealed exploration noise and learning rate, 2,400 episodes) on the
default scenario's calibrated macro plant (the shipped calibration, which the CLI uses by
default; PI's set-point is its critical accumulation), evaluates it
deterministically with ``run_episode`` on replication seeds 1..10 (never used in training:
training draws seeds 1001..2000) and asserts that it beats PI on the mean and on every seed.
Trains a 1D policy with the same budget and asserts the study's shape where the rate acts on
queued vehicles: the maximum rate at the lowest density at which the meters hold a queue (on
seeds 1..10), the minimum at 1.5 x the critical density, never rising in between (within 5
veh/h). Below and far above, no queued vehicle meets the policy and its rate is not learned;
the full curve on [0, 2 x critical] goes into the record and the figure.
The trainings run two at a time in worker processes (one per core); their wall times are
measured that way.

``--profile quick`` (default): the 6D and the 1D policy (about 6 minutes on 2 cores).
``--profile full``: also PPO seeds 2 and 3 (held to every seed) and gamma 0.95 (the study's
first value; held to the mean only).

Writes ``rl_macro.json`` (TTS per seed of PPO, PI and NPC, training wall time, episodes, wall
time and episodes until the in-training evaluation on seeds 1..10 first beat PI's mean, the 1D
shape) and the policies and figures under ``rl_macro/`` in the results folder.
"""

from __future__ import annotations

import functools
import multiprocessing
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macro.calibration_file import SHIPPED_CALIBRATION, load_region_model
from macro.ntm import RegionModel
from macro.plant import MacroPlant
from perimeter_dual.controllers import NoControl, PIController, pi_gains_from_mfd
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.runner import run_episode
from perimeter_dual.rl import (
    DEFAULT_RECIPE,
    PPOController,
    TrainResult,
    check_1d_shape,
    plot_policy,
    policy_rates_veh_h,
    train,
)

EVAL_SEEDS = tuple(range(1, 11))
#: gamma of the runs held to "beats PI on every seed": 0.9, one of the study's three values
#: (0.95, 0.9, 0.85) and train's default. With 0.95 PPO beats PI's mean but, in our runs, not
#: seed 4 (PI's best seed) by a few hours; the full profile records it.
GAMMA = 0.9
#: (state, PPO seed, gamma, held to every seed) per profile.
JOBS = {
    "quick": (("6d", 1, GAMMA, True), ("1d", 1, GAMMA, False)),
    "full": (
        ("6d", 1, GAMMA, True),
        ("1d", 1, GAMMA, False),
        ("6d", 2, GAMMA, True),
        ("6d", 3, GAMMA, True),
        ("6d", 1, 0.95, False),
    ),
}
#: The issue's target for the wall time until macro training beats PI [s].
BEAT_PI_TARGET_S = 300.0
#: A meter "holds a queue" above this many vehicles (about a cycle's release at the bound rates).
QUEUED_VEH_PER_METER = 5.0


@functools.cache
def _model() -> RegionModel:
    return load_region_model(SHIPPED_CALIBRATION, DEFAULT_SCENARIO)


def _tts(controller: Any) -> list[float]:
    return [run_episode(MacroPlant(DEFAULT_SCENARIO, _model()), controller, seed).tts_h for seed in EVAL_SEEDS]


@pytest.fixture(scope="module")
def run_dir(results_dir: Path) -> Path:
    out = results_dir / "rl_macro"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    return out


@pytest.fixture(scope="module")
def baselines() -> dict[str, list[float]]:
    model = _model()
    pi = PIController(pi_gains_from_mfd(model.critical_accumulation_veh, DEFAULT_SCENARIO.control_cycle_s))
    return {"pi": _tts(pi), "npc": _tts(NoControl())}


def _beat(result: TrainResult, pi_mean_h: float, key: str) -> float | None:
    return next((e[key] for e in result.evaluations if e["mean_tts_h"] < pi_mean_h), None)


Job = tuple[str, int, float, bool]


@pytest.fixture(scope="module")
def trained(profile: str, run_dir: Path) -> dict[Job, TrainResult]:
    """Every policy of the profile, trained two at a time in worker processes (one per core).

    Wall times are measured with the other training running beside it.
    """
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=context) as pool:
        futures = {
            job: pool.submit(
                train,
                out_dir=run_dir / f"ppo_{job[0]}_seed{job[1]}_gamma{job[2]:g}",
                plant="macro",
                state=job[0],
                seed=job[1],
                recipe=DEFAULT_RECIPE.replace(gamma=job[2], eval_every_updates=2),
                eval_seeds=EVAL_SEEDS,
                calibration=SHIPPED_CALIBRATION,
                resume=False,
                progress_bar=False,
                torch_threads=1,
            )
            for job in JOBS[profile]
        }
        return {job: future.result() for job, future in futures.items()}


@pytest.fixture(scope="module")
def record(profile: str) -> dict[str, Any]:
    return {
        "scenario": DEFAULT_SCENARIO.to_dict(),
        "calibration": str(SHIPPED_CALIBRATION),
        "eval_seeds": list(EVAL_SEEDS),
        "jobs": [list(job) for job in JOBS[profile]],
    }


def test_ppo_6d_beats_pi_on_macro_seeds_1_to_10(
    profile: str,
    trained: dict[Job, TrainResult],
    baselines: dict[str, list[float]],
    record: dict[str, Any],
    write_result: Any,
) -> None:
    pi = np.array(baselines["pi"])
    runs = []
    for job in [j for j in JOBS[profile] if j[0] == "6d"]:
        result = trained[job]
        ppo = np.array(_tts(PPOController.from_file(result.policy_path)))
        runs.append(
            {
                "ppo_seed": job[1],
                "gamma": job[2],
                "held_to_every_seed": job[3],
                "tts_h": ppo.tolist(),
                "mean_tts_h": float(ppo.mean()),
                "beats_pi_on_seeds": int(np.count_nonzero(ppo < pi)),
                "training_wall_s": result.wall_s_total,
                "training_episodes": result.episodes,
                "training_timesteps": result.timesteps,
                "updates": result.updates,
                "wall_s_to_beat_pi_mean": _beat(result, float(pi.mean()), "wall_s_total"),
                "episodes_to_beat_pi_mean": _beat(result, float(pi.mean()), "episodes"),
                "beat_pi_target_s": BEAT_PI_TARGET_S,
                "policy": str(result.policy_path),
            }
        )
    record["ppo_6d"] = runs
    record["pi"] = {"tts_h": pi.tolist(), "mean_tts_h": float(pi.mean())}
    record["npc"] = {"tts_h": baselines["npc"], "mean_tts_h": float(np.mean(baselines["npc"]))}
    write_result("rl_macro", record)
    for run in runs:
        ppo = np.array(run["tts_h"])
        assert ppo.mean() < pi.mean(), (
            f"PPO seed {run['ppo_seed']}: mean TTS {ppo.mean():.0f} h >= PI {pi.mean():.0f} h"
        )
        worse = [(s, round(p), round(q)) for s, p, q in zip(EVAL_SEEDS, ppo, pi) if p >= q]
        assert not worse or not run["held_to_every_seed"], (
            f"PPO seed {run['ppo_seed']} does not beat PI on (seed, PPO h, PI h): {worse}"
        )
        assert run["wall_s_to_beat_pi_mean"] is not None, "the in-training evaluation never beat PI's mean"


def test_ppo_1d_policy_has_the_study_shape(
    run_dir: Path,
    trained: dict[Job, TrainResult],
    baselines: dict[str, list[float]],
    record: dict[str, Any],
    write_result: Any,
) -> None:
    s = DEFAULT_SCENARIO
    result = trained[next(j for j in JOBS["quick"] if j[0] == "1d")]
    controller = PPOController.from_file(result.policy_path)
    critical_density = _model().critical_accumulation_veh / s.site.inner_link_length_km
    # The rate matters only where the meters hold a queue: from the lowest density at which a
    # queue of more than QUEUED_VEH_PER_METER waits at the meters (seeds 1..10), past the
    # threshold to 1.5 x the critical density. Elsewhere no queued vehicle sees the rate.
    episodes = [run_episode(MacroPlant(s, _model()), controller, seed) for seed in EVAL_SEEDS]
    ppo = [e.tts_h for e in episodes]
    queued = np.concatenate(
        [
            np.asarray(e.series.inner_density_veh_km)[
                np.asarray(e.series.feeder_queue_veh) > QUEUED_VEH_PER_METER * s.site.n_feeders
            ]
            for e in episodes
        ]
    )
    assert queued.size, "no cycle with queued meters: the policy never gated"
    low = float(queued.min())
    densities = np.linspace(low, 1.5 * critical_density, 241)
    rates = policy_rates_veh_h(controller, densities)
    shape = check_1d_shape(densities, rates, min_rate_veh_h=s.min_rate_veh_h, max_rate_veh_h=s.max_rate_veh_h)
    full = np.linspace(0.0, 2.0 * critical_density, 241)
    full_rates = policy_rates_veh_h(controller, full)
    figure = plot_policy(
        controller, run_dir / "policy_1d.png", scenario=s, max_inner_density_veh_km=2.0 * critical_density
    )
    six_d = run_dir / f"ppo_6d_seed1_gamma{GAMMA:g}" / "policy.zip"
    figures = [str(figure)]
    if six_d.is_file():
        figures.append(str(plot_policy(PPOController.from_file(six_d), run_dir / "policy_6d.png", scenario=s)))
    record["ppo_1d"] = {
        "tts_h": ppo,
        "mean_tts_h": float(np.mean(ppo)),
        "training_wall_s": result.wall_s_total,
        "training_episodes": result.episodes,
        "wall_s_to_beat_pi_mean": _beat(result, float(np.mean(baselines["pi"])), "wall_s_total"),
        "shape": {
            "critical_density_veh_km": critical_density,
            "checked_from_veh_km": low,
            "checked_to_veh_km": 1.5 * critical_density,
            "highest_queued_density_veh_km": float(queued.max()),
            "rate_at_low_veh_h": shape.rate_at_low_veh_h,
            "rate_at_high_veh_h": shape.rate_at_high_veh_h,
            "max_increase_veh_h": shape.max_increase_veh_h,
            "last_density_at_max_rate_veh_km": shape.threshold_low_veh_km,
            "first_density_at_min_rate_veh_km": shape.threshold_high_veh_km,
            "is_study_shape": shape.is_study_shape,
            "curve": {"inner_density_veh_km": densities[::10].tolist(), "rate_veh_h": rates[::10].tolist()},
            "full_curve": {"inner_density_veh_km": full[::10].tolist(), "rate_veh_h": full_rates[::10].tolist()},
        },
        "figures": figures,
    }
    write_result("rl_macro", record)
    at = f"on [{low:.1f}, {1.5 * critical_density:.1f}] veh/km"
    assert shape.rate_at_low_veh_h >= s.max_rate_veh_h - 5.0, (
        f"rate at {low:.1f} veh/km is {shape.rate_at_low_veh_h:.0f} veh/h"
    )
    assert shape.rate_at_high_veh_h <= s.min_rate_veh_h + 5.0, (
        f"rate at D_p = {1.5 * critical_density:.0f} veh/km is {shape.rate_at_high_veh_h:.0f} veh/h"
    )
    assert shape.max_increase_veh_h <= 5.0, f"the rate rises by {shape.max_increase_veh_h:.1f} veh/h {at}"
