"""The gymnasium environment: a thin adapter over any Plant (state design, scaling, action mapping).

One step is one control cycle. The action a in [-1, 1] sets the same metering rate for every
meter, or with per-class / per-gate actions one rate per class of gates (see
:mod:`perimeter_dual.rl.spaces`, :class:`~perimeter_dual.rl.spaces.ActionLayout`); the reward
is the trips completed in the cycle, scaled to [0, 1]. An episode terminates when every trip is
generated and completed (the observation's ``done``) and is truncated when the plant truncates
it (its ``truncated``: the episode cap, or a SUMO stall) or at the scenario's episode cap
(``Scenario.n_control_cycles``).

Seeding: ``reset(seed=s)`` seeds the env's generator, which draws the replication seed of the
plant (from ``replication_seeds`` when given, otherwise from [0, 2**31 - 1)); the same seed
gives the same episode. ``reset(options={"replication_seed": k})`` runs replication k itself
(the plant's trips are those of ``run_episode(plant, controller, k)``).

Resuming an episode: :meth:`PerimeterEnv.in_flight` is the running episode as a JSON-able record
(its replication seed, the actions so far, the generator's state), and
``reset(options={"resume": record})`` takes the env back to where it was: the plants are
deterministic for a replication seed and the actions, so replaying them reaches the same state.
A training run's checkpoint keeps its envs' records, so that a resumed run goes on with the
episodes it was running.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from perimeter_dual.core.types import Observation, Plant
from perimeter_dual.rl.spaces import (
    CRITIC_FEATURES,
    ActionLayout,
    ObservationScales,
    PIFeedback,
    actor_dimension,
    policy_input,
    reward_from_completed,
)

__all__ = ["MAX_REPLICATION_SEED", "PerimeterEnv", "validate_replication_seeds"]

#: Replication seeds drawn without a pool lie in [0, MAX_REPLICATION_SEED).
MAX_REPLICATION_SEED = 2**31 - 1
_RESET_OPTIONS = ("replication_seed", "resume")


def validate_replication_seeds(seeds: Sequence[int] | None) -> tuple[int, ...] | None:
    """A non-empty tuple of non-negative integer seeds (or None); anything else raises ValueError."""
    if seeds is None:
        return None
    out = tuple(seeds)
    if not out or any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0 for s in out):
        raise ValueError(f"replication_seeds must be a non-empty sequence of integers >= 0; got {seeds!r}")
    return tuple(int(s) for s in out)


class PerimeterEnv(gym.Env[np.ndarray, np.ndarray]):
    """Perimeter control of one plant as a gymnasium env.

    ``plant_factory`` builds the plant (called once, here; a plant constructor starts no
    simulation). ``state``: "1d", "2d" or "6d". ``replication_seeds``: the pool the replication
    seed of each episode is drawn from (None: any seed in [0, 2**31 - 1)). ``scales``: the
    state and reward scales (default: :meth:`ObservationScales.for_scenario`). ``critic_state``:
    append the critic-only features to each observation (training with
    :class:`~perimeter_dual.rl.policy.PrivilegedCriticPolicy`); False gives the study's state.
    ``action``: "homogeneous" (the study's one action), "balanced", "per-class", "per-gate", or a
    policy's own :class:`~perimeter_dual.rl.spaces.ActionLayout`.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(
        self,
        plant_factory: Callable[[], Plant],
        *,
        state: str = "6d",
        replication_seeds: Sequence[int] | None = None,
        scales: ObservationScales | None = None,
        render_mode: str | None = None,
        critic_state: bool = False,
        action: str | ActionLayout = "homogeneous",
    ):
        if render_mode is not None:
            raise ValueError(f"PerimeterEnv renders nothing; render_mode must be None, got {render_mode!r}")
        self.render_mode = None
        self.state_design = state
        self.critic_state = bool(critic_state)
        self.plant = plant_factory()
        self.scenario = self.plant.scenario
        self.layout = action if isinstance(action, ActionLayout) else ActionLayout.for_scenario(action, self.scenario)
        self.layout.check_gates(self.scenario)
        dim = actor_dimension(state, self.layout) + (len(CRITIC_FEATURES) if self.critic_state else 0)
        self.scales = scales if scales is not None else ObservationScales.for_scenario(self.scenario)
        self.replication_seeds = validate_replication_seeds(replication_seeds)
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(self.layout.n_actions,), dtype=np.float32)
        self.replication_seed: int | None = None
        self._observation: Observation | None = None
        self._feedback: PIFeedback | None = None
        self._cycle = 0
        self._episode_over = True
        self._plant_s = 0.0
        self._actions: list[list[float]] = []  # this episode's, as step() took them

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = sorted(set(options) - set(_RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; allowed: {list(_RESET_OPTIONS)}")
        if "resume" in options:
            if len(options) > 1:
                raise ValueError(f"reset option 'resume' takes no other option; got {sorted(options)}")
            return self._resume(options["resume"])
        if "replication_seed" in options:
            replication = validate_replication_seeds([options["replication_seed"]])
            assert replication is not None
            self.replication_seed = replication[0]
        elif self.replication_seeds is not None:
            self.replication_seed = int(self.np_random.choice(np.asarray(self.replication_seeds)))
        else:
            self.replication_seed = int(self.np_random.integers(0, MAX_REPLICATION_SEED))
        start = time.perf_counter()
        observation = self.plant.reset(self.replication_seed)
        self._plant_s = time.perf_counter() - start  # the plant's own time this episode [s]
        self._observation = observation
        self._feedback = self.layout.feedback(self.scenario)  # pi-residual: PI beside the policy
        if self._feedback is not None:
            self._feedback.observe(observation)
        self._cycle = 0
        self._episode_over = False
        self._actions = []
        info = {"replication_seed": self.replication_seed, "time_s": float(observation.time_s)}
        return self._input(observation), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._episode_over:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        a = np.asarray(action, dtype=float).reshape(-1)
        k = self.layout.n_actions
        if a.shape != (k,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be {k} finite number(s) in [-1, 1]; got {action!r}")
        self._actions.append(a.tolist())
        s = self.scenario
        rates = self.layout.rates(a, self._observation, s, s.min_rate_veh_h, s.max_rate_veh_h, self._feedback)
        rate_veh_h = float(np.mean(rates))
        start = time.perf_counter()
        observation = self.plant.step(rates)
        self._plant_s += time.perf_counter() - start
        self._observation = observation
        if self._feedback is not None:
            self._feedback.observe(observation)
        self._cycle += 1
        terminated = bool(observation.done)
        truncated = (not terminated) and (bool(observation.truncated) or self._cycle >= self.scenario.n_control_cycles)
        info: dict[str, Any] = {
            "replication_seed": self.replication_seed,
            "time_s": float(observation.time_s),
            "metering_rate_veh_h": rate_veh_h,
            "trips_completed_veh": float(observation.trips_completed_veh),
        }
        if terminated or truncated:
            self._episode_over = True
            summary = self.plant.summary()
            info["tts_h"] = summary.tts_h
            info["status"] = str(summary.status)
            info["plant_s"] = self._plant_s
        reward = float(reward_from_completed(observation.trips_completed_veh, self.scales))
        return self._input(observation), reward, terminated, truncated, info

    def in_flight(self) -> dict[str, Any] | None:
        """The running episode as ``reset(options={"resume": ...})`` takes it back: its replication
        seed, the actions so far and the generator's state (None when no episode runs)."""
        if self._episode_over:
            return None
        return {
            "replication_seed": self.replication_seed,
            "actions": [list(a) for a in self._actions],
            "generator_state": self.np_random.bit_generator.state,
        }

    def _resume(self, record: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """Run ``record``'s replication again with its actions (:meth:`in_flight`), then restore the
        generator: the env is where it was when the record was made."""
        keys = ("replication_seed", "actions", "generator_state")
        if not isinstance(record, dict) or sorted(record) != sorted(keys):
            raise ValueError(f"reset option 'resume' must be an in_flight() record with the keys {list(keys)}")
        observation, info = self.reset(options={"replication_seed": record["replication_seed"]})
        for action in record["actions"]:
            observation, _, terminated, truncated, info = self.step(np.asarray(action, dtype=float))
            if terminated or truncated:
                raise ValueError(
                    f"reset option 'resume': replication {record['replication_seed']} ended before its last "
                    "recorded action (a record of another plant or scenario?)"
                )
        self.np_random.bit_generator.state = record["generator_state"]
        return observation, info

    def _input(self, observation: Observation) -> np.ndarray:
        critic = self.critic_state
        return policy_input(
            observation,
            self.state_design,
            self.scales,
            self.scenario,
            critic_state=critic,
            layout=self.layout,
            feedback=self._feedback,
        )

    def close(self) -> None:
        self.plant.close()
        super().close()
