"""The RL package's plants (through the registry) and the registered gymnasium ids.

The plants are built by :func:`perimeter_dual.core.registry.build_plant`, the one place that
turns names into plants; the plant packages are imported when a plant is first built, so
importing :mod:`perimeter_dual.rl` imports neither SUMO nor the macro model. ``train`` accepts
every registered plant (:func:`training_plants`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym

from perimeter_dual.core.registry import REGISTRY, build_plant
from perimeter_dual.core.scenario import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.types import Plant
from perimeter_dual.rl.env import PerimeterEnv
from perimeter_dual.rl.vec_env import BatchPlant

__all__ = [
    "MACRO_ENV_ID",
    "MICRO_ENV_ID",
    "batch_macro_plant_factory",
    "make_macro_env",
    "make_micro_env",
    "plant_factory",
    "register_envs",
    "training_plants",
]

MACRO_ENV_ID = "perimeter_dual/Macro-v0"
MICRO_ENV_ID = "perimeter_dual/Micro-v0"


def training_plants() -> tuple[str, ...]:
    """The plants ``train`` accepts: every registered one."""
    return REGISTRY.names("plant")


def plant_factory(plant: str, scenario: Scenario, calibration: Any = None) -> Callable[[], Plant]:
    """A picklable function that builds a fresh plant ("macro" with ``calibration``'s model, a
    name or an already resolved calibration, None: the default; "micro" / "meso": SUMO in that mode);
    the calibration is resolved here, once."""
    entry = REGISTRY.entry("plant", plant)
    if not entry.calibrated:
        return functools.partial(build_plant, plant, scenario)
    from macro.builders import resolve_calibration

    return functools.partial(build_plant, plant, scenario, calibration=resolve_calibration(calibration, scenario))


def batch_macro_plant_factory(scenario: Scenario, calibration: Any = None) -> Callable[[], BatchPlant]:
    """A picklable function that builds an empty batched macro plant for ``scenario`` with
    ``calibration``'s model (a name or a resolved calibration; None: the default)."""
    from macro.builders import build_batch_macro_plant, resolve_calibration

    return functools.partial(build_batch_macro_plant, scenario, resolve_calibration(calibration, scenario))


def make_macro_env(
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    state: str = "6d",
    replication_seeds: Sequence[int] | None = None,
    render_mode: str | None = None,
    calibration: str | Path | None = None,
    critic_state: bool = False,
) -> PerimeterEnv:
    """Entry point of ``perimeter_dual/Macro-v0``: the env over the macro plant (``calibration``:
    a calibration file, "shipped" or "placeholder"; None: the default; ``critic_state``: see
    :class:`PerimeterEnv`)."""
    return PerimeterEnv(
        plant_factory("macro", scenario, calibration),
        state=state,
        replication_seeds=replication_seeds,
        render_mode=render_mode,
        critic_state=critic_state,
    )


def make_micro_env(
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    state: str = "6d",
    replication_seeds: Sequence[int] | None = None,
    render_mode: str | None = None,
    critic_state: bool = False,
) -> PerimeterEnv:
    """Entry point of ``perimeter_dual/Micro-v0``: the env over the SUMO plant."""
    return PerimeterEnv(
        plant_factory("micro", scenario),
        state=state,
        replication_seeds=replication_seeds,
        render_mode=render_mode,
        critic_state=critic_state,
    )


def register_envs() -> None:
    """Register both ids in gymnasium's registry (idempotent; nothing else is touched).

    The env truncates itself at the episode cap, so no TimeLimit wrapper is added.
    """
    for env_id, entry_point in (
        (MACRO_ENV_ID, "perimeter_dual.rl.plants:make_macro_env"),
        (MICRO_ENV_ID, "perimeter_dual.rl.plants:make_micro_env"),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)
