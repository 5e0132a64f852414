"""PPO on several regions (issue 35): trained on a partition's calibrated macro plant, run as the
registry's ``ppo-regions`` on the macro and the micro multi-region plants.

:func:`train_regions_ppo` trains SB3's PPO (centralised: one policy sets every boundary and every
region's gates; :class:`~perimeter_dual.rl.regions_env.RegionsVecEnv`, a batch of the macro
plant) and writes ``policy.zip``:
SB3's archive with one more member, ``perimeter_dual_regions.json`` (the partition's
fingerprint, the state and action layout, the training configuration and the package's
versions). Training is reproducible: torch on one thread with deterministic kernels, every
generator seeded from ``seed``. A run of minutes, it is not resumable: an interrupted training
starts again. :class:`RegionsPPO` refuses a policy of another partition or layout in one line.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.rl.regions_env import RegionsLayout, RegionsVecEnv

__all__ = [
    "REGIONS_POLICY_MEMBER",
    "RegionsPPO",
    "RegionsTraining",
    "build_ppo_regions",
    "policy_partition",
    "train_regions_ppo",
]

#: The archive member that holds what the policy was trained on.
REGIONS_POLICY_MEMBER = "perimeter_dual_regions.json"


@dataclass(frozen=True)
class RegionsTraining:
    """One training run: ``timesteps`` control cycles in all over ``n_envs`` environments, PPO's
    ``learning_rate``, ``n_steps`` per environment and update, ``gamma``; the macro plant at
    ``demand_scale`` with demand noise ``noise_sigma``; ``seed`` seeds everything."""

    timesteps: int = 200_000
    n_envs: int = 8
    learning_rate: float = 3e-4
    n_steps: int = 256
    gamma: float = 0.99
    demand_scale: float = 1.0
    noise_sigma: float = 0.1
    seed: int = 1

    def __post_init__(self) -> None:
        for name in ("timesteps", "n_envs", "n_steps", "seed"):
            value = getattr(self, name)
            low = 0 if name == "seed" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"RegionsTraining.{name} must be an integer >= {low}; got {value!r}")
        for name, low, high in (("learning_rate", 0, 1), ("gamma", 0, 1), ("demand_scale", 0, 100)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low < value <= high:
                raise ValueError(f"RegionsTraining.{name} must be a number in ({low}, {high}]; got {value!r}")
        if not (isinstance(self.noise_sigma, (int, float)) and 0 <= self.noise_sigma < 2):
            raise ValueError(f"RegionsTraining.noise_sigma must be in [0, 2); got {self.noise_sigma!r}")


def _pin_torch() -> None:
    import torch

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)


def train_regions_ppo(calibration: Any, out: str | Path, config: RegionsTraining | None = None) -> Path:
    """Train PPO on ``calibration``'s macro plant (a :class:`RegionsCalibration`) and write
    ``out/policy.zip`` and ``out/training.json``; returns the policy's path."""
    from stable_baselines3 import PPO

    config = config or RegionsTraining()
    _pin_torch()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def plant() -> Any:
        return calibration.plant(demand_scale=config.demand_scale, noise_sigma=config.noise_sigma)

    venv = RegionsVecEnv(plant, config.n_envs, seed=config.seed)
    model = PPO(
        "MlpPolicy", venv, learning_rate=config.learning_rate, n_steps=config.n_steps, gamma=config.gamma,
        batch_size=64, seed=config.seed, device="cpu", verbose=0,
    )  # fmt: skip
    model.learn(total_timesteps=config.timesteps, progress_bar=False)
    layout = venv.layout
    doc = {
        "partition_fingerprint": calibration.partition_fingerprint,
        "layout": layout.to_dict(),
        "training": asdict(config),
        "versions": versions(),
    }
    buffer = io.BytesIO()
    model.save(buffer)
    with zipfile.ZipFile(buffer, mode="a") as archive:
        archive.writestr(REGIONS_POLICY_MEMBER, json.dumps(doc, indent=1, sort_keys=True))
    policy = out / "policy.zip"
    atomic_write_bytes(policy, buffer.getvalue())
    digest = hashlib.sha256(policy.read_bytes()).hexdigest()
    atomic_write_json(out / "training.json", {**doc, "policy_sha256": digest})
    return policy


def policy_partition(policy: str | Path) -> str:
    """The fingerprint of the partition ``policy`` was trained on."""
    return str(_read(Path(policy)).get("partition_fingerprint"))


def _read(policy: Path) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(policy) as archive:
            return json.loads(archive.read(REGIONS_POLICY_MEMBER))
    except (OSError, KeyError, zipfile.BadZipFile, ValueError) as exc:
        raise ValueError(f"{policy}: not a multi-region policy of `regions train` ({exc})") from None


class RegionsPPO:
    """A trained multi-region policy as a controller (deterministic actions)."""

    name = "ppo-regions"

    def __init__(self, policy: str | Path):
        from stable_baselines3 import PPO

        self.policy_path = Path(policy)
        if not self.policy_path.is_file():
            raise ValueError(f"ppo-regions: no policy file at {self.policy_path}")
        self.trained = _read(self.policy_path)
        self.model = PPO.load(self.policy_path, device="cpu")

    def reset(self, plant: Any) -> None:
        layout = RegionsLayout(plant)
        trained = self.trained["layout"]
        mine = layout.to_dict()
        for field in ("regions", "gate_regions", "boundaries", "u_bounds"):
            if trained[field] != mine[field]:
                raise ValueError(
                    f"ppo-regions: {self.policy_path} was trained for another partition ({field} {trained[field]} "
                    f"against this plant's {mine[field]}); train it on this partition's calibration"
                )
        # the features are scaled by the training model's critical accumulations and demand end
        layout.critical = np.array(trained["critical_accumulation_veh"])
        layout.end_s = float(trained["demand_end_s"])
        self.layout = layout

    def act(self, observation: Any) -> tuple[Any, Any]:
        action, _ = self.model.predict(self.layout.features(observation), deterministic=True)
        return self.layout.controls(action)


def build_ppo_regions(policy: str | Path | None = None) -> RegionsPPO:
    """The registry's ``ppo-regions``: the policy file ``policy`` (``regions compare --policy``)."""
    if policy is None:
        raise ValueError("ppo-regions needs a policy: regions compare --policy FILE (written by `regions train`)")
    return RegionsPPO(policy)
