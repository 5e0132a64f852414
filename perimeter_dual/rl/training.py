"""Training PPO (stable-baselines3) on either plant, with checkpoints, resume and fine-tuning.

Defaults are the study's (Li et al., ITSC 2023, Table I) where it gives them: actor and
critic [256, 256] tanh, learning rate 5e-4, entropy coefficient 0.01, gamma 0.9 (the study
lists 0.95, 0.9 and 0.85; 0.95 did worse here), batches of 25 whole episodes. What the study
leaves open: minibatches of 64 transitions and 10 epochs per update, GAE lambda 0.95, clip
range 0.2, VecNormalize on states and rewards.

What we add (measured with version 0.1.0 on the calibrated default scenario, PPO seed 1,
evaluation on macro seeds 1..10; PI: 2,083 h; the current code trains the 1,200-episode
policies to 2,101 h (6D) and 2,090 h (1D), see docs/research-log.md):

- A privileged critic (:mod:`perimeter_dual.rl.policy`): the critic also sees the time, the
  inner backlog and the meter queue, which the study's states leave out; the actor, and so
  the saved policy, sees the state design alone. With a critic that sees only the state,
  1,200 episodes ended at 2,091 h or worse (6D) and 2,206 h (1D) whatever else we changed
  (noise, learning rate, gamma 0.85/0.95, GAE lambda 0.8/0.99, smaller batches, gSDE, two
  stacked states); with it, 2,079 h (6D) and 2,081 h (1D).
- Schedules: the Gaussian's log standard deviation (action units) is not learned but goes
  linearly from 0 to -2 over the budget, and the learning rate from 5e-4 to 2.5e-5. Learned,
  the standard deviation stayed at about 1 (125 veh/h per meter) for the whole budget. With
  a fixed standard deviation the entropy bonus has no effect.
- A budget of 2,400 episodes (:data:`DEFAULT_EPISODES`; the study's 1,200 is
  ``DEFAULT_RECIPE.replace(episodes=1200)``): 2,076 h (6D) and 2,065 h (1D), both below PI on every seed.

:data:`STUDY_RECIPE` (``privileged_critic=False``, ``log_std_final=None``,
``learning_rate_final=None``, 1,200 episodes) is the plain SB3 PPO of the study;
:data:`DEFAULT_RECIPE` is ours; variants are ``recipe.replace(...)``.

Fine-tuning on SUMO (:func:`fine_tune`, :data:`MICRO_FINE_TUNING`): a SUMO episode costs about
40 s of a core here, so a micro budget is tens of episodes and each PPO update sees 4 of them.
The exploration noise is raised to log std -1 (PPO's clipped ratio bounds a step of the mean
to about 0.2 standard deviations per sample: a few veh/h at the macro policy's final -2).
The first update fits the critic alone (its critic-only inputs mean other numbers on SUMO).
The return of 4 episodes is noisy (PI's own TTS on one seed moves by up to 57 h when its
set-point moves by 2 %), so the policy is evaluated on validation seeds (SUMO episodes in
worker processes) before the first update and after every second one, and the best is kept
(``keep_best``: ``best.zip``).

A batch of 25 episodes: ``episodes_per_batch`` envs, each collecting
``rollout_cycles_per_env`` cycles per update (default: half the episode cap, 94 cycles for the
study; a controlled episode ends in about 90-120 cycles), so one update sees about 25
episodes' worth of transitions. The budget counts completed episodes; training stops when it
is reached.

Replication seeds (a choice, not the study's): the study trains on seed 1 only. By default
each training episode draws its replication seed from :data:`DEFAULT_TRAINING_SEEDS`
(1001..2000), disjoint from the evaluation seeds 1..10, so the evaluation on 1..10 measures
generalisation to unseen trips; pass ``training_seeds=(1,)`` for the study's setting.

Output folder ``out_dir``: ``policy.zip`` (the final policy; SB3 archive with the scales and
VecNormalize statistics inside, see :mod:`perimeter_dual.rl.policy_io`),
``checkpoint.zip`` + ``checkpoint.json`` (written atomically after every
``checkpoint_every_updates`` updates: model, optimiser, normaliser, episode count, the
seed generator's state), ``evaluations.json`` (deterministic evaluations on ``eval_seeds``),
``best.zip`` + ``best.json`` (with ``keep_best``: the best evaluated policy and its
evaluation), ``tensorboard/``. Calling :func:`train` again with ``resume=True`` continues from the
checkpoint (its hyperparameters, normaliser and seed generator; this call's budget): the step
and episode counts go on. With envs in worker processes (SUMO) the checkpoint also keeps each
env's running episode (its replication seed and actions so far, replayed on resume), the running
returns and the random generators, so a run stopped at any update and resumed gives the policy of
the run that never stopped (tested); a checkpoint of an earlier version lacks them, and its
resumed run starts new episodes instead. Evaluations and checkpoints fall on the run's update
count, wherever it was resumed. The batched macro plant keeps its seed generator only: episodes
running at its checkpoint are lost.

Vectorisation: ``"batch"`` steps all envs in one :class:`BatchPlantVecEnv` (macro only; the
default there); ``"subprocess"`` runs one ``PerimeterEnv`` per worker process (the default for
micro and meso: libsumo runs one simulation per process); ``"ray"`` runs each in a Ray actor
(:class:`~perimeter_dual.rl.ray_vec_env.RayVecEnv`: a local Ray or the cluster at
``ray_address``; a worker that dies or hangs is replaced and its episode replayed, or reported
lost in ``worker_events.json``); ``"serial"`` runs them in this process. Subprocess and Ray
give the same trajectories, and the same policy, for the same seeds.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import random
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import FloatSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor, VecNormalize

from macro.builders import resolve_calibration
from perimeter_dual.controllers.builders import pi_gains_for
from perimeter_dual.core.parallel import run_in_processes
from perimeter_dual.core.runner import run_batch_episodes
from perimeter_dual.core.scenario import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.versions import versions
from perimeter_dual.rl.controller import PPOController
from perimeter_dual.rl.env import PerimeterEnv, validate_replication_seeds
from perimeter_dual.rl.plants import batch_macro_plant_factory, plant_factory, training_plants
from perimeter_dual.rl.policy import PrivilegedCriticPolicy
from perimeter_dual.rl.policy_io import (
    ObservationNormaliser,
    PolicyMetadata,
    atomic_write_json,
    read_metadata,
    save_policy,
)
from perimeter_dual.rl.randomise import RANDOMISE, Randomisation
from perimeter_dual.rl.spaces import (
    ACTIONS,
    CRITIC_FEATURES,
    PI_RESIDUAL_ACTIONS,
    PI_RESIDUAL_VEH_H,
    ActionLayout,
    ObservationScales,
    actor_dimension,
    state_dimension,
)
from perimeter_dual.rl.vec_env import BatchPlantVecEnv

__all__ = [
    "DEFAULT_EPISODES",
    "DEFAULT_RECIPE",
    "DEFAULT_TRAINING_SEEDS",
    "MICRO_FINE_TUNING",
    "STUDY_RECIPE",
    "VALIDATION_SEEDS",
    "VECTORISATIONS",
    "Recipe",
    "TrainResult",
    "batch_tts_h",
    "fine_tune",
    "micro_tts_h",
    "region_model_fingerprint",
    "train",
]

DEFAULT_TRAINING_SEEDS: range = range(1001, 2001)
#: Default training budget [episodes]: twice the study's 1,200 (see the module docstring).
DEFAULT_EPISODES = 2400
VECTORISATIONS: tuple[str, ...] = ("auto", "batch", "subprocess", "ray", "serial")
POLICY_FILE = "policy.zip"
CHECKPOINT_FILE = "checkpoint.zip"
CHECKPOINT_STATE_FILE = "checkpoint.json"
EVALUATIONS_FILE = "evaluations.json"
EVAL_POLICY_FILE = "eval_policy.zip"
BEST_POLICY_FILE = "best.zip"
BEST_STATE_FILE = "best.json"
WORKER_EVENTS_FILE = "worker_events.json"


@dataclass(frozen=True)
class TrainResult:
    """What one :func:`train` call did.

    ``episodes``: completed training episodes in total (resumed ones included).
    ``timesteps``: environment steps (control cycles) in total. ``updates``: PPO updates in
    total. ``wall_s``: wall time of this call [s] (``wall_s_total``: over all resumed calls).
    ``evaluations``: every evaluation on ``eval_seeds`` (wall time, episodes, TTS per seed [h]).
    ``best_policy_path`` / ``best_evaluation``: with ``keep_best``, the policy of the best
    evaluation and that evaluation (``best.zip`` / ``best.json``; else None).
    ``worker_events``: the Ray workers' failures (replayed or lost; see ``worker_events.json``).
    ``budget_episodes``: the recipe's episode budget; ``complete``: whether the run reached it
    (False after a stop at ``stop_after_episodes``: the policy is a partial one, resumable).
    ``timing``: where this call's wall time went [s]: ``collect_s`` (rollouts: the plants, the
    policy's forward passes, transport), ``update_s`` (PPO updates), ``evaluate_s`` (evaluations
    on ``eval_seeds`` and checkpoints between updates), ``plant_s`` (the plants' own
    time in reset and step of the episodes completed, summed over envs; the batched macro plant: 0).
    """

    policy_path: Path
    out_dir: Path
    episodes: int
    timesteps: int
    updates: int
    wall_s: float
    wall_s_total: float
    resumed: bool
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    best_policy_path: Path | None = None
    best_evaluation: dict[str, Any] | None = None
    worker_events: list[dict[str, Any]] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=dict)
    budget_episodes: int | None = None

    @property
    def complete(self) -> bool:
        return self.budget_episodes is None or self.episodes >= self.budget_episodes


def batch_tts_h(
    controller: PPOController, scenario: Scenario, seeds: Sequence[int], calibration: Any = None
) -> np.ndarray:
    """TTS [h] per replication seed of one deterministic run of ``controller`` on the batched macro plant
    (with ``calibration``'s model: a name or a resolved calibration; None: the default).

    All seeds run in one batch; an episode that ends early is stepped on, empty (its TTS stays
    within 0.5 veh x the remaining cycles of the exact value), until every episode is over.
    """
    plant = batch_macro_plant_factory(scenario, calibration)()
    try:
        return np.array([s.tts_h for s in run_batch_episodes(plant, controller, seeds)])
    finally:
        plant.close()


def _micro_episode_tts_h(job: dict[str, Any]) -> float:
    """One deterministic SUMO episode (micro, or meso: ``job["plant"]``) of a saved policy (a worker's job)."""
    from perimeter_dual.core.runner import run_episode

    scenario = Scenario.from_dict(job["scenario"])
    plant = plant_factory(job.get("plant", "micro"), scenario)()
    try:
        return float(run_episode(plant, PPOController.from_file(job["policy"]), int(job["seed"])).summary.tts_h)
    finally:
        plant.close()


def micro_tts_h(
    policy_path: str | Path, scenario: Scenario, seeds: Sequence[int], *, workers: int = 2, plant: str = "micro"
) -> np.ndarray:
    """TTS [h] per replication seed of one deterministic SUMO episode of the saved policy (on
    ``plant``: "micro" or "meso"), each episode in a worker process of its own (at most
    ``workers`` at once)."""
    jobs = [{"policy": str(policy_path), "scenario": scenario.to_dict(), "seed": int(s), "plant": plant} for s in seeds]
    outcomes = run_in_processes(_micro_episode_tts_h, jobs, workers=workers)
    failed = [(job["seed"], payload) for job, (status, payload) in zip(jobs, outcomes) if status != "ok"]
    if failed:
        raise RuntimeError(f"evaluation episodes of {policy_path} failed (seed, message): {failed}")
    return np.array([payload for _, payload in outcomes], dtype=float)


def _policy_metadata(
    model: PPO,
    venv: VecNormalize,
    *,
    state: str,
    scales: ObservationScales,
    scenario: Scenario,
    training: dict[str, Any],
    layout: ActionLayout | None = None,
) -> PolicyMetadata:
    ret = venv.ret_rms
    critic = CRITIC_FEATURES if training.get("privileged_critic") else ()
    return PolicyMetadata(
        state=state,
        scales=scales,
        min_rate_veh_h=scenario.min_rate_veh_h,
        max_rate_veh_h=scenario.max_rate_veh_h,
        normaliser=ObservationNormaliser.from_vec_normalize(venv),
        return_normaliser=(float(ret.mean), float(ret.var), float(ret.count)),
        training=training,
        critic_features=critic,
        action=layout,
    )


class _TrainingCallback(BaseCallback):
    """Counts episodes, stops at the budget, checkpoints, evaluates and drives the progress bar."""

    def __init__(
        self,
        *,
        out_dir: Path,
        budget_episodes: int,
        episodes_done: int,
        wall_s_before: float,
        checkpoint_every_updates: int,
        eval_every_updates: int,
        eval_seeds: tuple[int, ...],
        scenario: Scenario,
        state: str,
        scales: ObservationScales,
        training: dict[str, Any],
        evaluations: list[dict[str, Any]],
        progress_bar: bool,
        calibration: Any = None,
        schedules: _Schedules | None = None,
        critic_warmup_updates: int = 0,
        plant: str = "macro",
        keep_best: bool = False,
        eval_workers: int = 2,
        layout: ActionLayout | None = None,
        earlier_worker_events: list[dict[str, Any]] | None = None,
        stop_after_episodes: int | None = None,
    ):
        super().__init__(verbose=0)
        self.stop_after_episodes = stop_after_episodes
        #: set when this call stops at stop_after_episodes: the timesteps of its last update
        self.stopped_at_timesteps: int | None = None
        self.earlier_worker_events = list(earlier_worker_events or [])
        self.layout = layout
        self.plant = plant
        self.keep_best = keep_best
        self.eval_workers = eval_workers
        self.schedules = schedules
        self.critic_warmup_updates = critic_warmup_updates
        self.out_dir = out_dir
        self.budget_episodes = budget_episodes
        self.episodes_done = episodes_done
        self.wall_s_before = wall_s_before
        self.checkpoint_every_updates = checkpoint_every_updates
        self.eval_every_updates = eval_every_updates
        self.eval_seeds = eval_seeds
        self.scenario = scenario
        self.state = state
        self.scales = scales
        self.training = training
        self.evaluations = evaluations
        self.progress_bar = progress_bar
        self.calibration = calibration
        self.updates_this_call = 0
        self._rollouts = 0
        self.start = time.perf_counter()
        self.timing = {"collect_s": 0.0, "update_s": 0.0, "evaluate_s": 0.0, "plant_s": 0.0}
        self._phase: tuple[str, float] | None = None  # (a key of timing, since when)
        self._bar: Any = None

    @property
    def wall_s_total(self) -> float:
        return self.wall_s_before + time.perf_counter() - self.start

    def _normalizer(self) -> VecNormalize:
        venv = self.model.get_vec_normalize_env()
        assert venv is not None
        return venv

    def _on_training_start(self) -> None:
        if self.progress_bar:
            from tqdm import TqdmExperimentalWarning
            from tqdm.rich import tqdm

            with warnings.catch_warnings():
                # tqdm calls its rich bar experimental on every construction; it is the one SB3 uses.
                warnings.simplefilter("ignore", TqdmExperimentalWarning)
                self._bar = tqdm(total=self.budget_episodes, initial=self.episodes_done, unit="episode")
        if self.keep_best and self.eval_seeds and not self.evaluations:
            # The policy before any update (for fine-tuning, the source policy) is a candidate too.
            self.evaluate()

    def _on_rollout_start(self) -> None:
        self._enter_phase("evaluate_s")
        if self.schedules is not None:
            self.schedules.apply(self.model, min(self.episodes_done / self.budget_episodes, 1.0))
        # Every rollout after this call's first follows an update: evaluate and checkpoint it.
        self._rollouts += 1
        if self._rollouts > 1:
            stop = self.stop_after_episodes
            stopping = stop is not None and self.episodes_done >= stop
            self._after_update(checkpoint=stopping)
            if stopping:
                # A stop between updates, checkpointed here: the next step ends this call, and
                # neither it nor what it finishes counts (the resumed run takes that step again).
                self.stopped_at_timesteps = int(self.model.num_timesteps)
        self._enter_phase("collect_s")

    def _after_update(self, checkpoint: bool = False) -> None:
        """Evaluate and checkpoint on the run's update count (not this call's), so that a run
        resumed anywhere evaluates where the uninterrupted run does."""
        self.updates_this_call += 1
        updates = _updates_done(self.model)
        if self.eval_seeds and updates % self.eval_every_updates == 0:
            self.evaluate()
        if checkpoint or updates % self.checkpoint_every_updates == 0:
            self.checkpoint(updates)

    def _on_rollout_end(self) -> None:
        self._enter_phase("update_s")
        # The update about to run: during the critic's warm-up the actor's weights are frozen.
        updates = _updates_done(self.model)
        set_actor_trainable(self.model.policy, updates >= self.critic_warmup_updates)

    def _snapshot(self, path: Path, training: dict[str, Any] | None = None) -> Path:
        """Save the current policy (with this run's normaliser) as a policy file at ``path``;
        ``training`` is recorded in it (default: the run's settings and its counts so far)."""
        if training is None:
            training = {**self.training, "episodes": self.episodes_done, "timesteps": int(self.model.num_timesteps)}
        metadata = _policy_metadata(
            self.model,
            self._normalizer(),
            state=self.state,
            scales=self.scales,
            scenario=self.scenario,
            training=training,
            layout=self.layout,
        )
        return save_policy(path, self.model, metadata)

    def evaluate(self) -> dict[str, Any]:
        """Deterministic TTS on ``eval_seeds`` of the current policy: on the batched macro plant, or
        SUMO episodes in worker processes (micro). With ``keep_best`` the best so far is kept."""
        if self.plant == "macro":
            controller = PPOController(
                self.model.policy,
                state=self.state,
                scales=self.scales,
                normaliser=ObservationNormaliser.from_vec_normalize(self._normalizer()),
                min_rate_veh_h=self.scenario.min_rate_veh_h,
                max_rate_veh_h=self.scenario.max_rate_veh_h,
                action=self.layout,
            )
            tts = batch_tts_h(controller, self.scenario, self.eval_seeds, self.calibration)
            snapshot = None
        else:
            snapshot = self._snapshot(self.out_dir / EVAL_POLICY_FILE)
            tts = micro_tts_h(snapshot, self.scenario, self.eval_seeds, workers=self.eval_workers, plant=self.plant)
        record = {
            "wall_s_total": self.wall_s_total,
            "episodes": self.episodes_done,
            "timesteps": int(self.model.num_timesteps),
            "seeds": list(self.eval_seeds),
            "tts_h": tts.tolist(),
            "mean_tts_h": float(tts.mean()),
        }
        self.evaluations.append(record)
        self.logger.record("eval/mean_tts_h", record["mean_tts_h"])
        atomic_write_json(self.out_dir / EVALUATIONS_FILE, self.evaluations)
        if self.keep_best:
            best_file = self.out_dir / BEST_STATE_FILE
            best = json.loads(best_file.read_text()) if best_file.is_file() else None
            if best is None or record["mean_tts_h"] < best["mean_tts_h"]:
                if snapshot is None:
                    self._snapshot(self.out_dir / BEST_POLICY_FILE)
                else:
                    snapshot.replace(self.out_dir / BEST_POLICY_FILE)
                atomic_write_json(best_file, record)
        return record

    def checkpoint(self, updates: int) -> None:
        """Write ``checkpoint.zip`` atomically, with the run's state inside (``checkpoint.json`` is a copy to read).

        Envs in worker processes (SUMO): the state also holds each env's running episode
        (:meth:`PerimeterEnv.in_flight`), the return normaliser's running returns and the random
        generators of torch, numpy and Python, so that a resumed run goes on as if it had not stopped."""
        env = self.model.get_env()
        rng_state, in_flight = None, None
        if env is not None and isinstance(env.unwrapped, BatchPlantVecEnv):
            rng_state = env.unwrapped.rng_state()
        elif env is not None:
            records = env.env_method("in_flight")
            in_flight = records if all(r is not None for r in records) else None
        state = {
            "episodes": self.episodes_done,
            "timesteps": int(self.model.num_timesteps),
            "updates": updates,
            "wall_s_total": self.wall_s_total,
            "seed_generator_state": rng_state,
        }
        if in_flight is not None:
            state["envs_in_flight"] = in_flight
            state["running_returns"] = [float(x) for x in self._normalizer().returns]
            state["random_generators"] = random_generator_states()
        self._snapshot(self.out_dir / CHECKPOINT_FILE, {**self.training, "checkpoint": state})
        atomic_write_json(self.out_dir / CHECKPOINT_STATE_FILE, {**state, "training": self.training})
        self.write_worker_events()

    def write_worker_events(self) -> list[dict[str, Any]]:
        """The Ray workers' failures so far, this call's after those of the calls it resumed
        (``worker_events.json``; nothing is written when there were none)."""
        model = getattr(self, "model", None)  # None when learn() had nothing to do
        env = model.get_env() if model is not None else None
        events = list(getattr(env.unwrapped, "events", [])) if env is not None else []
        everything = self.earlier_worker_events + events
        if everything:
            atomic_write_json(self.out_dir / WORKER_EVENTS_FILE, everything)
        return everything

    def _on_step(self) -> bool:
        if self.stopped_at_timesteps is not None:
            return False  # the step after a stop (see _on_rollout_start) is not the run's
        dones, infos = self.locals["dones"], self.locals["infos"]
        # a lost episode (its Ray worker failed past its retries) is not one of the budget's
        finished = sum(1 for done, info in zip(dones, infos) if done and not info.get("lost_episode"))
        if finished:
            self.episodes_done += finished
            for info in infos:
                if "tts_h" in info:
                    self.logger.record_mean("rollout/tts_h", info["tts_h"])
                self.timing["plant_s"] += float(info.get("plant_s", 0.0))
            if self._bar is not None:
                self._bar.update(finished)
        return self.episodes_done < self.budget_episodes and self.stopped_at_timesteps is None

    def _on_training_end(self) -> None:
        self._enter_phase(None)
        if self._bar is not None:
            self._bar.close()

    def _enter_phase(self, phase: str | None) -> None:
        """Charge the time since the last phase change to that phase (``timing``), then start ``phase``."""
        now = time.perf_counter()
        if self._phase is not None:
            self.timing[self._phase[0]] += now - self._phase[1]
        self._phase = None if phase is None else (phase, now)


def _behind(policy_path: Path, timesteps: int) -> bool:
    """Whether the policy file at ``policy_path`` was saved at another step count than ``timesteps``."""
    return read_metadata(policy_path).training.get("timesteps") != timesteps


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


def _updates_done(model: PPO) -> int:
    """PPO updates made so far (SB3 counts gradient epochs)."""
    return model._n_updates // max(model.n_epochs, 1)


def actor_parameters(policy: Any) -> list[torch.nn.Parameter]:
    """The actor's weights (the network giving the mean of the Gaussian), without the log
    standard deviation and without the critic's."""
    return [p for module in (policy.mlp_extractor.policy_net, policy.action_net) for p in module.parameters()]


def set_actor_trainable(policy: Any, trainable: bool) -> None:
    """Turn the gradient of the actor's weights (:func:`actor_parameters`) on or off; the critic's stay on.

    The log standard deviation is left to :class:`_Schedules` (or learned, as SB3 has it).
    """
    for parameter in actor_parameters(policy):
        parameter.requires_grad_(trainable)


@dataclass(frozen=True)
class _Schedules:
    """Linear schedules over the fraction of the episode budget done (0 at the start, 1 at the end).

    ``learning_rate``: (start, end) [per step] or None (SB3's constant rate). ``log_std``:
    (start, end) of the Gaussian's log standard deviation, which is then not learned (its
    gradient is off, so the entropy bonus has no effect), or None (learned).
    """

    learning_rate: tuple[float, float] | None
    log_std: tuple[float, float] | None

    def apply(self, model: PPO, fraction_done: float) -> None:
        if self.learning_rate is not None:
            start, end = self.learning_rate
            rate = start + (end - start) * fraction_done
            model.learning_rate = rate
            model.lr_schedule = FloatSchedule(rate)
        if self.log_std is not None:
            start, end = self.log_std
            model.policy.log_std.requires_grad_(False)
            model.policy.log_std.data.fill_(start + (end - start) * fraction_done)


def _make_venv(
    *,
    plant: str,
    scenario: Scenario,
    state: str,
    n_envs: int,
    vectorisation: str,
    training_seeds: tuple[int, ...] | None,
    seed: int,
    scales: ObservationScales,
    calibration: Any = None,
    critic_state: bool = False,
    randomisation: Randomisation | None = None,
    layout: ActionLayout | None = None,
    ray_address: str | None = None,
) -> VecEnv:
    action = layout if layout is not None else "homogeneous"
    if vectorisation == "batch":
        if plant != "macro":
            raise ValueError(f"vectorisation 'batch' needs a batch plant: only 'macro' has one; got plant {plant!r}")
        batch = BatchPlantVecEnv(
            batch_macro_plant_factory(scenario, calibration),
            n_envs,
            state=state,
            replication_seeds=training_seeds,
            seed=seed,
            scales=scales,
            critic_state=critic_state,
            draw_variants=None if randomisation is None or randomisation.kind == "none" else randomisation.draw,
            action=action,
        )
        return VecMonitor(batch)
    env_fns = [
        _EnvFactory(
            factory_plant=plant,
            scenario=scenario,
            state=state,
            training_seeds=training_seeds,
            scales=scales,
            calibration=calibration,
            critic_state=critic_state,
            action=action,
        )
        for _ in range(n_envs)
    ]
    if vectorisation == "subprocess":
        return SubprocVecEnv(env_fns, start_method="spawn")
    if vectorisation == "ray":
        from perimeter_dual.rl.ray_vec_env import RayVecEnv

        return RayVecEnv(env_fns, address=ray_address)
    return DummyVecEnv(env_fns)


@dataclass(frozen=True)
class _EnvFactory:
    """Picklable env constructor for worker processes."""

    factory_plant: str
    scenario: Scenario
    state: str
    training_seeds: tuple[int, ...] | None
    scales: ObservationScales
    calibration: Any = None
    critic_state: bool = False
    action: str | ActionLayout = "homogeneous"

    def __call__(self) -> Monitor:
        env = PerimeterEnv(
            plant_factory(self.factory_plant, self.scenario, self.calibration),
            state=self.state,
            replication_seeds=self.training_seeds,
            scales=self.scales,
            critic_state=self.critic_state,
            action=self.action,
        )
        return Monitor(env, info_keywords=("tts_h",))


def region_model_fingerprint(region_model: Any) -> str:
    """A short hash of a macro region model's parameters."""
    text = json.dumps(region_model.to_dict(), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _check_int(name: str, value: int, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}")


@dataclass(frozen=True)
class Recipe:
    """What a training run learns with: PPO's hyperparameters, the schedules and the selection.

    ``episodes``: budget of completed training episodes (in total, when resuming).
    ``episodes_per_batch``: whole episodes per PPO update (the study's batch of 25).
    ``gamma``, ``learning_rate``, ``ent_coef``, ``net_arch`` (actor and critic, tanh),
    ``n_epochs``, ``minibatch_size`` [transitions], ``log_std_init`` (initial log standard
    deviation of the Gaussian in action units): PPO's hyperparameters.
    ``log_std_final``: the log standard deviation goes linearly from ``log_std_init`` to this
    value over the episode budget and is not learned (None: learned, with the entropy bonus).
    ``learning_rate_final``: the learning rate goes linearly from ``learning_rate`` to this
    value over the budget (None: constant). ``fine_tune_log_std``: with an initial policy and
    a schedule, the log standard deviation stays at this value (None: the source policy's).
    ``privileged_critic``: the critic also sees the critic-only features of
    :data:`~perimeter_dual.rl.spaces.CRITIC_FEATURES` (the actor never does; see
    :mod:`perimeter_dual.rl.policy`); with an initial policy the source's setting is kept.
    ``critic_warmup_updates``: the first updates of a run train the critic only (the actor's
    weights are frozen), so a fine-tuned policy's first steps follow advantages from a critic
    fitted to the new plant. ``eval_every_updates``: how often the policy is evaluated on the
    run's evaluation seeds. ``keep_best``: also evaluate the policy before the first update and
    keep the one with the lowest mean TTS there as ``best.zip`` (model selection on validation
    seeds, e.g. so that a noisy fine-tuning on micro cannot end worse than where it started).

    Variants are made with :meth:`replace` (validated): :data:`STUDY_RECIPE`,
    :data:`DEFAULT_RECIPE` (ours), :data:`MICRO_FINE_TUNING`.
    """

    episodes: int = DEFAULT_EPISODES
    episodes_per_batch: int = 25
    gamma: float = 0.9
    learning_rate: float = 5e-4
    ent_coef: float = 0.01
    net_arch: tuple[int, ...] = (256, 256)
    n_epochs: int = 10
    minibatch_size: int = 64
    log_std_init: float = 0.0
    log_std_final: float | None = -2.0
    learning_rate_final: float | None = 2.5e-5
    privileged_critic: bool = True
    critic_warmup_updates: int = 0
    fine_tune_log_std: float | None = None
    eval_every_updates: int = 2
    keep_best: bool = False

    def __post_init__(self) -> None:
        for name in ("episodes", "episodes_per_batch", "n_epochs", "minibatch_size", "eval_every_updates"):
            _check_int(f"Recipe.{name}", getattr(self, name))
        _check_int("Recipe.critic_warmup_updates", self.critic_warmup_updates, minimum=0)
        if not (0 < self.gamma <= 1 and self.learning_rate > 0 and self.ent_coef >= 0):
            raise ValueError(
                "Recipe needs 0 < gamma <= 1, learning_rate > 0, ent_coef >= 0; "
                f"got {self.gamma}, {self.learning_rate}, {self.ent_coef}"
            )
        for name in ("log_std_init", "log_std_final", "fine_tune_log_std"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"Recipe.{name} must be a finite number; got {value!r}")
        final = self.learning_rate_final
        if final is not None and not (isinstance(final, (int, float)) and 0 < final <= self.learning_rate):
            raise ValueError(
                f"Recipe.learning_rate_final must be None or in (0, learning_rate={self.learning_rate}]; got {final!r}"
            )
        arch = self.net_arch
        if not arch or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in arch):
            raise ValueError(f"Recipe.net_arch must be a non-empty tuple of layer widths >= 1; got {arch!r}")
        object.__setattr__(self, "net_arch", tuple(arch))

    def replace(self, **changes: Any) -> Recipe:
        """A variant of this recipe; unknown fields are refused, values validated."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"unknown Recipe field(s) {unknown}; allowed: {sorted(known)}")
        return replace(self, **changes)

    @property
    def schedules(self) -> _Schedules:
        return _Schedules(
            learning_rate=None if self.learning_rate_final is None else (self.learning_rate, self.learning_rate_final),
            log_std=None if self.log_std_final is None else (self.log_std_init, self.log_std_final),
        )


#: Ours (see the module docstring): a privileged critic, annealed noise and learning rate, 2,400 episodes.
DEFAULT_RECIPE = Recipe()
#: The study's: plain SB3 PPO (learned noise, constant learning rate, a critic that sees the state), 1,200 episodes.
STUDY_RECIPE = Recipe(episodes=1200, log_std_final=None, learning_rate_final=None, privileged_critic=False)
#: Micro training for a small budget of SUMO episodes (:func:`fine_tune`, and the transfer
#: benchmark's fine-tuned and from-scratch runs): 24 episodes in batches of 4, a constant
#: learning rate of 2e-4, a fixed exploration noise of log std -1 (about 46 veh/h per meter;
#: the macro policy ends its training at -2, whose PPO trust region moves the rates by a few
#: veh/h per update), the first update for the critic alone (it was fitted to the macro
#: plant's values), an evaluation on the validation seeds before the first update and after
#: every second one, the best of them kept.
MICRO_FINE_TUNING = DEFAULT_RECIPE.replace(
    episodes=24,
    episodes_per_batch=4,
    learning_rate=2e-4,
    learning_rate_final=None,
    fine_tune_log_std=-1.0,
    critic_warmup_updates=1,
    eval_every_updates=2,
    keep_best=True,
)
#: The curriculum's middle rung (:func:`fine_tune` on ``plant="meso"``): the micro fine-tuning's
#: settings for ten times the episodes in batches of 8 (a meso episode costs about a tenth of a
#: micro one), the best on the validation seeds kept.
MESO_FINE_TUNING = MICRO_FINE_TUNING.replace(episodes=240, episodes_per_batch=8)
#: Validation seeds of :func:`fine_tune` (the evaluation seeds 1..3 of the benchmarks stay out).
VALIDATION_SEEDS: tuple[int, ...] = (4, 5, 6)


@dataclass(frozen=True)
class _Run:
    """Where and how one training run runs (everything but the recipe); :meth:`resolved` checks
    it and fills in what it leaves to the plant (vectorisation, envs, rollout length)."""

    out: Path
    plant: str
    state: str
    scenario: Scenario
    n_envs: int | None
    rollout_cycles_per_env: int | None
    vectorisation: str
    training_seeds: tuple[int, ...] | None
    eval_seeds: tuple[int, ...]
    seed: int
    init_policy: Path | None
    resume: bool
    checkpoint_every_updates: int
    tensorboard: bool
    progress_bar: bool
    calibration: str | Path | None
    randomise: str = "none"
    action: str = "homogeneous"
    ray_address: str | None = None
    stop_after_episodes: int | None = None
    residual_veh_h: float | None = None

    def resolved(self, recipe: Recipe) -> _Run:
        if self.plant not in training_plants():
            raise ValueError(f"plant must be one of {training_plants()}; got {self.plant!r}")
        state_dimension(self.state)
        if self.action not in ACTIONS:
            raise ValueError(f"action must be one of {', '.join(ACTIONS)}; got {self.action!r}")
        _check_int("checkpoint_every_updates", self.checkpoint_every_updates)
        self._check_residual()
        if self.stop_after_episodes is not None:
            _check_int("stop_after_episodes", self.stop_after_episodes)
        if self.vectorisation not in VECTORISATIONS:
            raise ValueError(f"vectorisation must be one of {VECTORISATIONS}; got {self.vectorisation!r}")
        if recipe.keep_best and not self.eval_seeds:
            raise ValueError("keep_best selects by the evaluations on eval_seeds: name eval_seeds")
        vectorisation = self.vectorisation
        if self.ray_address is not None and vectorisation != "ray":
            raise ValueError(f"ray_address needs vectorisation 'ray'; got vectorisation {vectorisation!r}")
        if vectorisation == "auto":
            vectorisation = "batch" if self.plant == "macro" else "subprocess"
        if self.randomise not in RANDOMISE:
            raise ValueError(f"randomise must be one of {', '.join(RANDOMISE)}; got {self.randomise!r}")
        if self.randomise != "none" and vectorisation != "batch":
            raise ValueError(
                f"randomise {self.randomise!r} draws per episode on the batched macro plant: use plant 'macro' "
                f"with vectorisation 'batch' (got plant {self.plant!r}, vectorisation {vectorisation!r})"
            )
        n_envs = self.n_envs
        if n_envs is None:
            n_envs = recipe.episodes_per_batch if vectorisation == "batch" else 2
        _check_int("n_envs", n_envs)
        rollout = self.rollout_cycles_per_env
        if rollout is None:
            rollout = math.ceil(recipe.episodes_per_batch * math.ceil(self.scenario.n_control_cycles / 2) / n_envs)
        _check_int("rollout_cycles_per_env", rollout)
        return replace(self, vectorisation=vectorisation, n_envs=n_envs, rollout_cycles_per_env=rollout)

    def _check_residual(self) -> None:
        """``residual_veh_h`` belongs to a pi-residual action and is a finite number > 0."""
        reach = self.residual_veh_h
        if reach is None:
            return
        if self.action not in PI_RESIDUAL_ACTIONS:
            raise ValueError(
                f"residual_veh_h is the reach of a pi-residual action ({', '.join(PI_RESIDUAL_ACTIONS)}); "
                f"action is {self.action!r}"
            )
        if isinstance(reach, bool) or not isinstance(reach, int | float) or not (math.isfinite(reach) and reach > 0):
            raise ValueError(f"residual_veh_h must be a finite number > 0 [veh/h per gate]; got {reach!r}")


def train(
    *,
    out_dir: str | Path,
    plant: str = "macro",
    state: str = "6d",
    scenario: Scenario = DEFAULT_SCENARIO,
    recipe: Recipe = DEFAULT_RECIPE,
    calibration: str | Path | None = None,
    init_policy: str | Path | None = None,
    seed: int = 1,
    training_seeds: Sequence[int] | None = DEFAULT_TRAINING_SEEDS,
    eval_seeds: Sequence[int] = (),
    n_envs: int | None = None,
    rollout_cycles_per_env: int | None = None,
    vectorisation: str = "auto",
    resume: bool = True,
    checkpoint_every_updates: int = 1,
    tensorboard: bool = True,
    progress_bar: bool = True,
    torch_threads: int | None = 1,
    randomise: str = "none",
    action: str = "homogeneous",
    ray_address: str | None = None,
    stop_after_episodes: int | None = None,
    residual_veh_h: float | None = None,
) -> TrainResult:
    """Train a PPO policy with ``recipe`` on ``plant`` and save it as ``out_dir/policy.zip`` (see the module
    docstring and :class:`Recipe`).

    ``calibration``: the macro plant's calibration: a file, "shipped" or "placeholder"; None: the default (the
    shipped calibration where it fits the network), as the CLI; the SUMO plants ignore it. ``init_policy``: a
    saved policy to start from (fine-tuning; same state design); its scales and normaliser statistics seed this
    run's. ``seed``: seed of PPO and of the replication-seed draws; ``training_seeds``: the pool of replication
    seeds (None: any seed). ``eval_seeds``: deterministic evaluation during training every
    ``recipe.eval_every_updates`` updates, on the training plant (the batched macro plant, or SUMO episodes in
    ``n_envs`` worker processes); use seeds that the final evaluation does not. ``n_envs``: parallel envs
    (default: ``episodes_per_batch`` with the batch VecEnv, 2 otherwise); the rollout per env is then sized so
    one update sees about ``episodes_per_batch`` episodes (``rollout_cycles_per_env`` overrides it [cycles]).
    ``vectorisation``: "auto" (batch on macro, subprocess on SUMO), "batch", "subprocess", "ray" (each env a
    Ray actor on the cluster at ``ray_address``; None: a local Ray) or "serial". ``resume``: continue from
    ``out_dir/checkpoint.zip`` when it exists; ``checkpoint_every_updates``: how often it is written.
    ``torch_threads``: torch's thread count for the run (None leaves it as it is). ``randomise`` (macro,
    batched): what each training episode draws (:class:`~perimeter_dual.rl.randomise.Randomisation`):
    "calibration" a member of the calibration's ensemble, "demand" a demand factor and peakedness, "both"; the
    evaluations during training stay on the point model and the scenario's demand. ``action``: one of
    :data:`~perimeter_dual.rl.spaces.ACTIONS` (see :class:`~perimeter_dual.rl.spaces.ActionLayout`; the
    study's is "homogeneous"), whose pi-residual kinds move PI's rate by up to ``residual_veh_h`` [veh/h per
    gate] (None: ``PI_RESIDUAL_VEH_H``); a resumed or fine-tuned run keeps its source's design and reach.
    ``stop_after_episodes``: run in pieces: stop at the first update after this many episodes in total,
    checkpoint and save the partial policy (the schedules stay those of ``recipe.episodes``; the result's
    ``complete`` is False); the next call with a larger value, or without it, goes on from there.

    The steps (:class:`_Trainer`): set up the envs and the run's record, build the model (new, from
    ``init_policy``, or resumed from the checkpoint), learn to the budget, save.
    """
    _set_torch_threads(torch_threads)
    run = _Run(
        out=Path(out_dir),
        plant=plant,
        state=state,
        scenario=scenario,
        n_envs=n_envs,
        rollout_cycles_per_env=rollout_cycles_per_env,
        vectorisation=vectorisation,
        training_seeds=validate_replication_seeds(training_seeds),
        eval_seeds=validate_replication_seeds(eval_seeds) if eval_seeds else (),
        seed=seed,
        init_policy=None if init_policy is None else Path(str(init_policy)),
        resume=resume,
        checkpoint_every_updates=checkpoint_every_updates,
        tensorboard=tensorboard,
        progress_bar=progress_bar,
        calibration=calibration,
        randomise=randomise,
        action=action,
        ray_address=ray_address,
        stop_after_episodes=stop_after_episodes,
        residual_veh_h=residual_veh_h,
    ).resolved(recipe)
    return _Trainer(run, recipe).train()


def _set_torch_threads(threads: int | None) -> None:
    """torch's thread count for a training run (None leaves it as it is)."""
    if threads is not None:
        _check_int("torch_threads", threads)
        torch.set_num_threads(threads)


