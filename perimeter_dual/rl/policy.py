"""An actor-critic policy whose critic sees more than its actor (an asymmetric actor-critic).

The network input is the state design's d variables followed by the critic-only features of
:data:`perimeter_dual.rl.spaces.CRITIC_FEATURES`. The actor's features extractor keeps the
first d columns and zeroes the rest, so the actor (and the deterministic policy a
:class:`~perimeter_dual.rl.controller.PPOController` runs) depends on the state alone; the
critic reads every column. Separate actor and critic networks, as SB3's default for PPO.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

__all__ = ["ActorStateMask", "PrivilegedCriticPolicy"]


class ActorStateMask(BaseFeaturesExtractor):
    """Features = the input with every column from ``actor_state_dim`` on set to zero."""

    def __init__(self, observation_space: gym.spaces.Box, actor_state_dim: int):
        width = int(observation_space.shape[0])
        if not 1 <= actor_state_dim <= width:
            raise ValueError(f"actor_state_dim must be in [1, {width}]; got {actor_state_dim!r}")
        super().__init__(observation_space, width)
        mask = torch.zeros(width)
        mask[:actor_state_dim] = 1.0
        self.register_buffer("mask", mask)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return observations.flatten(1) * self.mask


class PrivilegedCriticPolicy(ActorCriticPolicy):
    """:class:`ActorCriticPolicy` whose actor reads only the first ``actor_state_dim`` inputs."""

    def __init__(self, *args: Any, actor_state_dim: int, **kwargs: Any):
        kwargs["share_features_extractor"] = False
        self.actor_state_dim = int(actor_state_dim)
        super().__init__(*args, **kwargs)
        # The mask has no parameters, so the optimiser built above is unaffected.
        self.pi_features_extractor = ActorStateMask(self.observation_space, self.actor_state_dim)
        self.features_extractor = self.pi_features_extractor

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["actor_state_dim"] = self.actor_state_dim
        return data
