"""A training run's folder: its files, its lock, the config it belongs to, and what a checkpoint keeps.

A folder belongs to one :class:`~perimeter_dual.rl.config.TrainConfig`: the first training
into it writes ``train_config.json``, and a training that resumes it must ask for the same
config but for :data:`~perimeter_dual.rl.config.BUDGET_FIELDS` (refused, with every differing
field named, otherwise). While a training writes to a folder it holds an exclusive
``fcntl.flock`` on ``.train.lock`` there: a second training into the same folder is refused at
once; the lock dies with its process, so a killed run never leaves it stuck.
"""

from __future__ import annotations

import base64
import fcntl
import hashlib
import os
import random
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import read_json_object, record_sha256
from perimeter_dual.rl.config import TrainConfigError, config_differences
from perimeter_dual.rl.policy_io import (
    ObservationNormaliser,
    PolicyMetadata,
    atomic_write_json,
    read_metadata,
    save_policy,
)
from perimeter_dual.rl.spaces import CRITIC_FEATURES, ActionLayout, ObservationScales

__all__ = [
    "BEST_POLICY_FILE",
    "BEST_STATE_FILE",
    "CHECKPOINT_FILE",
    "CHECKPOINT_STATE_FILE",
    "CONFIG_FILE",
    "CONFIG_SHA256",
    "EVALUATIONS_FILE",
    "EVAL_POLICY_FILE",
    "LOCK_FILE",
    "POLICY_FILE",
    "WORKER_EVENTS_FILE",
    "FolderLock",
    "PolicySnapshot",
    "check_budget",
    "check_folder_config",
    "check_stop",
    "file_sha256",
    "random_generator_states",
    "resume_seed",
    "set_random_generator_states",
]

POLICY_FILE = "policy.zip"
CHECKPOINT_FILE = "checkpoint.zip"
CHECKPOINT_STATE_FILE = "checkpoint.json"
EVALUATIONS_FILE = "evaluations.json"
EVAL_POLICY_FILE = "eval_policy.zip"
BEST_POLICY_FILE = "best.zip"
BEST_STATE_FILE = "best.json"
WORKER_EVENTS_FILE = "worker_events.json"
CONFIG_FILE = "train_config.json"
LOCK_FILE = ".train.lock"


class FolderLock:
    """An exclusive, non-blocking ``fcntl.flock`` on ``folder/.train.lock`` (the holder's pid inside).

    :meth:`acquire` raises a one-line RuntimeError when another process holds it; the OS
    releases it when the holder's file closes, which a dead process's always does.
    """

    def __init__(self, folder: Path):
        self.path = folder / LOCK_FILE
        self._file: TextIO | None = None

    def acquire(self) -> FolderLock:
        handle = open(self.path, "a+")
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise RuntimeError(
                f"out_dir {self.path.parent}: another training writes to it now (pid {holder}, lock {self.path}); "
                "wait for it to end, or use another out_dir"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        self._file = handle
        return self

    def release(self) -> None:
        if self._file is not None:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)
            self._file.close()
            self._file = None


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


#: The folder's config's own SHA-256, written beside its fields: a config edited by hand (to let
#: another training resume the folder) is refused.
CONFIG_SHA256 = "config_sha256"


def check_folder_config(folder: Path, record: dict[str, Any], *, resuming: bool) -> None:
    """Refuse to resume ``folder`` with a config other than the one it belongs to (budget fields
    aside), naming every differing field, or whose config is not the one written (its
    ``config_sha256``, absent or differing); then write ``record`` as the folder's config."""
    path = folder / CONFIG_FILE
    if resuming and path.is_file():
        stored = read_json_object(path)
        written = stored.pop(CONFIG_SHA256, None)
        if written != record_sha256(stored):
            why = f"it has no {CONFIG_SHA256}" if written is None else f"{CONFIG_SHA256} differs: edited by hand?"
            raise ValueError(
                f"cannot resume {folder}: {path.name} is not the config written ({why}); use another out_dir, or "
                "resume=False to train it anew"
            )
        differences = config_differences(stored, record)
        if differences:
            raise ValueError(
                f"cannot resume {folder}: it belongs to another training config ({'; '.join(differences)}); "
                "use another out_dir, or resume=False to train it anew"
            )
    atomic_write_json(path, {**record, CONFIG_SHA256: record_sha256(record)})


