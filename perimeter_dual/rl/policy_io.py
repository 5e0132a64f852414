"""Saved policies: an SB3 ``.zip`` with the package's metadata inside, written atomically.

The archive is the one ``PPO.save`` writes plus one member, ``perimeter_dual.json``: the state
design, the observation scales, the action bounds, the VecNormalize statistics (as numbers,
not a pickle) and what the policy was trained on. ``PPO.load`` ignores the extra member, so
the file stays a plain SB3 model. :func:`read_metadata` checks every number it loads (finite,
the normalisers' variances >= 0, the rate bounds those of the recorded training scenario) and
names the file and the field it refuses.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecNormalize

from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.rl.spaces import CRITIC_FEATURES, ActionLayout, ObservationScales, actor_dimension

__all__ = [
    "METADATA_MEMBER",
    "METADATA_SHA256",
    "ObservationNormaliser",
    "PolicyMetadata",
    "atomic_write_bytes",
    "atomic_write_json",
    "check_policy_site",
    "metadata_sha256",
    "read_metadata",
    "save_policy",
]

METADATA_MEMBER = "perimeter_dual.json"
#: The metadata's own SHA-256, written beside its fields (no policy file predates it: none is
#: committed), so a field edited by hand is refused.
METADATA_SHA256 = "metadata_sha256"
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
    def from_dict(cls, data: dict[str, Any], where: str = "normaliser") -> ObservationNormaliser:
        """The statistics of a JSON object, checked: finite means, variances >= 0 (with epsilon > 0
        in all), count >= 0, clip > 0; ValueError naming the field (``where`` and its own name)."""
        if not isinstance(data, dict):
            _refuse(where, data, "an object of mean, var, count, clip_obs and epsilon")
        mean = _numbers(f"{where}.mean", data["mean"])
        var = _numbers(f"{where}.var", data["var"], low=0.0)
        if len(var) != len(mean):
            raise ValueError(
                f"{where}.var has {len(var)} values and {where}.mean {len(mean)}; allowed: as many of each"
            )
        epsilon = _number(f"{where}.epsilon", data["epsilon"], low=0.0)
        for i, v in enumerate(var):
            if not v + epsilon > 0:
                _refuse(f"{where}.var[{i}]", v, f"a variance that with epsilon ({epsilon!r}) is > 0")
        clip = data["clip_obs"]
        if not (_is_real(clip) and clip > 0):  # infinite: no clipping
            _refuse(f"{where}.clip_obs", clip, "a number > 0")
        count = _number(f"{where}.count", data["count"], low=0.0)
        return cls(mean=mean, var=var, count=count, clip_obs=float(clip), epsilon=epsilon)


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
        """The metadata of a policy file, checked field by field (numbers real and finite, the
        normalisers' variances >= 0, the rate bounds those of the training scenario it records)."""
        fmt = data.get("format")
        if type(fmt) is not int or fmt not in _FORMATS:  # true and 1.0 are no format
            raise ValueError(f"unsupported policy metadata format {fmt!r}; expected one of {_FORMATS}")
        rn = _numbers("return_normaliser", data["return_normaliser"])
        if len(rn) != 3:
            _refuse("return_normaliser", data["return_normaliser"], "[mean, var, count], 3 finite numbers")
        for i, name in ((1, "var"), (2, "count")):
            if rn[i] < 0:
                _refuse(f"return_normaliser[{i}]", rn[i], f"a finite number >= 0 (its {name})")
        training = data["training"]
        if not isinstance(training, dict):
            _refuse("training", training, "an object (what the policy was trained on)")
        low, high = _rate_bounds(data, training)
        return cls(
            state=str(data["state"]),
            scales=ObservationScales.from_dict(_checked_scales(data["scales"])),
            min_rate_veh_h=low,
            max_rate_veh_h=high,
            normaliser=ObservationNormaliser.from_dict(data["normaliser"]),
            return_normaliser=(rn[0], rn[1], rn[2]),
            training=dict(training),
            critic_features=tuple(str(f) for f in data.get("critic_features", [])),
            action=ActionLayout.from_dict(data["action"]) if "action" in data else None,
        )


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(value)


def _refuse(field: str, found: Any, allowed: str) -> None:
    shown = "NaN" if isinstance(found, float) and math.isnan(found) else repr(found)
    raise ValueError(f"{field} is {shown}; allowed: {allowed}")


def _number(field: str, value: Any, *, low: float | None = None) -> float:
    """A real, finite JSON number (not a bool, not a string), >= ``low`` where given."""
    if not (_is_real(value) and math.isfinite(value)) or (low is not None and value < low):
        _refuse(field, value, "a finite number" + ("" if low is None else f" >= {low:g}"))
    return float(value)


def _numbers(field: str, values: Any, *, low: float | None = None) -> tuple[float, ...]:
    if not isinstance(values, list):
        _refuse(field, values, "a list of finite numbers")
    return tuple(_number(f"{field}[{i}]", v, low=low) for i, v in enumerate(values))


def _checked_scales(scales: Any) -> Any:
    """The observation scales' numbers: densities and the reward scale > 0, future demand >= 0."""
    if not isinstance(scales, dict):
        _refuse("scales", scales, "an object of the observation scales")
    for name in ("inner_density_veh_km", "feeder_density_veh_km", "reward_veh"):
        if name in scales and _number(f"scales.{name}", scales[name]) <= 0:
            _refuse(f"scales.{name}", scales[name], "a finite number > 0")
    if "future_demand_veh" in scales:
        _numbers("scales.future_demand_veh", scales["future_demand_veh"], low=0.0)
    return scales


def _rate_bounds(data: dict[str, Any], training: dict[str, Any]) -> tuple[float, float]:
    """The action mapping's bounds [veh/h]: finite, 0 < min <= max, and the bounds of the
    training scenario the file records (``training.scenario``, itself the scenario of the
    recorded ``training.scenario_fingerprint``), so an edited bound is refused."""
    low = _number("min_rate_veh_h", data["min_rate_veh_h"])
    high = _number("max_rate_veh_h", data["max_rate_veh_h"])
    if not 0 < low <= high:
        _refuse("min_rate_veh_h", low, f"a rate > 0 and <= max_rate_veh_h ({high!r})")
    recorded = training.get("scenario")
    if recorded is None:  # a policy file that records no training scenario: nothing to compare
        return low, high
    try:
        scenario = Scenario.from_dict(recorded)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"training.scenario: {exc}") from None
    fingerprint = training.get("scenario_fingerprint")
    if fingerprint is not None and fingerprint != scenario.fingerprint():
        _refuse("training.scenario_fingerprint", fingerprint, f"{scenario.fingerprint()!r}, that of training.scenario")
    for name, value in (("min_rate_veh_h", low), ("max_rate_veh_h", high)):
        if value != getattr(scenario, name):
            _refuse(
                name, value, f"{getattr(scenario, name)!r}, training.scenario.{name} (the bounds it was trained with)"
            )
    return low, high