#: Settings a checkpoint must share with the call that resumes it.
_RESUME_KEYS = (
    "plant",
    "state",
    "scenario_fingerprint",
    "n_envs",
    "rollout_cycles_per_env",
    "region_model_fingerprint",
    "privileged_critic",
    "randomise",
    "action",
    "residual_veh_h",
)


class _Trainer:
    """One training run in named steps, as SB3 splits an algorithm: :meth:`setup` (the region
    model, the initial policy, the effective recipe, the run's record, the envs),
    :meth:`build_model` (new, fine-tuned or resumed), :meth:`learn`, :meth:`save`; :meth:`train` runs them."""

    def __init__(self, run: _Run, recipe: Recipe):
        self.run = run
        self.recipe = recipe

    def train(self) -> TrainResult:
        self.setup()
        self.build_model()
        self.learn()
        return self.save()

    # -- setup ----------------------------------------------------------------------------
    def setup(self) -> None:
        run = self.run
        self.calibration = resolve_calibration(run.calibration, run.scenario) if run.plant == "macro" else None
        self.randomisation = Randomisation(
            run.randomise,
            self.calibration.ensemble_models() if run.randomise in ("calibration", "both") else (),
        )
        run.out.mkdir(parents=True, exist_ok=True)
        self.checkpoint_path = run.out / CHECKPOINT_FILE
        self.resumed = run.resume and self.checkpoint_path.is_file()
        if not self.resumed:
            for stale in (BEST_POLICY_FILE, BEST_STATE_FILE, EVAL_POLICY_FILE, WORKER_EVENTS_FILE):
                (run.out / stale).unlink(missing_ok=True)
        self.init_metadata = read_metadata(run.init_policy) if run.init_policy is not None else None
        if self.init_metadata is not None and self.init_metadata.state != run.state:
            raise ValueError(
                f"init_policy {run.init_policy} has state {self.init_metadata.state!r}; this run uses {run.state!r}"
            )
        self.source = PPO.load(run.init_policy, device="cpu") if run.init_policy is not None else None
        self.recipe = self._effective_recipe()
        # The states keep the meaning they had for the policy: a fine-tuned policy keeps its
        # source's scales, a resumed one its checkpoint's.
        if self.resumed:
            self.scales = read_metadata(self.checkpoint_path).scales
        elif self.init_metadata is not None:
            self.scales = self.init_metadata.scales
        else:
            self.scales = ObservationScales.for_scenario(run.scenario)
        self.layout = self._action_layout()
        self.training = self._training_record()
        self.venv = VecNormalize(
            _make_venv(
                plant=run.plant,
                scenario=run.scenario,
                state=run.state,
                n_envs=run.n_envs,
                vectorisation=run.vectorisation,
                training_seeds=run.training_seeds,
                seed=run.seed,
                scales=self.scales,
                calibration=self.calibration,
                critic_state=self.recipe.privileged_critic,
                randomisation=self.randomisation,
                layout=self.layout,
                ray_address=run.ray_address,
            ),
            norm_obs=True,
            norm_reward=True,
            gamma=self.recipe.gamma,
        )
        self.tb_dir = run.out / "tensorboard" if run.tensorboard else None

    def _action_layout(self) -> ActionLayout | None:
        """What the actions set (None: one rate for every meter): a resumed run's checkpoint's, a
        fine-tuned policy's source's (which must be the run's kind), else the run's on its scenario."""
        run = self.run
        if self.resumed:
            saved = read_metadata(self.checkpoint_path).action
            kind = "homogeneous" if saved is None else saved.kind
            if kind != run.action:
                raise ValueError(
                    f"cannot resume {self.checkpoint_path}: it was trained with action={kind!r}, this call asks for "
                    f"{run.action!r} (use another out_dir or resume=False)"
                )
            return self._same_reach(saved, f"cannot resume {self.checkpoint_path}")
        if self.init_metadata is not None:
            source = self.init_metadata.action
            kind = "homogeneous" if source is None else source.kind
            if kind != run.action:
                raise ValueError(f"init_policy {run.init_policy} has action {kind!r}; this run uses {run.action!r}")
            return self._same_reach(source, f"init_policy {run.init_policy}")
        if run.action == "homogeneous":
            return None
        if run.action not in PI_RESIDUAL_ACTIONS:
            return ActionLayout.for_scenario(run.action, run.scenario)
        # pi-residual: the PI law of the calibration (on SUMO plants, the default one), as `pi` builds it
        gains = pi_gains_for(run.scenario, self.calibration or run.calibration)
        reach = PI_RESIDUAL_VEH_H if run.residual_veh_h is None else float(run.residual_veh_h)
        return ActionLayout.for_scenario(run.action, run.scenario, gains, reach)

    def _same_reach(self, layout: ActionLayout | None, what: str) -> ActionLayout | None:
        """``layout`` (a checkpoint's or a source policy's), unless the run asks for another reach."""
        asked = self.run.residual_veh_h
        if asked is not None and layout is not None and float(asked) != layout.residual_veh_h:
            raise ValueError(
                f"{what}: it was trained with residual_veh_h={layout.residual_veh_h!r}, this call asks for {asked!r}"
            )
        return layout

    def _effective_recipe(self) -> Recipe:
        """The recipe as this run applies it: an initial policy keeps its critic's design and,
        with a noise schedule, explores at a fixed noise (the recipe's, or the source's final)."""
        recipe = self.recipe
        if self.init_metadata is not None:
            recipe = recipe.replace(privileged_critic=bool(self.init_metadata.critic_features))
        if self.source is not None and recipe.log_std_final is not None:
            noise = recipe.fine_tune_log_std
            if noise is None:
                noise = float(self.source.policy.log_std.detach().mean())
            recipe = recipe.replace(fine_tune_log_std=noise, log_std_init=float(noise), log_std_final=float(noise))
        return recipe

    def _training_record(self) -> dict[str, Any]:
        """What the policy file records of its training (and a resume must agree with)."""
        run, r = self.run, self.recipe
        pool = run.training_seeds
        return {
            "plant": run.plant,
            "state": run.state,
            "scenario": run.scenario.to_dict(),
            "scenario_fingerprint": run.scenario.fingerprint(),
            "episodes_budget": r.episodes,
            "episodes_per_batch": r.episodes_per_batch,
            "n_envs": run.n_envs,
            "rollout_cycles_per_env": run.rollout_cycles_per_env,
            "gamma": r.gamma,
            "learning_rate": r.learning_rate,
            "ent_coef": r.ent_coef,
            "net_arch": list(r.net_arch),
            "n_epochs": r.n_epochs,
            "minibatch_size": r.minibatch_size,
            "log_std_init": r.log_std_init,
            "log_std_final": r.log_std_final,
            "learning_rate_final": r.learning_rate_final,
            "privileged_critic": bool(r.privileged_critic),
            "critic_warmup_updates": r.critic_warmup_updates,
            "training_seeds": None if pool is None else [min(pool), max(pool), len(pool)],
            "seed": run.seed,
            "init_policy": None if run.init_policy is None else str(run.init_policy),
            "vectorisation": run.vectorisation,
            "calibration": None if self.calibration is None else self.calibration.name,
            "calibration_sha256": None if self.calibration is None else self.calibration.sha256,
            "region_model_fingerprint": None
            if self.calibration is None
            else region_model_fingerprint(self.calibration.model),
            "randomise": self.randomisation.record(),
            "versions": versions(),
            # written only for the per-gate designs: a homogeneous run's record is unchanged
            **({} if self.layout is None else {"action": self.layout.kind}),
            # written only for a pi-residual reach other than the default: earlier records are unchanged
            **self._reach_record(),
        }

    def _reach_record(self) -> dict[str, float]:
        layout = self.layout
        if layout is None or layout.kind not in PI_RESIDUAL_ACTIONS or layout.residual_veh_h == PI_RESIDUAL_VEH_H:
            return {}
        return {"residual_veh_h": layout.residual_veh_h}

    # -- the model --------------------------------------------------------------------------
    def build_model(self) -> None:
        self.episodes_done, self.wall_s_before = 0, 0.0
        self.evaluations: list[dict[str, Any]] = []
        events_file = self.run.out / WORKER_EVENTS_FILE
        self.earlier_worker_events = (
            json.loads(events_file.read_text()) if self.resumed and events_file.is_file() else []
        )
        if self.resumed:
            self._resume()
        else:
            self.model = self._new_model()
            if self.source is not None and self.init_metadata is not None:
                self.model.policy.load_state_dict(self.source.policy.state_dict())
                self.init_metadata.normaliser.load_into(self.venv)
                _load_return_normaliser(self.venv, self.init_metadata)  # so the critic's scale matches
        if self.tb_dir is None:
            # Without a folder of its own SB3 makes an empty one under the system's temporary
            # directory on every learn(); a logger with no outputs writes nothing.
            self.model.set_logger(Logger(folder=None, output_formats=[]))

    def _new_model(self) -> PPO:
        r, run = self.recipe, self.run
        with warnings.catch_warnings():
            # A last, shorter minibatch per epoch is fine (SB3 warns when the rollout is not a multiple).
            warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
            return PPO(
                PrivilegedCriticPolicy if r.privileged_critic else "MlpPolicy",
                self.venv,
                learning_rate=r.learning_rate,
                n_steps=run.rollout_cycles_per_env,
                batch_size=r.minibatch_size,
                n_epochs=r.n_epochs,
                gamma=r.gamma,
                ent_coef=r.ent_coef,
                policy_kwargs={
                    "net_arch": {"pi": list(r.net_arch), "vf": list(r.net_arch)},
                    "activation_fn": torch.nn.Tanh,
                    "log_std_init": r.log_std_init,
                    **({"actor_state_dim": self._actor_dimension} if r.privileged_critic else {}),
                },
                tensorboard_log=None if self.tb_dir is None else str(self.tb_dir),
                seed=run.seed,
                device="cpu",
                verbose=0,
            )

    @property
    def _actor_dimension(self) -> int:
        """The actor's inputs: the state design's variables and the layout's gate features."""
        return actor_dimension(self.run.state, self.layout)

    def _resume(self) -> None:
        metadata = read_metadata(self.checkpoint_path)
        saved = {**metadata.training["checkpoint"], "training": metadata.training}
        for key in _RESUME_KEYS:
            if saved["training"].get(key) != self.training.get(key):
                raise ValueError(
                    f"cannot resume {self.checkpoint_path}: it was trained with {key}={saved['training'].get(key)!r}, "
                    f"this call asks for {self.training.get(key)!r} (use another out_dir or resume=False)"
                )
        metadata.normaliser.load_into(self.venv)
        _load_return_normaliser(self.venv, metadata)
        self.model = PPO.load(
            self.checkpoint_path,
            env=self.venv,
            device="cpu",
            tensorboard_log=None if self.tb_dir is None else str(self.tb_dir),
        )
        self.episodes_done = int(saved["episodes"])
        if isinstance(self.venv.unwrapped, BatchPlantVecEnv):
            if saved["seed_generator_state"] is not None:
                self.venv.unwrapped.set_rng_state(saved["seed_generator_state"])
        elif saved.get("envs_in_flight") is not None:
            if self.episodes_done < self._episodes_until():  # else nothing to learn: no replay
                self._resume_episodes_in_flight(saved)
        else:
            # A checkpoint of an earlier version, without its envs' episodes: SB3's load seeds the
            # envs as at the run's start, so they would draw the replication seeds of the first
            # episodes again; the rest of the run draws from a seed of its own.
            self.venv.seed(resume_seed(self.run.seed, self.episodes_done))
        self.wall_s_before = float(saved["wall_s_total"])
        evaluations_file = self.run.out / EVALUATIONS_FILE
        if evaluations_file.is_file():
            # Only what the checkpoint had seen (an evaluation may have been written after it).
            self.evaluations = [
                e for e in json.loads(evaluations_file.read_text()) if e["timesteps"] <= int(saved["timesteps"])
            ]

    def _episodes_until(self) -> int:
        """The episode count this call trains to: the budget, or the stop before it."""
        stop, budget = self.run.stop_after_episodes, self.recipe.episodes
        return budget if stop is None else min(budget, stop)

    def _resume_episodes_in_flight(self, saved: dict[str, Any]) -> None:
        """Take every env back into the episode it was running at the checkpoint (replayed from its
        record), with the normaliser, the running returns and the random generators of that moment:
        the rest of the run is the one an uninterrupted run would have had."""
        records = saved["envs_in_flight"]
        self.venv.set_options([{"resume": record} for record in records])
        self.venv.training = False  # the replayed states were counted in the normaliser already
        observation = self.venv.reset()
        self.venv.training = True
        self.venv.returns = np.asarray(saved["running_returns"], dtype=np.float64)
        self.model._last_obs = observation  # type: ignore[assignment]
        self.model._last_episode_starts = np.array([not record["actions"] for record in records])
        set_random_generator_states(saved["random_generators"])

    # -- learn and save ---------------------------------------------------------------------
    def learn(self) -> None:
        run, r = self.run, self.recipe
        self.callback = _TrainingCallback(
            out_dir=run.out,
            budget_episodes=r.episodes,
            episodes_done=self.episodes_done,
            wall_s_before=self.wall_s_before,
            checkpoint_every_updates=run.checkpoint_every_updates,
            eval_every_updates=r.eval_every_updates,
            eval_seeds=run.eval_seeds,
            scenario=run.scenario,
            state=run.state,
            scales=self.scales,
            training=self.training,
            evaluations=self.evaluations,
            progress_bar=run.progress_bar,
            calibration=self.calibration,
            schedules=r.schedules,
            critic_warmup_updates=r.critic_warmup_updates,
            plant=run.plant,
            keep_best=r.keep_best,
            eval_workers=run.n_envs,
            layout=self.layout,
            earlier_worker_events=self.earlier_worker_events,
            stop_after_episodes=run.stop_after_episodes,
        )
        self.start = time.perf_counter()
        self.learned = self.episodes_done < self._episodes_until()
        if not self.learned:
            return
        remaining = r.episodes - self.episodes_done
        # An upper bound: the callback stops at the episode budget.
        self.model.learn(
            total_timesteps=remaining * run.scenario.n_control_cycles + run.n_envs * run.rollout_cycles_per_env,
            callback=self.callback,
            reset_num_timesteps=not self.resumed,
            tb_log_name="ppo",
        )

    def save(self) -> TrainResult:
        run, model, callback = self.run, self.model, self.callback
        updates = _updates_done(model)
        stopped = callback.stopped_at_timesteps
        if self.learned:
            # A resumed run that had already reached its budget has nothing new to evaluate or keep.
            evaluations = self.evaluations
            evaluated = (model.num_timesteps, stopped)
            if run.eval_seeds and (not evaluations or evaluations[-1]["timesteps"] not in evaluated):
                callback.evaluate()
            if stopped is None:  # a stop was checkpointed where it stopped
                callback.checkpoint(updates)
        self.training["episodes"] = callback.episodes_done
        self.training["timesteps"] = int(model.num_timesteps if stopped is None else stopped)
        policy_path = run.out / POLICY_FILE
        # A run that had already reached its budget keeps its policy file byte for byte: stored
        # results are keyed by the file's SHA-256, and rewriting the same policy would rerun them.
        # A policy file behind the checkpoint (a call stopped by a kill, not at its stop) is rewritten.
        if self.learned or not policy_path.is_file() or _behind(policy_path, self.training["timesteps"]):
            metadata = _policy_metadata(
                model,
                self.venv,
                state=run.state,
                scales=self.scales,
                scenario=run.scenario,
                training=self.training,
                layout=self.layout,
            )
            save_policy(policy_path, model, metadata)
        worker_events = callback.write_worker_events()
        self.venv.close()
        keep_best = self.recipe.keep_best
        return TrainResult(
            policy_path=policy_path,
            out_dir=run.out,
            episodes=callback.episodes_done,
            timesteps=int(self.training["timesteps"]),
            updates=updates,
            wall_s=time.perf_counter() - self.start,
            wall_s_total=callback.wall_s_total,
            resumed=self.resumed,
            evaluations=list(self.evaluations),
            best_policy_path=run.out / BEST_POLICY_FILE if keep_best else None,
            best_evaluation=json.loads((run.out / BEST_STATE_FILE).read_text()) if keep_best else None,
            worker_events=worker_events,
            timing=dict(callback.timing),
            budget_episodes=self.recipe.episodes,
        )


