"""Plant factories for the RL package and the registered gymnasium ids.

The rl package is where the core's env meets concrete plants: the plants are imported inside
the factory functions, so importing :mod:`perimeter_dual.rl` imports neither SUMO nor the
macro model. ``PLANTS`` names the plants ``train`` and the CLI accept.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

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
    "register_envs",
]

MACRO_ENV_ID = "perimeter_dual/Macro-v0"
MICRO_ENV_ID = "perimeter_dual/Micro-v0"
PLANTS: tuple[str, ...] = ("macro", "micro")


def plant_factory(plant: str, scenario: Scenario) -> Callable[[], Plant]:
    """A function that builds a fresh plant ("macro": MacroPlant with the default region model;
    "micro": MicroPlant in mode "micro") for ``scenario``; the plant packages load on first call."""
    if plant == "macro":

        def build_macro() -> Plant:
            from macro.plant import MacroPlant

            return MacroPlant(scenario)

        return build_macro
    if plant == "micro":

        def build_micro() -> Plant:
            from micro import MicroPlant  # type: ignore[attr-defined]

            return MicroPlant(scenario, mode="micro")

        return build_micro
    raise ValueError(f"plant must be one of {PLANTS}; got {plant!r}")


def batch_macro_plant_factory(scenario: Scenario) -> Callable[[], BatchPlant]:
    """A function that builds an empty :class:`macro.plant.BatchMacroPlant` for ``scenario``."""

    def build() -> BatchPlant:
        from macro.plant import BatchMacroPlant

        return BatchMacroPlant(scenario)

    return build


def make_macro_env(
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    state: str = "6d",
    replication_seeds: Sequence[int] | None = None,
    render_mode: str | None = None,
) -> PerimeterEnv:
    """Entry point of ``perimeter_dual/Macro-v0``: the env over the macro plant."""
    return PerimeterEnv(
        plant_factory("macro", scenario), state=state, replication_seeds=replication_seeds, render_mode=render_mode
    )


def make_micro_env(
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    state: str = "6d",
    replication_seeds: Sequence[int] | None = None,
    render_mode: str | None = None,
) -> PerimeterEnv:
    """Entry point of ``perimeter_dual/Micro-v0``: the env over the SUMO plant."""
    return PerimeterEnv(
        plant_factory("micro", scenario), state=state, replication_seeds=replication_seeds, render_mode=render_mode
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
