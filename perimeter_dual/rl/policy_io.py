"""Saved policies: an SB3 ``.zip`` with the package's metadata inside, written atomically.

The archive is the one ``PPO.save`` writes plus one member, ``perimeter_dual.json``: the state
design, the observation scales, the action bounds, the VecNormalize statistics (as numbers,
not a pickle) and what the policy was trained on. ``PPO.load`` ignores the extra member, so
the file stays a plain SB3 model.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecNormalize

from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.rl.spaces import CRITIC_FEATURES, ActionLayout, ObservationScales, actor_dimension

__all__ = [
    "METADATA_MEMBER",
    "ObservationNormaliser",
    "PolicyMetadata",
    "atomic_write_bytes",
    "atomic_write_json",
    "read_metadata",
    "save_policy",
]

METADATA_MEMBER = "perimeter_dual.json"
#: 1: one action for every meter; 2: adds ``action`` (an :class:`ActionLayout`), written only for
#: the per-gate designs (a homogeneous policy's file stays format 1, byte for byte).
FORMAT_VERSION = 2
_FORMATS = (1, 2)


@dataclass(frozen=True)
class ObservationNormaliser:
    """VecNormalize's observation statistics: x -> clip((x - mean) / sqrt(var + epsilon), +-clip)."""

    mean: tuple[float, ...]
    var: tuple[float, ...]
    count: float
    clip_obs: float
    epsilon: float

    def apply(self, states: np.ndarray) -> np.ndarray:
        mean, var = np.asarray(self.mean), np.asarray(self.var)
        out = np.clip((states - mean) / np.sqrt(var + self.epsilon), -self.clip_obs, self.clip_obs)
        return out.astype(np.float32)

    @classmethod
    def from_vec_normalize(cls, venv: VecNormalize) -> ObservationNormaliser:
        rms = venv.obs_rms
        assert isinstance(rms, RunningMeanStd)
        return cls(
            mean=tuple(float(v) for v in np.asarray(rms.mean).ravel()),
            var=tuple(float(v) for v in np.asarray(rms.var).ravel()),
            count=float(rms.count),
            clip_obs=float(venv.clip_obs),
            epsilon=float(venv.epsilon),
        )

    @classmethod
    def identity(cls, dim: int) -> ObservationNormaliser:
        return cls(mean=(0.0,) * dim, var=(1.0,) * dim, count=0.0, clip_obs=np.inf, epsilon=0.0)

    def load_into(self, venv: VecNormalize) -> None:
        """Copy these statistics into a VecNormalize (to resume, or to fine-tune from them)."""
        rms = venv.obs_rms
        assert isinstance(rms, RunningMeanStd)
        if np.asarray(rms.mean).shape != (len(self.mean),):
            raise ValueError(f"normaliser has {len(self.mean)} state variables; the env has {np.shape(rms.mean)}")
        rms.mean = np.asarray(self.mean, dtype=np.float64)
        rms.var = np.asarray(self.var, dtype=np.float64)
        rms.count = self.count

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": list(self.mean),
            "var": list(self.var),
            "count": self.count,
            "clip_obs": self.clip_obs,
            "epsilon": self.epsilon,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ObservationNormaliser:
        return cls(
            mean=tuple(float(v) for v in data["mean"]),
            var=tuple(float(v) for v in data["var"]),
            count=float(data["count"]),
            clip_obs=float(data["clip_obs"]),
            epsilon=float(data["epsilon"]),
        )