def save_policy(path: Path, model: PPO, metadata: PolicyMetadata) -> Path:
    """Write the model and its metadata to ``path`` (a ``.zip``) atomically; returns the path."""
    path = Path(path)
    if path.suffix != ".zip":
        raise ValueError(f"a policy file must end in .zip; got {path}")
    buffer = io.BytesIO()
    model.save(buffer)
    doc = metadata.to_dict()
    doc[METADATA_SHA256] = metadata_sha256(doc)
    with zipfile.ZipFile(buffer, mode="a") as archive:
        archive.writestr(METADATA_MEMBER, json.dumps(doc, indent=2, sort_keys=True))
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
        metadata = PolicyMetadata.from_dict(data)
    except KeyError as exc:
        raise ValueError(f"policy file {path}: its metadata lacks the field {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"policy file {path}: {METADATA_MEMBER}: {exc}") from None
    # every field checked: now whether they are the ones written (an edited budget, seed or
    # scenario reads as another training's policy)
    if METADATA_SHA256 not in data:
        raise ValueError(f"policy file {path}: its {METADATA_MEMBER} has no {METADATA_SHA256}, so it cannot be trusted")
    if data[METADATA_SHA256] != metadata_sha256(data):
        raise ValueError(
            f"policy file {path}: its {METADATA_MEMBER} is not the one written ({METADATA_SHA256} differs: edited "
            "by hand?); retrain, or use the policy as it was saved"
        )
    return metadata


def metadata_sha256(doc: dict[str, Any]) -> str:
    """The SHA-256 of a policy's metadata (its canonical JSON, without the hash itself)."""
    canonical = json.dumps(
        {k: v for k, v in doc.items() if k != METADATA_SHA256}, sort_keys=True, separators=(",", ":")
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def check_policy_site(policy: Path, scenario: Scenario) -> None:
    """A policy runs on the site it was trained on (its states are scaled by that site's region and
    gates): one trained on the grid is refused on an imported site, and the other way round."""
    recorded = (read_metadata(policy).training.get("scenario") or {}).get("site")
    trained_on = recorded.get("fingerprint") if isinstance(recorded, dict) else None
    here = scenario.site.fingerprint() if isinstance(scenario.site, ImportedSite) else None
    if trained_on != here:
        where = "the study grid" if trained_on is None else f"imported site {recorded.get('name')!r} ({trained_on})"
        runs = "the study grid" if here is None else f"imported site {scenario.site.name!r} ({here})"
        raise ValueError(f"--policy {policy}: trained on {where}; this run is on {runs}: train a policy on its site")
