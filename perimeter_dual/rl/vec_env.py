"""An SB3 VecEnv that steps whole batches of episodes in numpy (the batched macro plant).

A batch plant (e.g. :class:`macro.plant.BatchMacroPlant`) runs B episodes on one shared clock.
Episodes end at different cycles, and a finished env must start a new episode at once, so the
VecEnv keeps *cohorts*: the envs that started their episode in the same step share one batch
plant. Every step advances each cohort by one cycle (one numpy evaluation per sub-step for the
whole cohort); the envs that finished in that step start together in a new cohort. A cohort
is dropped once none of its envs is still in it. The cohort count stays small because
episodes of similar policies end within a few cycles of each other; an env left behind by its
cohort's other members is still stepped with them, at no cost in correctness.

Each new episode's replication seed is drawn from ``replication_seeds`` by a generator
seeded with ``seed`` (:meth:`seed` re-seeds it), so a VecEnv run is reproducible, and the env
with replication seed k sees exactly what ``PerimeterEnv`` sees with ``replication_seed=k``.

Resuming the running episodes: :meth:`BatchPlantVecEnv.in_flight` is every cohort as a JSON-able
record (its envs, replication seeds, the generator's state its variants were drawn from and the
actions it was stepped with), and :meth:`BatchPlantVecEnv.resume_in_flight` replays them: the
plants are deterministic for their seeds, variants and actions, so a training checkpoint that
keeps the record resumes with the episodes the interrupted run was running.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import BatchPlant, Observation
from perimeter_dual.rl.env import MAX_REPLICATION_SEED, validate_replication_seeds
from perimeter_dual.rl.spaces import (
    CRITIC_FEATURES,
    ActionLayout,
    ObservationScales,
    PIFeedback,
    actor_dimension,
    policy_input,
    reward_from_completed,
)

__all__ = ["BatchPlant", "BatchPlantVecEnv"]


@dataclass
class _Cohort:
    plant: BatchPlant
    members: np.ndarray  # env index of each batch slot
    replication_seeds: np.ndarray
    active: np.ndarray  # slot still holds its env's current episode
    observation: Observation  # the last one, at the start of the next cycle
    feedback: PIFeedback | None  # pi-residual: PI beside the policy, for the cohort's batch
    variant_rng_state: dict[str, Any] | None  # the generator before the cohort's variants were drawn
    actions: list[list[list[float]]]  # per step, the (B, k) actions the cohort was stepped with


class BatchPlantVecEnv(VecEnv):
    """``n_envs`` perimeter-control episodes stepped in batches (see the module docstring).

    ``batch_plant_factory`` builds an empty batch plant (called once per cohort).
    ``state``, ``scales``: as in :class:`~perimeter_dual.rl.env.PerimeterEnv`.
    ``replication_seeds``: pool of replication seeds (None: any seed in [0, 2**31 - 1)).
    ``seed``: seed of the generator that draws them. ``critic_state``: append the critic-only
    features, as :class:`~perimeter_dual.rl.env.PerimeterEnv` does. ``draw_variants(rng, n,
    scenario)``: what each of ``n`` new episodes draws instead of the plant's own region model
    and demand (e.g. :meth:`~perimeter_dual.rl.randomise.Randomisation.draw`), from the same
    generator as the seeds (so a resumed run draws what the interrupted one would have).
    ``action``: as in :class:`~perimeter_dual.rl.env.PerimeterEnv`.
    """

    def __init__(
        self,
        batch_plant_factory: Callable[[], BatchPlant],
        n_envs: int,
        *,
        state: str = "6d",
        replication_seeds: Sequence[int] | None = None,
        seed: int | None = 0,
        scales: ObservationScales | None = None,
        critic_state: bool = False,
        draw_variants: Callable[[np.random.Generator, int, Scenario], Sequence[Any] | None] | None = None,
        action: str | ActionLayout = "homogeneous",
    ):
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1; got {n_envs!r}")
        self.render_mode = None
        self._factory = batch_plant_factory
        self._draw_variants = draw_variants
        probe = batch_plant_factory()
        self.scenario: Scenario = probe.scenario
        self.fidelity = probe.fidelity
        self.state_design = state
        self.scales = scales if scales is not None else ObservationScales.for_scenario(self.scenario)
        self.replication_seeds = validate_replication_seeds(replication_seeds)
        self.critic_state = bool(critic_state)
        self.layout = action if isinstance(action, ActionLayout) else ActionLayout.for_scenario(action, self.scenario)
        self.layout.check_gates(self.scenario)
        dim = actor_dimension(state, self.layout) + (len(CRITIC_FEATURES) if self.critic_state else 0)
        self._dim = dim
        observation_space = gym.spaces.Box(0.0, 1.0, shape=(dim,), dtype=np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, shape=(self.layout.n_actions,), dtype=np.float32)
        super().__init__(n_envs, observation_space, action_space)
        self._rng = np.random.default_rng(seed)
        self._cohorts: list[_Cohort] = []
        self._actions: np.ndarray | None = None
        self.current_replication_seeds = np.full(n_envs, -1, dtype=np.int64)

    # -- seeds ------------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Re-seed the generator of replication seeds (takes effect from the next draw)."""
        self._rng = np.random.default_rng(seed)
        return [seed] * self.num_envs

    def rng_state(self) -> dict[str, Any]:
        """The generator's state (JSON-ready), to resume a run exactly."""
        return self._rng.bit_generator.state

    def set_rng_state(self, state: dict[str, Any]) -> None:
        self._rng.bit_generator.state = state

    def _draw_seeds(self, n: int) -> np.ndarray:
        if self.replication_seeds is not None:
            return self._rng.choice(np.asarray(self.replication_seeds, dtype=np.int64), size=n)
        return self._rng.integers(0, MAX_REPLICATION_SEED, size=n, dtype=np.int64)

    def _start_cohort(self, members: np.ndarray, seeds: np.ndarray | None = None) -> np.ndarray:
        seeds = self._draw_seeds(members.size) if seeds is None else np.asarray(seeds, dtype=np.int64)
        variant_state = None if self._draw_variants is None else self._rng.bit_generator.state
        cohort = self._new_cohort(members, seeds, self._rng)
        cohort.variant_rng_state = variant_state
        self._cohorts.append(cohort)
        self.current_replication_seeds[members] = seeds
        return self._input(cohort.observation, cohort.feedback)

    def _new_cohort(self, members: np.ndarray, seeds: np.ndarray, rng: np.random.Generator) -> _Cohort:
        """A fresh batch plant reset for ``seeds`` (its variants drawn from ``rng``)."""
        plant = self._factory()
        variants = None if self._draw_variants is None else self._draw_variants(rng, members.size, self.scenario)
        replications = [int(s) for s in seeds]
        observation = plant.reset(replications) if variants is None else plant.reset(replications, variants)
        slots = np.ones(members.size, bool)
        feedback = self.layout.feedback(self.scenario)
        if feedback is not None:
            feedback.observe(observation)
        return _Cohort(plant, members.copy(), seeds, slots, observation, feedback, None, [])

    # -- resuming the running episodes --------------------------------------------------------
    def in_flight(self) -> dict[str, Any]:
        """Every cohort as :meth:`resume_in_flight` takes it back (JSON-able)."""
        return {
            "cohorts": [
                {
                    "members": [int(m) for m in c.members],
                    "replication_seeds": [int(s) for s in c.replication_seeds],
                    "active": [bool(a) for a in c.active],
                    "variant_rng_state": c.variant_rng_state,
                    "actions": c.actions,
                }
                for c in self._cohorts
            ]
        }

    def resume_in_flight(self, record: dict[str, Any]) -> np.ndarray:
        """Rebuild the cohorts of ``record`` (:meth:`in_flight`) by replaying their actions; the
        states of every env, as :meth:`step_wait` last returned them. The seed generator is not
        touched (restore it with :meth:`set_rng_state`)."""
        self.close()
        states = np.zeros((self.num_envs, self._dim), dtype=np.float32)
        covered = np.zeros(self.num_envs, dtype=bool)
        for saved in record["cohorts"]:
            rng = np.random.default_rng()
            if saved["variant_rng_state"] is not None:
                rng.bit_generator.state = saved["variant_rng_state"]
            members = np.asarray(saved["members"], dtype=np.int64)
            seeds = np.asarray(saved["replication_seeds"], dtype=np.int64)
            cohort = self._new_cohort(members, seeds, rng)
            cohort.variant_rng_state = saved["variant_rng_state"]
            for actions in saved["actions"]:
                cohort.actions.append(actions)
                cohort.observation = cohort.plant.step(self._gate_rates(np.asarray(actions, dtype=float), cohort))
                if cohort.feedback is not None:
                    cohort.feedback.observe(cohort.observation)
            cohort.active = np.asarray(saved["active"], dtype=bool)
            live = members[cohort.active]
            states[live] = self._input(cohort.observation, cohort.feedback)[cohort.active]
            covered[live] = True
            self.current_replication_seeds[live] = seeds[cohort.active]
            self._cohorts.append(cohort)
        if not covered.all():
            raise ValueError(
                f"a batch in-flight record must hold every env's episode; envs {np.nonzero(~covered)[0]} lack one"
            )
        return states

    def episode_starts(self) -> np.ndarray:
        """Per env: whether its running episode has not been stepped yet."""
        starts = np.zeros(self.num_envs, dtype=bool)
        for cohort in self._cohorts:
            starts[cohort.members[cohort.active]] = not cohort.actions
        return starts

    def _input(self, observation: Observation, feedback: PIFeedback | None) -> np.ndarray:
        critic = self.critic_state
        return policy_input(
            observation,
            self.state_design,
            self.scales,
            self.scenario,
            critic_state=critic,
            layout=self.layout,
            feedback=feedback,
        )

    # -- VecEnv -----------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        return self.reset_with_seeds(None)

    def reset_with_seeds(self, replication_seeds: Sequence[int] | None) -> np.ndarray:
        """Start every env anew: with these replication seeds (one per env) or drawn ones."""
        self.close()
        seeds = None
        if replication_seeds is not None:
            checked = validate_replication_seeds(replication_seeds)
            assert checked is not None
            if len(checked) != self.num_envs:
                raise ValueError(f"need one replication seed per env ({self.num_envs}); got {len(checked)}")
            seeds = np.asarray(checked, dtype=np.int64)
        return self._start_cohort(np.arange(self.num_envs), seeds)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=float).reshape(self.num_envs, -1)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None or not self._cohorts:
            raise RuntimeError("reset() the VecEnv and call step_async() before step_wait()")
        actions, self._actions = self._actions, None
        states = np.zeros((self.num_envs, self._dim), dtype=np.float32)
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        ended: list[int] = []
        for cohort in self._cohorts:
            cohort.actions.append(actions[cohort.members].tolist())
            observation = cohort.plant.step(self._gate_rates(actions[cohort.members], cohort))
            cohort.observation = observation
            if cohort.feedback is not None:
                cohort.feedback.observe(observation)
            cohort_states = self._input(observation, cohort.feedback)
            live = cohort.active
            envs = cohort.members[live]
            states[envs] = cohort_states[live]
            rewards[envs] = reward_from_completed(observation.trips_completed_veh, self.scales)[live]
            terminated = np.asarray(observation.done, dtype=bool)
            over = live & (terminated | np.asarray(observation.truncated, dtype=bool))
            if not over.any():
                continue
            summaries = cohort.plant.summaries()
            for slot in np.nonzero(over)[0]:
                env = int(cohort.members[slot])
                dones[env] = True
                infos[env] = {
                    "terminal_observation": cohort_states[slot].copy(),
                    "TimeLimit.truncated": bool(not terminated[slot]),
                    "replication_seed": int(cohort.replication_seeds[slot]),
                    "tts_h": summaries[slot].tts_h,
                }
                ended.append(env)
            cohort.active = live & ~over
        for cohort in [c for c in self._cohorts if not c.active.any()]:
            cohort.plant.close()
        self._cohorts = [c for c in self._cohorts if c.active.any()]
        if ended:
            members = np.asarray(sorted(ended), dtype=np.int64)
            states[members] = self._start_cohort(members)
        return states, rewards, dones, infos

    def _gate_rates(self, actions: np.ndarray, cohort: _Cohort) -> np.ndarray:
        """Rates per gate (B, n_feeders) of a cohort's actions (B, k), from the cycle's first observation."""
        s = self.scenario
        return self.layout.rates(actions, cohort.observation, s, s.min_rate_veh_h, s.max_rate_veh_h, cohort.feedback)

    @property
    def n_cohorts(self) -> int:
        """Batch plants currently stepped (one per distinct episode start among the envs)."""
        return len(self._cohorts)

    def close(self) -> None:
        for cohort in self._cohorts:
            cohort.plant.close()
        self._cohorts = []

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute is the VecEnv's own (all envs share it)."""
        value = getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set a shared attribute: only for all envs at once (they share one object)."""
        if sorted(self._indices(indices)) != list(range(self.num_envs)):
            raise ValueError("BatchPlantVecEnv attributes are shared by all envs; set them for all indices")
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of the VecEnv once per requested env (SB3's interface; arguments go to the method)."""
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]