def check_budget(folder: Path, checkpoint: PolicyMetadata, episodes: int) -> None:
    """Refuse to resume ``folder`` with a budget of ``episodes`` below what its checkpoint has
    trained: below both its episodes and the budget it was trained for (a run's last update may
    pass its budget: a budget of 10 in batches of 4 trains 12), the folder's config would say a
    budget its policy was not trained by."""
    trained, budget = int(checkpoint.training["checkpoint"]["episodes"]), checkpoint.training.get("episodes_budget")
    floor = trained if budget is None else min(trained, int(budget))
    if episodes < floor:
        raise TrainConfigError(
            "episodes",
            lambda n: (
                f"{n('episodes')} {episodes} is below what {folder} has already trained ({trained} episodes, "
                f"for a budget of {budget}); allowed: {n('episodes')} >= {floor} to go on with it (another "
                f"{n('out_dir')} trains anew)"
            ),
        )


def check_stop(folder: Path, checkpoint: PolicyMetadata, stop_after: int | None) -> None:
    """Refuse to resume ``folder`` with a stop below what its checkpoint has trained, unless the
    checkpoint is where that stop stops (the first update past it: a stop at any count past the
    one its last update's rollout began at); such a call would return a policy trained past it."""
    state = checkpoint.training["checkpoint"]
    trained, floor = int(state["episodes"]), state.get("stops_after_from")  # None: a checkpoint of no stop
    if stop_after is None or stop_after >= trained or (floor is not None and stop_after >= int(floor)):
        return
    lowest = trained if floor is None else int(floor)
    raise TrainConfigError(
        "stop_after_episodes",
        lambda n: (
            f"{n('stop_after_episodes')} {stop_after} is below what {folder} has already trained ({trained} "
            + (
                "episodes"
                if floor is None
                else f"episodes: the stop of {n('stop_after_episodes')} {lowest} to {trained}"
            )
            + f"); allowed: {n('stop_after_episodes')} >= {lowest}, or none to go on to the budget (another "
            f"{n('out_dir')} trains anew)"
        ),
    )


def random_generator_states() -> dict[str, Any]:
    """The states of torch's, numpy's and Python's global generators, as JSON (PPO samples its
    actions with torch and shuffles its minibatches with numpy)."""
    name, keys, position, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 (the global generator SB3 draws from)
    version, python_state, python_gauss = random.getstate()
    return {
        "torch": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode("ascii"),
        "numpy": [name, [int(k) for k in keys], int(position), int(has_gauss), float(gauss)],
        "python": [version, list(python_state), python_gauss],
    }


def set_random_generator_states(states: dict[str, Any]) -> None:
    """Restore what :func:`random_generator_states` recorded."""
    torch_state = np.frombuffer(base64.b64decode(states["torch"]), dtype=np.uint8).copy()
    torch.set_rng_state(torch.from_numpy(torch_state))
    name, keys, position, has_gauss, gauss = states["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), position, has_gauss, gauss))  # noqa: NPY002 (as above)
    version, python_state, python_gauss = states["python"]
    random.setstate((version, tuple(python_state), python_gauss))


def resume_seed(seed: int, episodes_done: int) -> int:
    """The envs' seed of a run resumed after ``episodes_done`` episodes (``seed``: the run's)."""
    return int(np.random.SeedSequence([seed, episodes_done]).generate_state(1)[0])


def behind(policy_path: Path, timesteps: int) -> bool:
    """Whether the policy file at ``policy_path`` was saved at another step count than ``timesteps``."""
    return read_metadata(policy_path).training.get("timesteps") != timesteps


def load_return_normaliser(venv: VecNormalize, metadata: PolicyMetadata) -> None:
    venv.ret_rms.mean, venv.ret_rms.var, venv.ret_rms.count = (
        np.float64(metadata.return_normaliser[0]),
        np.float64(metadata.return_normaliser[1]),
        metadata.return_normaliser[2],
    )


class PolicySnapshot:
    """Saves the model being trained as a policy file: its state design, scales, rate bounds,
    action layout and ``training`` record, with the run's normaliser statistics."""

    def __init__(
        self, *, state: str, scales: ObservationScales, scenario: Scenario, layout: ActionLayout | None, training: dict
    ):
        self.state = state
        self.scales = scales
        self.scenario = scenario
        self.layout = layout
        self.training = training

    def metadata(self, model: PPO, training: dict[str, Any]) -> PolicyMetadata:
        venv = model.get_vec_normalize_env()
        assert venv is not None
        ret = venv.ret_rms
        return PolicyMetadata(
            state=self.state,
            scales=self.scales,
            min_rate_veh_h=self.scenario.min_rate_veh_h,
            max_rate_veh_h=self.scenario.max_rate_veh_h,
            normaliser=ObservationNormaliser.from_vec_normalize(venv),
            return_normaliser=(float(ret.mean), float(ret.var), float(ret.count)),
            training=training,
            critic_features=CRITIC_FEATURES if training.get("privileged_critic") else (),
            action=self.layout,
        )

    def save(self, path: Path, model: PPO, training: dict[str, Any]) -> Path:
        return save_policy(path, model, self.metadata(model, training))
