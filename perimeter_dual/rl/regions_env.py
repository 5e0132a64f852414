"""A Gymnasium environment over a multi-region plant (issue 35): PPO with one action per
controlled boundary, centralised.

The state, per region i (in the partition's order): its accumulation, its outer gates' queue
and its inner backlog, each as a share of its critical accumulation N_cr,i (clipped to
[0, :data:`FEATURE_CAP`]); then the time as a share of the demand's end. The action, in
[-1, 1]: one per boundary, mapped onto the plant's ``u_bounds``; then one per region with outer
gates, the share of their open capacity every one of its gates lets in. The reward of a cycle is
minus the vehicle-hours the network held over it (inside the regions, at the gates and in the
backlogs: the TTS the cycle adds, by the trapezoid rule), over the sum of the critical
accumulations times one hour: an episode's return is minus its TTS in those units.

The plant is a batch of one episode of the macro plant (:meth:`RegionsCalibration.plant`); the
micro plant takes the same actions through :class:`~perimeter_dual.rl.regions_ppo.RegionsPPO`.
Each reset draws the episode's demand-noise seed from the environment's own generator (seeded
from ``seed``); the seeds of :data:`TRAINING_SEEDS_FROM` on are never an evaluation seed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["FEATURE_CAP", "TRAINING_SEEDS_FROM", "RegionsEnv", "RegionsLayout", "RegionsVecEnv"]

#: Features are clipped to this many critical accumulations.
FEATURE_CAP = 10.0
#: Training episodes draw their seeds at and above this (evaluation uses seeds below it).
TRAINING_SEEDS_FROM = 1_000_000


class RegionsLayout:
    """How a multi-region plant's observation becomes PPO's state and PPO's action becomes the
    plant's controls (the same for the macro and the micro plant of one partition)."""

    def __init__(self, plant: Any):
        net = plant.network
        self.k = net.k
        self.critical = np.array([m.critical_accumulation_veh for m in net.regions])
        self.gate_region = np.array(net.gate_regions, dtype=int)
        self.gated_regions = sorted(set(net.gate_regions))
        self.n_boundaries = len(net.boundaries)
        self.u_bounds = plant.u_bounds
        self.open_gate_veh_h = np.asarray(plant.open_gate_veh_h, dtype=float)
        self.end_s = float(plant.demand.end_s)

    @property
    def state_dimension(self) -> int:
        return 3 * self.k + 1

    @property
    def action_dimension(self) -> int:
        return self.n_boundaries + len(self.gated_regions)

    def to_dict(self) -> dict[str, Any]:
        return {
            "regions": self.k,
            "critical_accumulation_veh": self.critical.tolist(),
            "gate_regions": self.gate_region.tolist(),
            "boundaries": self.n_boundaries,
            "u_bounds": list(self.u_bounds),
            "demand_end_s": self.end_s,
        }

    def features(self, observation: Any) -> np.ndarray:
        """(B, state_dimension) from a batched observation."""
        batch = observation.region_accumulation_veh.shape[0]
        queue = np.zeros((batch, self.k))
        if self.gate_region.size:
            np.add.at(queue.T, self.gate_region, observation.gate_queue_veh.T)
        parts = [observation.region_accumulation_veh, queue, observation.inner_backlog_veh]
        scaled = np.concatenate([p / self.critical for p in parts], axis=1)
        clock = np.full((batch, 1), observation.time_s / self.end_s)
        return np.clip(np.concatenate([scaled, clock], axis=1), 0.0, FEATURE_CAP).astype(np.float32)

    def controls(self, action: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """(gate_rate_veh_h, boundary_control) for a (B, action_dimension) action in [-1, 1]."""
        a = (np.clip(np.asarray(action, dtype=float), -1.0, 1.0) + 1.0) / 2.0
        a = a.reshape(-1, self.action_dimension)
        low, high = self.u_bounds
        u = low + a[:, : self.n_boundaries] * (high - low)
        if not self.gate_region.size:
            return None, u
        share = a[:, self.n_boundaries :]
        column = [self.gated_regions.index(r) for r in self.gate_region]
        return share[:, column] * self.open_gate_veh_h, u

    def held_veh(self, observation: Any) -> np.ndarray:
        """(B,) vehicles the network holds: inside, at the gates, in the backlogs."""
        return (
            observation.region_accumulation_veh.sum(axis=1)
            + observation.gate_queue_veh.sum(axis=1)
            + observation.inner_backlog_veh.sum(axis=1)
        )


class RegionsEnv(gym.Env):
    """One macro multi-region episode at a time (see the module docstring). ``make_plant()``
    returns a fresh plant; ``seed`` seeds the draws of the episodes' noise seeds."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, make_plant: Callable[[], Any], seed: int = 0):
        self.plant = make_plant()
        self.layout = RegionsLayout(self.plant)
        self.observation_space = gym.spaces.Box(0.0, FEATURE_CAP, (self.layout.state_dimension,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.layout.action_dimension,), np.float32)
        self._draws = np.random.default_rng([TRAINING_SEEDS_FROM, seed])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._draws = np.random.default_rng([TRAINING_SEEDS_FROM, seed])
        episode_seed = TRAINING_SEEDS_FROM + int(self._draws.integers(0, 2**31 - 1))
        self._observation = self.plant.reset([episode_seed])
        return self.layout.features(self._observation)[0], {"seed": episode_seed}

    def step(self, action: np.ndarray):
        before = self._observation
        self._observation = self.plant.step(*self.layout.controls(action))
        reward = _reward(self.layout, before, self._observation, self.plant.cycle_s)[0]
        done, truncated = bool(self._observation.done[0]), bool(self._observation.truncated[0])
        info = {"tts_h": self.plant.summaries()[0].tts_h} if (done or truncated) else {}
        return self.layout.features(self._observation)[0], float(reward), done, truncated, info


def _reward(layout: RegionsLayout, before: Any, after: Any, cycle_s: float) -> np.ndarray:
    """Minus the vehicle-hours held over the cycle (trapezoid), over the critical accumulations' sum."""
    held = 0.5 * (layout.held_veh(before) + layout.held_veh(after))
    return -held * (cycle_s / 3600.0) / float(layout.critical.sum())


class RegionsVecEnv(VecEnv):
    """``n_envs`` macro episodes stepped as one batch of the plant (SB3's VecEnv interface): an
    episode that has completed holds no vehicle and earns 0 until every episode of the batch has
    ended (or the plant's cap is reached); then all end together and a new batch starts, each
    episode with its own noise seed drawn from ``seed``. The returns are those of
    :class:`RegionsEnv`'s episodes."""

    def __init__(self, make_plant: Callable[[], Any], n_envs: int, seed: int = 0):
        self.plant = make_plant()
        self.layout = RegionsLayout(self.plant)
        observation_space = gym.spaces.Box(0.0, FEATURE_CAP, (self.layout.state_dimension,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (self.layout.action_dimension,), np.float32)
        self.render_mode = None
        super().__init__(n_envs, observation_space, action_space)
        self._draws = np.random.default_rng([TRAINING_SEEDS_FROM, seed])
        self._returns = np.zeros(n_envs)
        self._lengths = np.zeros(n_envs, dtype=int)

    def _start(self) -> np.ndarray:
        seeds = TRAINING_SEEDS_FROM + self._draws.integers(0, 2**31 - 1, self.num_envs)
        self._observation = self.plant.reset([int(s) for s in seeds])
        self._returns[:], self._lengths[:] = 0.0, 0
        return self.layout.features(self._observation)

    def reset(self) -> np.ndarray:
        return self._start()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        before = self._observation
        self._observation = self.plant.step(*self.layout.controls(self._actions))
        reward = _reward(self.layout, before, self._observation, self.plant.cycle_s)
        self._returns += reward
        self._lengths += 1
        features = self.layout.features(self._observation)
        over = bool(np.all(self._observation.done) or np.any(self._observation.truncated))
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if over:
            for e, summary in enumerate(self.plant.summaries()):
                infos[e] = {
                    "terminal_observation": features[e],
                    "TimeLimit.truncated": not bool(self._observation.done[e]),
                    "episode": {"r": float(self._returns[e]), "l": int(self._lengths[e]), "tts_h": summary.tts_h},
                }
            features = self._start()
        return features, reward.astype(np.float32), np.full(self.num_envs, over), infos

    def close(self) -> None:
        self.plant.close()

    def seed(self, seed: int | None = None):
        if seed is not None:
            self._draws = np.random.default_rng([TRAINING_SEEDS_FROM, seed])
        return [seed] * self.num_envs

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
        raise NotImplementedError("RegionsVecEnv steps one batched plant: it has no per-env methods")

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)
