"""The envs a training steps: the batch VecEnv on the macro plant, or one
:class:`~perimeter_dual.rl.env.PerimeterEnv` per worker process, Ray actor or in this process
(:func:`make_venv`, before VecNormalize), and the picklable constructor a worker builds its env
with."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor

from perimeter_dual.core.registry import REGISTRY, Entry
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.rl.config import TrainConfig
from perimeter_dual.rl.env import PerimeterEnv
from perimeter_dual.rl.plants import batch_macro_plant_factory, plant_factory
from perimeter_dual.rl.randomise import Randomisation
from perimeter_dual.rl.spaces import ActionLayout, ObservationScales
from perimeter_dual.rl.vec_env import BatchPlantVecEnv

__all__ = ["make_venv"]


@dataclass(frozen=True)
class _EnvFactory:
    """Picklable env constructor for worker processes (``registered``: the state designs registered
    in this process, restored in the worker)."""

    factory_plant: str
    scenario: Scenario
    state: str
    training_seeds: tuple[int, ...] | None
    scales: ObservationScales
    calibration: Any = None
    critic_state: bool = False
    action: str | ActionLayout = "homogeneous"
    registered: tuple[Entry, ...] = field(
        default_factory=lambda: tuple(e for e in REGISTRY.added() if e.kind == "state")
    )

    def __call__(self) -> Monitor:
        REGISTRY.restore(self.registered)
        env = PerimeterEnv(
            plant_factory(self.factory_plant, self.scenario, self.calibration),
            state=self.state,
            replication_seeds=self.training_seeds,
            scales=self.scales,
            critic_state=self.critic_state,
            action=self.action,
        )
        return Monitor(env, info_keywords=("tts_h",))


def make_venv(
    config: TrainConfig,
    *,
    scales: ObservationScales,
    calibration: Any,
    critic_state: bool,
    randomisation: Randomisation,
    layout: ActionLayout | None,
) -> VecEnv:
    """The config's envs (before VecNormalize): the batch VecEnv, or one env per worker process,
    Ray actor or in this process."""
    action = layout if layout is not None else "homogeneous"
    vectorisation, n_envs = config.resolved_vectorisation, config.resolved_n_envs
    if vectorisation == "batch":
        batch = BatchPlantVecEnv(
            batch_macro_plant_factory(config.scenario, calibration),
            n_envs,
            state=config.state,
            replication_seeds=config.training_seeds,
            seed=config.seed,
            scales=scales,
            critic_state=critic_state,
            draw_variants=None if randomisation.kind == "none" else randomisation.draw,
            action=action,
        )
        return VecMonitor(batch)
    make = _EnvFactory(
        config.plant, config.scenario, config.state, config.training_seeds, scales, calibration, critic_state, action
    )
    env_fns = [make for _ in range(n_envs)]
    if vectorisation == "subprocess":
        return SubprocVecEnv(env_fns, start_method="spawn")
    if vectorisation == "ray":
        from perimeter_dual.rl.ray_vec_env import RayVecEnv  # ray: imported only for a run on Ray

        return RayVecEnv(env_fns, address=config.ray_address)
    return DummyVecEnv(env_fns)
