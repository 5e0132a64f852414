"""Training rollouts on Ray: an SB3 ``VecEnv`` whose envs are Ray actors, one env (and so one
libsumo simulation) per actor, on a local Ray or a cluster of any size.

:class:`RayVecEnv` speaks SB3's ``SubprocVecEnv`` protocol step for step (the same seeds, the
same automatic resets, the same ``terminal_observation`` and ``TimeLimit.truncated``), so the
same training gives the same trajectories, and the same policy, on Ray and in local worker
processes.

Workers that fail. The driver keeps, for every env, how its current episode began (the reset's
seed and options, or the env's generator state before an automatic reset) and the actions
applied since. When an actor dies (a SUMO segfault, a killed actor or node), when its env raises,
or when a step does not come back within ``step_timeout_s`` (a stall: the actor is killed), a new
actor starts, replays the episode to where it was (the plants are deterministic for a
replication seed and the actions, so the replay reaches the same state) and applies the step
again: the rollout is the one a healthy worker would have given. After ``max_retries`` failed
replays of one step the episode is *lost*: the env returns a truncated transition (reward 0,
the last observation as terminal observation, ``info["lost_episode"]``), and starts the next
episode. Every failure is recorded in :attr:`RayVecEnv.events` (retried or lost, what failed,
how many steps were replayed); the trainer writes them to ``worker_events.json`` and does not
count a lost episode towards the budget.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

__all__ = ["RayVecEnv"]

#: How a worker's episode began: {"seed": s, "options": o} (a reset from the driver) or
#: {"generator": state} (an automatic reset, from the env's generator in that state).
EpisodeStart = dict[str, Any]


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ValueError("training on Ray needs Ray: pip install -c constraints.txt '.[ray]'") from None
    return ray


class _EnvWorker:
    """One env in a Ray actor: SB3's subprocess worker as methods, plus the replay of an episode."""

    def __init__(self, env_fn: Callable[[], gym.Env]):
        self.env = env_fn()
        self.reset_info: dict[str, Any] = {}

    def spaces(self) -> tuple[gym.Space, gym.Space]:
        return self.env.observation_space, self.env.action_space

    def _generator_state(self) -> dict[str, Any]:
        return self.env.unwrapped.np_random.bit_generator.state

    def _begin(self, start: EpisodeStart) -> np.ndarray:
        if "generator" in start:
            generator = np.random.Generator(np.random.PCG64())
            generator.bit_generator.state = start["generator"]
            self.env.unwrapped.np_random = generator
            observation, self.reset_info = self.env.reset()
        else:
            options = {"options": start["options"]} if start["options"] else {}
            observation, self.reset_info = self.env.reset(seed=start["seed"], **options)
        return observation

    def reset(self, start: EpisodeStart) -> tuple[np.ndarray, dict[str, Any]]:
        """SB3's reset from the driver: ``start`` holds its seed and options."""
        return self._begin(start), self.reset_info

    def step(self, action: np.ndarray) -> tuple[Any, ...]:
        """SB3's step (with the automatic reset) and, after a reset, how the next episode began."""
        observation, reward, terminated, truncated, info = self.env.step(action)
        done = terminated or truncated
        info["TimeLimit.truncated"] = truncated and not terminated
        start = None
        if done:
            info["terminal_observation"] = observation
            start = {"generator": self._generator_state()}
            observation = self._begin(start)
        return observation, reward, done, info, self.reset_info, start

    def replay_and_step(self, start: EpisodeStart, actions: Sequence[np.ndarray], action: np.ndarray) -> tuple:
        """Begin the episode as ``start`` says, apply ``actions``, then :meth:`step` ``action``."""
        self._begin(start)
        for past in actions:
            self.env.step(past)
        return self.step(action)

    def next_episode(self, start: EpisodeStart) -> tuple[np.ndarray, dict[str, Any], EpisodeStart]:
        """Skip the episode ``start`` began (a lost one) and begin the next one from the generator."""
        self._begin(start)
        following = {"generator": self._generator_state()}
        return self._begin(following), self.reset_info, following

    def get_attr(self, name: str) -> Any:
        return self.env.get_wrapper_attr(name)

    def set_attr(self, name: str, value: Any) -> None:
        setattr(self.env, name, value)

    def env_method(self, name: str, args: tuple, kwargs: dict[str, Any]) -> Any:
        return self.env.get_wrapper_attr(name)(*args, **kwargs)

    def is_wrapped(self, wrapper_class: type) -> bool:
        from stable_baselines3.common.env_util import is_wrapped

        return is_wrapped(self.env, wrapper_class)

    def close(self) -> None:
        self.env.close()