def _load_return_normaliser(venv: VecNormalize, metadata: PolicyMetadata) -> None:
    venv.ret_rms.mean, venv.ret_rms.var, venv.ret_rms.count = (
        np.float64(metadata.return_normaliser[0]),
        np.float64(metadata.return_normaliser[1]),
        metadata.return_normaliser[2],
    )


def fine_tune(
    *,
    init_policy: str | Path,
    out_dir: str | Path,
    plant: str = "micro",
    scenario: Scenario = DEFAULT_SCENARIO,
    recipe: Recipe = MICRO_FINE_TUNING,
    eval_seeds: Sequence[int] = VALIDATION_SEEDS,
    n_envs: int | None = None,
    seed: int = 1,
    resume: bool = True,
    progress_bar: bool = True,
    tensorboard: bool = True,
    calibration: str | Path | None = None,
    vectorisation: str = "auto",
    ray_address: str | None = None,
    stop_after_episodes: int | None = None,
) -> TrainResult:
    """Transfer: continue training a saved policy (e.g. macro-trained) on ``plant`` with
    ``recipe`` (:data:`MICRO_FINE_TUNING`; a variant: ``MICRO_FINE_TUNING.replace(episodes=48)``).

    The state design, the action layout, the scales and the normaliser statistics come from
    ``init_policy``. ``vectorisation``, ``ray_address`` and ``stop_after_episodes``: as :func:`train`'s.
    Returns :func:`train`'s result; ``best_policy_path`` is the policy to use (the best on
    ``eval_seeds``, which may be the source policy itself when no update improved on it).
    """
    metadata = read_metadata(init_policy)
    return train(
        out_dir=out_dir,
        plant=plant,
        state=metadata.state,
        scenario=scenario,
        recipe=recipe,
        n_envs=n_envs,
        seed=seed,
        init_policy=init_policy,
        resume=resume,
        progress_bar=progress_bar,
        tensorboard=tensorboard,
        calibration=calibration,
        eval_seeds=eval_seeds,
        action="homogeneous" if metadata.action is None else metadata.action.kind,
        vectorisation=vectorisation,
        ray_address=ray_address,
        stop_after_episodes=stop_after_episodes,
    )
