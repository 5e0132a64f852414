"""MPC on the macro plant: solve time per control step, TTS against PI/NPC, TTS vs horizon.

Writes ``mpc_speed.json`` (solve times at horizon 20), ``mpc_macro_table.json`` (TTS per seed
of MPC, PI, bang-bang and NPC) and ``mpc_horizon_sweep.json`` (TTS vs horizon) through the
benchmarks' ``write_result`` fixture.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from macro.ntm import RegionModel, default_region_model
from macro.plant import MacroPlant
from perimeter_dual.controllers.bang_bang import BangBangController
from perimeter_dual.controllers.basic import NoControl, PIController, pi_gains_from_mfd
from perimeter_dual.controllers.mpc import MPCController
from perimeter_dual.controllers.mpc_model import MPCOptions
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import EpisodeResult, run_episode

#: The issue's target for the median solve time of one control step at horizon 20 [ms]. It is
#: asserted on the CPU time of the solve (the 2 cores are shared: wall time is recorded too).
MEDIAN_SOLVE_TARGET_MS = 50.0
HORIZONS = (5, 10, 20, 30)


@pytest.fixture(scope="module")
def setting() -> tuple[Scenario, RegionModel]:
    return Scenario(), default_region_model()


@pytest.fixture(scope="module")
def episodes() -> dict[tuple[str, int, int], EpisodeResult]:
    """A cache of macro episodes keyed by (controller, horizon or 0, seed), shared by the tests."""
    return {}


def _episode(
    cache: dict[tuple[str, int, int], EpisodeResult],
    setting: tuple[Scenario, RegionModel],
    name: str,
    horizon: int,
    seed: int,
) -> EpisodeResult:
    key = (name, horizon, seed)
    if key not in cache:
        scenario, model = setting
        controller: Any
        if name == "mpc":
            controller = MPCController(model=model, options=MPCOptions(horizon_cycles=horizon))
        elif name == "pi":
            controller = PIController(pi_gains_from_mfd(model.critical_accumulation_veh, scenario.control_cycle_s))
        elif name == "bang-bang":
            controller = BangBangController(model=model)
        elif name == "npc":
            controller = NoControl()
        else:
            raise ValueError(f"unknown controller {name!r}")
        cache[key] = run_episode(MacroPlant(scenario, model), controller, seed)
    return cache[key]


def test_mpc_solve_time_per_control_step_at_horizon_20(setting, episodes, write_result) -> None:
    scenario, model = setting
    controller = MPCController(model=model, options=MPCOptions(horizon_cycles=20))
    start = time.perf_counter()
    controller.reset(scenario)
    build_s = time.perf_counter() - start
    result = run_episode(MacroPlant(scenario, model), controller, 1)  # reuses the problem built above
    episodes[("mpc", 20, 1)] = result
    times_ms = np.asarray(controller.solve_times_s) * 1000.0
    cpu_ms = np.asarray(controller.solve_cpu_times_s) * 1000.0
    info = result.controller_info
    numbers = {
        "horizon_cycles": 20,
        "seed": 1,
        "solves": int(times_ms.size),
        "build_s": build_s,
        "solve_ms_median": float(np.median(times_ms)),
        "solve_ms_p95": float(np.percentile(times_ms, 95)),
        "solve_ms_max": float(np.max(times_ms)),
        "solve_ms_first": float(times_ms[0]),
        "solve_cpu_ms_median": float(np.median(cpu_ms)),
        "solve_cpu_ms_p95": float(np.percentile(cpu_ms, 95)),
        "iterations_mean": info["iterations_mean"],
        "fallback_previous_plan": info["fallback_previous_plan"],
        "fallback_pi": info["fallback_pi"],
        "episode_wall_s": result.wall_s,
        "tts_h": result.tts_h,
        "median_target_ms": MEDIAN_SOLVE_TARGET_MS,
    }
    write_result("mpc_speed", numbers)
    print(numbers)
    assert info["fallback_pi"] == 0 and info["fallback_previous_plan"] == 0
    assert numbers["solve_cpu_ms_median"] < MEDIAN_SOLVE_TARGET_MS


def test_mpc_against_pi_bang_bang_and_npc_on_macro(setting, episodes, write_result, profile) -> None:
    seeds = (1, 2, 3) if profile == "quick" else tuple(range(1, 11))
    rows = []
    for seed in seeds:
        row: dict[str, Any] = {"seed": seed}
        for name in ("mpc", "pi", "bang-bang", "npc"):
            result = _episode(episodes, setting, name, 20 if name == "mpc" else 0, seed)
            row[f"{name}_tts_h"] = result.tts_h
            row[f"{name}_status"] = result.summary.status
        rows.append(row)
    means = {f"mean_{k}": float(np.mean([r[k] for r in rows])) for k in rows[0] if k.endswith("_tts_h")}
    write_result("mpc_macro_table", {"horizon_cycles": 20, "rows": rows, **means})
    print(rows, means)
    for row in rows:
        assert row["mpc_status"] == "completed"
        # the reference: MPC with the plant's own model beats the feedback laws on every seed
        assert row["mpc_tts_h"] <= row["pi_tts_h"]
        assert row["mpc_tts_h"] <= row["bang-bang_tts_h"]
        assert row["pi_tts_h"] < row["npc_tts_h"]


def test_mpc_tts_vs_horizon_on_macro(setting, episodes, write_result) -> None:
    pi = _episode(episodes, setting, "pi", 0, 1)
    rows = []
    for horizon in HORIZONS:
        result = _episode(episodes, setting, "mpc", horizon, 1)
        info = result.controller_info
        rows.append(
            {
                "horizon_cycles": horizon,
                "tts_h": result.tts_h,
                "solve_ms_median": info["solve_ms_median"],
                "solve_ms_p95": info["solve_ms_p95"],
                "solve_cpu_ms_median": info["solve_cpu_ms_median"],
                "fallbacks": info["solver_failures"],
                "episode_wall_s": result.wall_s,
            }
        )
    write_result("mpc_horizon_sweep", {"seed": 1, "pi_tts_h": pi.tts_h, "rows": rows})
    print(rows, pi.tts_h)
    tts = {row["horizon_cycles"]: row["tts_h"] for row in rows}
    # a longer look-ahead sees the peak coming: it never costs more than the shortest one
    assert tts[30] <= tts[5]
    assert tts[20] <= tts[5]
    for horizon in (10, 20, 30):
        assert tts[horizon] <= pi.tts_h
