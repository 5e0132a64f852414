"""Plant factories for the RL package and the registered gymnasium ids.

The rl package is where the core's env meets concrete plants: the plants are imported inside
the factory functions, so importing :mod:`perimeter_dual.rl` imports neither SUMO nor the
macro model. ``PLANTS`` names the plants ``train`` and the CLI accept.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym

from perimeter_dual.core.scenario import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.types import Plant
from perimeter_dual.rl.env import PerimeterEnv
from perimeter_dual.rl.vec_env import BatchPlant

__all__ = [
    "MACRO_ENV_ID",
    "MICRO_ENV_ID",
    "PLANTS",
    "batch_macro_plant_factory",
    "make_macro_env",
    "make_micro_env",
    "plant_factory",
    "region_model_from",
    "register_envs",
]

MACRO_ENV_ID = "perimeter_dual/Macro-v0"
MICRO_ENV_ID = "perimeter_dual/Micro-v0"
PLANTS: tuple[str, ...] = ("macro", "micro")


def region_model_from(calibration: str | Path | None, scenario: Scenario) -> Any:
    """The macro plant's region model: from a calibration file (checked against ``scenario``), or
    None for the package's placeholder model."""
    if calibration is None:
        return None
    from macro.calibration_file import load_region_model  # resolves "shipped"

    return load_region_model(calibration, scenario)


def plant_factory(plant: str, scenario: Scenario, region_model: Any = None) -> Callable[[], Plant]:
    """A function that builds a fresh plant ("macro": MacroPlant with ``region_model``, a
    :class:`macro.ntm.RegionModel`, or the placeholder when None; "micro": MicroPlant in mode
    "micro") for ``scenario``; the plant packages load on first call."""
    if plant == "macro":

        def build_macro() -> Plant:
            from macro.plant import MacroPlant

            return MacroPlant(scenario, region_model)

        return build_macro
    if plant == "micro":

        def build_micro() -> Plant:
            from micro import MicroPlant  # type: ignore[attr-defined]

            return MicroPlant(scenario, mode="micro")

        return build_micro
    raise ValueError(f"plant must be one of {PLANTS}; got {plant!r}")


def batch_macro_plant_factory(scenario: Scenario, region_model: Any = None) -> Callable[[], BatchPlant]:
    """A function that builds an empty :class:`macro.plant.BatchMacroPlant` for ``scenario``
    (with ``region_model``, or the placeholder when None)."""

    def build() -> BatchPlant:
        from macro.plant import BatchMacroPlant

        return BatchMacroPlant(scenario, region_model)

    return build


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
    a calibration file or "shipped"; None: the placeholder model; ``critic_state``: see
    :class:`PerimeterEnv`)."""
    return PerimeterEnv(
        plant_factory("macro", scenario, region_model_from(calibration, scenario)),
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
