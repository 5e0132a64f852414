"""The PPO adapter: a saved policy behind the core's Controller protocol, on either plant."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import BasePolicy

from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation
from perimeter_dual.rl.policy_io import ObservationNormaliser, read_metadata
from perimeter_dual.rl.spaces import ObservationScales, action_to_rate, state_dimension, state_vector

__all__ = ["PPOController"]


class PPOController:
    """Acts with a PPO policy, deterministically (the mean of the Gaussian, clipped to [-1, 1]).

    Works on one observation and, elementwise, on a batch (the arrays of a batch plant's
    observation). The state is scaled with the *training* scales and normalised with the
    saved VecNormalize statistics; the action maps to [min_rate, max_rate] of the training
    scenario, one rate for every meter of the scenario it runs on. A policy trained with a
    privileged critic (see :mod:`perimeter_dual.rl.policy`) gets zeros for the critic-only
    inputs, which its actor never reads.
    Build it with :meth:`from_file` (a saved ``.zip``) or from an in-memory policy.
    """

    name = "ppo"

    def __init__(
        self,
        policy: BasePolicy,
        *,
        state: str,
        scales: ObservationScales,
        normaliser: ObservationNormaliser,
        min_rate_veh_h: float,
        max_rate_veh_h: float,
        source: str = "",
    ):
        state_dimension(state)
        if not 0 < min_rate_veh_h <= max_rate_veh_h:
            raise ValueError(f"need 0 < min_rate_veh_h <= max_rate_veh_h; got {min_rate_veh_h}, {max_rate_veh_h}")
        self.policy = policy
        self.state_design = state
        self.scales = scales
        self.normaliser = normaliser
        self.min_rate_veh_h = float(min_rate_veh_h)
        self.max_rate_veh_h = float(max_rate_veh_h)
        self.source = source
        self.scenario: Scenario | None = None

    @classmethod
    def from_file(cls, policy_path: str | Path) -> PPOController:
        """Load a policy saved by :func:`perimeter_dual.rl.training.train` (model, scales, normaliser)."""
        from stable_baselines3 import PPO

        path = Path(policy_path)
        metadata = read_metadata(path)
        model = PPO.load(path, device="cpu")
        return cls(
            model.policy,
            state=metadata.state,
            scales=metadata.scales,
            normaliser=metadata.normaliser,
            min_rate_veh_h=metadata.min_rate_veh_h,
            max_rate_veh_h=metadata.max_rate_veh_h,
            source=str(path),
        )

    def reset(self, scenario: Scenario) -> None:
        self.scenario = scenario

    def rate_for_states(self, states: np.ndarray) -> np.ndarray:
        """Metering rate per meter [veh/h] for scaled states of shape (d,) or (n, d)."""
        x = np.asarray(states, dtype=np.float32)
        single = x.ndim == 1
        x = np.atleast_2d(x)
        padding = len(self.normaliser.mean) - x.shape[1]
        if padding > 0:
            x = np.concatenate([x, np.zeros((x.shape[0], padding), dtype=np.float32)], axis=1)
        batch = self.normaliser.apply(x)
        with torch.no_grad():
            action, _ = self.policy.predict(batch, deterministic=True)
        rate = action_to_rate(np.asarray(action, dtype=float)[:, 0], self.min_rate_veh_h, self.max_rate_veh_h)
        return rate[0] if single else rate

    def act(self, observation: Observation) -> np.ndarray:
        if self.scenario is None:
            raise RuntimeError("reset(scenario) the controller before act()")
        rate = np.asarray(self.rate_for_states(state_vector(observation, self.state_design, self.scales)))
        shape = np.shape(observation.feeder_queue_veh)
        return np.broadcast_to(rate[..., None], shape).copy()

    def info(self) -> dict[str, Any]:
        return {"policy": self.source, "state": self.state_design}