@dataclass(frozen=True)
class PolicyMetadata:
    """What a saved policy needs to act, and where it came from.

    ``state``: state design. ``scales``: the training scenario's state scales (kept when the
    policy runs on another scenario, so the states mean what they meant in training).
    ``min_rate_veh_h`` / ``max_rate_veh_h``: the action mapping's bounds [veh/h].
    ``normaliser``: VecNormalize's observation statistics. ``return_normaliser``: its reward
    statistics (mean, var, count), needed only to resume training. ``training``: plant,
    scenario, episodes, seeds and hyperparameters (JSON-ready). ``critic_features``: the
    critic-only inputs that follow the state in the network input (empty: the input is the
    state); the normaliser covers the state and them. ``action``: what the actions set (None:
    one action for every meter, the study's); its gate features follow the state.
    """

    state: str
    scales: ObservationScales
    min_rate_veh_h: float
    max_rate_veh_h: float
    normaliser: ObservationNormaliser
    return_normaliser: tuple[float, float, float]
    training: dict[str, Any]
    critic_features: tuple[str, ...] = ()
    action: ActionLayout | None = None

    def __post_init__(self) -> None:
        unknown = [f for f in self.critic_features if f not in CRITIC_FEATURES]
        if unknown:
            raise ValueError(f"unknown critic features {unknown}; known: {list(CRITIC_FEATURES)}")
        if self.action is not None and self.action.kind == "homogeneous":
            object.__setattr__(self, "action", None)
        dim = self.actor_dimension + len(self.critic_features)
        if len(self.normaliser.mean) != dim:
            raise ValueError(
                f"normaliser has {len(self.normaliser.mean)} variables; state {self.state!r} with "
                f"{len(self.critic_features)} critic features has {dim}"
            )

    @property
    def actor_dimension(self) -> int:
        """The actor's inputs: the state design's variables and the action layout's gate features."""
        return actor_dimension(self.state, self.action)

    def to_dict(self) -> dict[str, Any]:
        layout = {} if self.action is None else {"action": self.action.to_dict()}
        return {
            "format": 1 if self.action is None else FORMAT_VERSION,
            **layout,
            "state": self.state,
            "scales": self.scales.to_dict(),
            "min_rate_veh_h": self.min_rate_veh_h,
            "max_rate_veh_h": self.max_rate_veh_h,
            "normaliser": self.normaliser.to_dict(),
            "return_normaliser": list(self.return_normaliser),
            "training": self.training,
            "critic_features": list(self.critic_features),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyMetadata:
        if data.get("format") not in _FORMATS:
            raise ValueError(f"unsupported policy metadata format {data.get('format')!r}; expected one of {_FORMATS}")
        rn = [float(v) for v in data["return_normaliser"]]
        return cls(
            state=str(data["state"]),
            scales=ObservationScales.from_dict(data["scales"]),
            min_rate_veh_h=float(data["min_rate_veh_h"]),
            max_rate_veh_h=float(data["max_rate_veh_h"]),
            normaliser=ObservationNormaliser.from_dict(data["normaliser"]),
            return_normaliser=(rn[0], rn[1], rn[2]),
            training=dict(data["training"]),
            critic_features=tuple(str(f) for f in data.get("critic_features", [])),
            action=ActionLayout.from_dict(data["action"]) if "action" in data else None,
        )


def save_policy(path: Path, model: PPO, metadata: PolicyMetadata) -> Path:
    """Write the model and its metadata to ``path`` (a ``.zip``) atomically; returns the path."""
    path = Path(path)
    if path.suffix != ".zip":
        raise ValueError(f"a policy file must end in .zip; got {path}")
    buffer = io.BytesIO()
    model.save(buffer)
    with zipfile.ZipFile(buffer, mode="a") as archive:
        archive.writestr(METADATA_MEMBER, json.dumps(metadata.to_dict(), indent=2, sort_keys=True))
    atomic_write_bytes(path, buffer.getvalue())
    return path


def read_metadata(path: Path | str) -> PolicyMetadata:
    """The package metadata of a saved policy (ValueError if the file has none)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}")
    try:
        with zipfile.ZipFile(path) as archive:
            if METADATA_MEMBER not in archive.namelist():
                raise ValueError(f"{path} is an SB3 archive without {METADATA_MEMBER}: not saved by perimeter_dual.rl")
            data = json.loads(archive.read(METADATA_MEMBER).decode("utf-8"))
    except zipfile.BadZipFile:
        raise ValueError(f"policy file {path}: not a zip archive (policies come from `perimeter-dual train`)") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"policy file {path}: its {METADATA_MEMBER} is not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"policy file {path}: its {METADATA_MEMBER} must hold a JSON object")
    try:
        return PolicyMetadata.from_dict(data)
    except KeyError as exc:
        raise ValueError(f"policy file {path}: its metadata lacks the field {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"policy file {path}: invalid metadata ({exc})") from None
