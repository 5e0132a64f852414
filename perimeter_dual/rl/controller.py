"""The PPO adapter: a saved policy behind the core's Controller protocol, on either plant."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import BasePolicy

from perimeter_dual.core.registry import take_options
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation
from perimeter_dual.rl.policy_io import ObservationNormaliser, check_policy_site, read_metadata
from perimeter_dual.rl.spaces import (
    ActionLayout,
    ObservationScales,
    PIFeedback,
    action_to_rate,
    gate_rates,
    policy_input,
    state_dimension,
)

__all__ = ["PPOController", "build_ppo"]


class PPOController:
    """Acts with a PPO policy, deterministically (the mean of the Gaussian, clipped to [-1, 1]).

    Works on one observation and, elementwise, on a batch (the arrays of a batch plant's
    observation). The state is scaled with the *training* scales and normalised with the
    saved VecNormalize statistics; the action maps to [min_rate, max_rate] of the training
    scenario, one rate for every meter of the scenario it runs on. A policy trained with a
    privileged critic (see :mod:`perimeter_dual.rl.policy`) gets zeros for the critic-only
    inputs, which its actor never reads. A policy of a per-gate design (``action``, an
    :class:`~perimeter_dual.rl.spaces.ActionLayout`: balanced, per-class, per-gate) sets one
    rate per class of gates, split over the class's gates by queue balancing, and per-class and
    per-gate policies also see their classes' queues. A pi-residual policy corrects the PI law its
    layout records, which runs beside it from each ``reset``.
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
        action: ActionLayout | None = None,
        trained: dict[str, Any] | None = None,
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
        self.trained = dict(trained or {})
        self.layout = action if action is not None and action.kind != "homogeneous" else None
        self.scenario: Scenario | None = None
        self._feedback: PIFeedback | None = None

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
            action=metadata.action,
            trained=_how_trained(metadata.training),
        )

    def reset(self, scenario: Scenario) -> None:
        if self.layout is not None:
            self.layout.check_gates(scenario)
            self._feedback = self.layout.feedback(scenario)  # pi-residual: PI beside the policy
        self.scenario = scenario

    def actions_for_inputs(self, inputs: np.ndarray) -> np.ndarray:
        """The deterministic actions, shape (n, k), for actor inputs of shape (n, d) (zeros
        stand in for the critic-only inputs, which the actor never reads)."""
        x = np.atleast_2d(np.asarray(inputs, dtype=np.float32))
        padding = len(self.normaliser.mean) - x.shape[1]
        if padding > 0:
            x = np.concatenate([x, np.zeros((x.shape[0], padding), dtype=np.float32)], axis=1)
        with torch.no_grad():
            action, _ = self.policy.predict(self.normaliser.apply(x), deterministic=True)
        return np.asarray(action, dtype=float)

    def rate_for_states(self, states: np.ndarray) -> np.ndarray:
        """Metering rate per meter [veh/h] for scaled states of shape (d,) or (n, d) (a policy with
        one action for every meter)."""
        if self.layout is not None:
            raise ValueError(f"a {self.layout.kind} policy sets one rate per class of gates: use act()")
        x = np.asarray(states, dtype=np.float32)
        single = x.ndim == 1
        action = self.actions_for_inputs(x)
        rate = action_to_rate(action[:, 0], self.min_rate_veh_h, self.max_rate_veh_h)
        return rate[0] if single else rate

    def act(self, observation: Observation) -> np.ndarray:
        if self.scenario is None:
            raise RuntimeError("reset(scenario) the controller before act()")
        s, feedback = self.scenario, self._feedback
        if feedback is not None:
            feedback.observe(observation)
        inputs = policy_input(
            observation, self.state_design, self.scales, s, critic_state=False, layout=self.layout, feedback=feedback
        )
        if self.layout is None:
            rate = np.asarray(self.rate_for_states(inputs))
            return np.broadcast_to(gate_rates(rate, s), np.shape(observation.feeder_queue_veh)).copy()
        action = self.actions_for_inputs(inputs)
        action = action[0] if inputs.ndim == 1 else action
        return self.layout.rates(action, observation, s, self.min_rate_veh_h, self.max_rate_veh_h, feedback)

    def info(self) -> dict[str, Any]:
        return {
            "policy": self.source,
            "state": self.state_design,
            **({} if self.layout is None else {"action": self.layout.kind}),
            **({"trained": self.trained} if self.trained else {}),
        }


def _how_trained(training: dict[str, Any]) -> dict[str, Any]:
    """What a result says of its policy's training: the plant, the episodes it had when saved,
    the run's budget (a policy saved before its run reached the budget shows fewer: a partial
    run, or a kept best), and the policy it was fine-tuned from."""
    keys = ("plant", "episodes", "episodes_budget", "init_policy")
    return {k: training[k] for k in keys if training.get(k) is not None}


def build_ppo(scenario: Scenario, *, calibration: Any = None, options: dict[str, Any] | None = None) -> PPOController:
    """The registry's "ppo": ``options`` ``{"policy": FILE}`` (a policy saved by ``perimeter-dual
    train``). The policy carries its own scales and, for pi-residual designs, its PI law: the
    run's calibration does not enter it."""
    policy = take_options("ppo", options, {"policy": None})["policy"]
    if policy is None:
        raise ValueError("controller 'ppo' needs a policy file: --policy FILE (made by `perimeter-dual train`)")
    if not isinstance(policy, (str, Path)) or not Path(policy).is_file():
        raise ValueError(f"--policy {policy}: no such file")
    check_policy_site(Path(policy), scenario)
    return PPOController.from_file(policy)