class RayVecEnv(VecEnv):
    """``len(env_fns)`` envs, each in a Ray actor of its own (1 CPU each); see the module docstring.

    ``address``: the Ray cluster to join (None: the running Ray, or a local one started here
    with one CPU per env). ``step_timeout_s``: a step that takes longer is a hung worker.
    ``max_retries``: replays of one failed step before its episode is reported lost.
    ``start_timeout_s``: how long a new worker may take to start (import, build its env).
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        *,
        address: str | None = None,
        step_timeout_s: float = 600.0,
        max_retries: int = 2,
        start_timeout_s: float = 600.0,
    ):
        if not env_fns:
            raise ValueError("RayVecEnv needs at least one env")
        if not (step_timeout_s > 0 and start_timeout_s > 0):
            raise ValueError(
                f"step_timeout_s and start_timeout_s must be > 0 s; got {step_timeout_s!r}, {start_timeout_s!r}"
            )
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries must be an integer >= 0; got {max_retries!r}")
        ray = self._ray = _import_ray()
        self._started_ray = not ray.is_initialized()
        if self._started_ray:
            if address is None:
                ray.init(num_cpus=len(env_fns), include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        self._worker_class = ray.remote(num_cpus=1, max_restarts=0)(_EnvWorker)
        self.env_fns = list(env_fns)
        self.step_timeout_s = float(step_timeout_s)
        self.start_timeout_s = float(start_timeout_s)
        self.max_retries = max_retries
        self.actors = [self._worker_class.remote(fn) for fn in self.env_fns]
        observation_space, action_space = ray.get(self.actors[0].spaces.remote())
        super().__init__(len(env_fns), observation_space, action_space)
        self.events: list[dict[str, Any]] = []
        self._starts: list[EpisodeStart | None] = [None] * self.num_envs
        self._episode_actions: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        self._last_observation: list[Any] = [None] * self.num_envs
        self._actions: np.ndarray | None = None
        self.closed = False

    # -- SB3's VecEnv -----------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        starts = [{"seed": self._seeds[i], "options": self._options[i]} for i in range(self.num_envs)]
        outcomes = [self._call_with_retries(i, "reset", starts[i]) for i in range(self.num_envs)]
        observations, self.reset_infos = zip(*outcomes, strict=True)
        for i, start in enumerate(starts):
            self._starts[i], self._episode_actions[i] = start, []
            self._last_observation[i] = observations[i]
        self._reset_seeds()
        self._reset_options()
        return np.stack(observations)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async first"
        results = self._gather_steps(self._actions)
        observations, rewards, dones, infos, reset_infos, starts = zip(*results, strict=True)
        for i in range(self.num_envs):
            if dones[i]:
                self._starts[i], self._episode_actions[i] = starts[i], []
            else:
                self._episode_actions[i].append(np.array(self._actions[i], copy=True))
            self._last_observation[i] = observations[i]
        self.reset_infos = list(reset_infos)
        self._actions = None
        return np.stack(observations), np.stack(rewards), np.stack(dones), list(infos)

    def close(self) -> None:
        if self.closed:
            return
        ray = self._ray
        for actor in self.actors:
            try:
                ray.get(actor.close.remote(), timeout=self.step_timeout_s)
            except ray.exceptions.RayError:  # a worker that is already gone has nothing to close
                pass
            ray.kill(actor, no_restart=True)
        if self._started_ray:
            ray.shutdown()
        self.closed = True

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._ray.get([self.actors[i].get_attr.remote(attr_name) for i in self._get_indices(indices)])

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._ray.get([self.actors[i].set_attr.remote(attr_name, value) for i in self._get_indices(indices)])

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        refs = [
            self.actors[i].env_method.remote(method_name, method_args, method_kwargs)
            for i in self._get_indices(indices)
        ]
        return self._ray.get(refs)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._ray.get([self.actors[i].is_wrapped.remote(wrapper_class) for i in self._get_indices(indices)])

    # -- failures ---------------------------------------------------------------------------
    def _gather_steps(self, actions: np.ndarray) -> list[tuple]:
        """Every env's step; a failed or hung worker is replaced and its step replayed (or its episode lost)."""
        ray = self._ray
        pending = {i: self.actors[i].step.remote(actions[i]) for i in range(self.num_envs)}
        failures = dict.fromkeys(pending, 0)
        replayed = dict.fromkeys(pending, 0)  # actions a pending call replays before its step
        results: list[tuple | None] = [None] * self.num_envs
        while pending:
            # long enough for the slowest pending call (a replay takes about a step per action)
            timeout = self.step_timeout_s * (1 + max(replayed[i] for i in pending))
            ready, _ = ray.wait(list(pending.values()), num_returns=len(pending), timeout=timeout)
            for i, ref in list(pending.items()):
                try:
                    if ref not in ready:
                        raise TimeoutError(f"no answer within {self.step_timeout_s:g} s (hung worker)")
                    results[i] = ray.get(ref)
                    del pending[i]
                except (ray.exceptions.RayError, TimeoutError) as exc:
                    failures[i] += 1
                    self._replace_actor(i, exc, lost=failures[i] > self.max_retries)
                    if failures[i] > self.max_retries:
                        results[i] = self._lose_episode(i)
                        del pending[i]
                    else:
                        start, past = self._starts[i], self._episode_actions[i]
                        pending[i] = self.actors[i].replay_and_step.remote(start, past, actions[i])
                        replayed[i] = len(past)
        return results  # type: ignore[return-value]

    def _call_with_retries(self, i: int, method: str, *args: Any) -> Any:
        ray = self._ray
        for attempt in range(self.max_retries + 1):
            try:
                return ray.get(getattr(self.actors[i], method).remote(*args), timeout=self.step_timeout_s)
            except (ray.exceptions.RayError, TimeoutError) as exc:
                if attempt == self.max_retries:
                    raise RuntimeError(f"env {i}: {method} failed {attempt + 1} times; last: {exc}") from exc
                self._replace_actor(i, exc, lost=False)
        raise AssertionError("unreachable")

    def _replace_actor(self, i: int, exc: BaseException, *, lost: bool) -> None:
        ray = self._ray
        ray.kill(self.actors[i], no_restart=True)
        self.actors[i] = self._worker_class.remote(self.env_fns[i])
        try:  # started (its env built) before its step timeouts apply; a failed start counts as a failure
            ray.get(self.actors[i].spaces.remote(), timeout=self.start_timeout_s)
        except (ray.exceptions.RayError, TimeoutError):
            pass  # the call that follows fails the same way and is counted there
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        self.events.append(
            {
                "env": i,
                "time": time.time(),
                "error": f"{type(exc).__name__}: {message}"[:300],
                "episode_start": _describe(self._starts[i]),
                "steps_into_episode": len(self._episode_actions[i]),
                "outcome": "lost" if lost else "replayed",
            }
        )

    def _lose_episode(self, i: int) -> tuple:
        """A truncated transition for env ``i``'s lost episode, and the next episode begun on its new actor."""
        start = self._starts[i]
        assert start is not None
        observation, reset_info, following = self._call_with_retries(i, "next_episode", start)
        info = {
            "TimeLimit.truncated": True,
            "terminal_observation": self._last_observation[i],
            "lost_episode": True,
        }
        return observation, np.float64(0.0), True, info, reset_info, following


def _describe(start: EpisodeStart | None) -> str:
    if start is None:
        return "none"
    return f"reset(seed={start['seed']})" if "seed" in start else "automatic reset"
