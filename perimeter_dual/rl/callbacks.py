"""The training run's callbacks, one per concern, in stable-baselines3's way (a ``CallbackList``).

:func:`training_callbacks` builds them in the order they must run at each rollout start:
:class:`EpisodeBudget` (counts completed episodes, stops at the budget or at
``stop_after_episodes``), :class:`Schedules` (the noise and learning-rate schedules, the
critic's warm-up), :class:`Evaluation` (deterministic TTS on the evaluation seeds, the best
policy kept), :class:`Checkpoint` (the run's state, to resume exactly) and
:class:`ProgressBar`, all inside :class:`Timing` (where the wall time goes). They share one
:class:`RunProgress`. Evaluations and checkpoints fall on the run's update count, not the
call's, so that a run resumed anywhere evaluates and checkpoints where the uninterrupted run does.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.utils import FloatSchedule

from perimeter_dual.rl.checkpoint import (
    BEST_POLICY_FILE,
    BEST_STATE_FILE,
    CHECKPOINT_FILE,
    CHECKPOINT_STATE_FILE,
    EVAL_POLICY_FILE,
    EVALUATIONS_FILE,
    WORKER_EVENTS_FILE,
    PolicySnapshot,
    random_generator_states,
)
from perimeter_dual.rl.config import TrainConfig, _Schedules
from perimeter_dual.rl.controller import PPOController
from perimeter_dual.rl.evaluation import batch_tts_h, micro_tts_h
from perimeter_dual.rl.policy_io import ObservationNormaliser, atomic_write_json
from perimeter_dual.rl.vec_env import BatchPlantVecEnv

__all__ = [
    "Checkpoint",
    "EpisodeBudget",
    "Evaluation",
    "ProgressBar",
    "RunProgress",
    "Schedules",
    "Timing",
    "actor_parameters",
    "set_actor_trainable",
    "training_callbacks",
    "updates_done",
]


def updates_done(model: PPO) -> int:
    """PPO updates made so far (SB3 counts gradient epochs)."""
    return model._n_updates // max(model.n_epochs, 1)


def actor_parameters(policy: Any) -> list[torch.nn.Parameter]:
    """The actor's weights (the network giving the mean of the Gaussian), without the log
    standard deviation and without the critic's."""
    return [p for module in (policy.mlp_extractor.policy_net, policy.action_net) for p in module.parameters()]


def set_actor_trainable(policy: Any, trainable: bool) -> None:
    """Turn the gradient of the actor's weights (:func:`actor_parameters`) on or off; the critic's stay on.

    The log standard deviation is left to :class:`Schedules` (or learned, as SB3 has it).
    """
    for parameter in actor_parameters(policy):
        parameter.requires_grad_(trainable)


@dataclass
class RunProgress:
    """What the callbacks share: the episode count [episodes] and the budget, the wall time
    before this call [s], this call's rollouts, and where a stop ended the call."""

    budget_episodes: int
    episodes_done: int
    wall_s_before: float = 0.0
    stop_after_episodes: int | None = None
    start: float = field(default_factory=time.perf_counter)
    rollouts: int = 0
    #: set when this call stops at stop_after_episodes: the timesteps of its last update
    stopped_at_timesteps: int | None = None
    #: the episode count when this call's current rollout began, and when the one before it began
    #: (the rollout of the last update; None before this call's second rollout)
    rollout_from_episodes: int | None = None
    update_from_episodes: int | None = None

    @property
    def wall_s_total(self) -> float:
        return self.wall_s_before + time.perf_counter() - self.start

    @property
    def after_update(self) -> bool:
        """Every rollout after this call's first follows an update."""
        return self.rollouts > 1

    @property
    def stopping(self) -> bool:
        stop = self.stop_after_episodes
        return stop is not None and self.episodes_done >= stop


class EpisodeBudget(BaseCallback):
    """Counts completed episodes (a lost one, whose Ray worker failed past its retries, is not
    one of the budget's) and stops at the budget, or right after the first update past ``stop_after_episodes``."""

    def __init__(self, progress: RunProgress):
        super().__init__(verbose=0)
        self.progress = progress

    def _on_rollout_start(self) -> None:
        p = self.progress
        p.rollouts += 1
        p.update_from_episodes, p.rollout_from_episodes = p.rollout_from_episodes, p.episodes_done
        if p.after_update and p.stopping:
            # A stop between updates (checkpointed by Checkpoint): the next step ends this call, and
            # neither it nor what it finishes counts (the resumed run takes that step again).
            p.stopped_at_timesteps = int(self.model.num_timesteps)

    def _on_step(self) -> bool:
        p = self.progress
        if p.stopped_at_timesteps is not None:
            return False
        dones, infos = self.locals["dones"], self.locals["infos"]
        finished = sum(1 for done, info in zip(dones, infos) if done and not info.get("lost_episode"))
        if finished:
            p.episodes_done += finished
            for info in infos:
                if "tts_h" in info:
                    self.logger.record_mean("rollout/tts_h", info["tts_h"])
        return p.episodes_done < p.budget_episodes


class Schedules(BaseCallback):
    """The recipe's schedules over the fraction of the budget done, set before each rollout, and
    the critic's warm-up: during its first updates the actor's weights are frozen."""

    def __init__(self, progress: RunProgress, schedules: _Schedules, critic_warmup_updates: int):
        super().__init__(verbose=0)
        self.progress = progress
        self.schedules = schedules
        self.critic_warmup_updates = critic_warmup_updates

    def _on_rollout_start(self) -> None:
        p = self.progress
        fraction = min(p.episodes_done / p.budget_episodes, 1.0)
        if self.schedules.learning_rate is not None:
            start, end = self.schedules.learning_rate
            rate = start + (end - start) * fraction
            self.model.learning_rate = rate
            self.model.lr_schedule = FloatSchedule(rate)
        if self.schedules.log_std is not None:
            start, end = self.schedules.log_std
            self.model.policy.log_std.requires_grad_(False)
            self.model.policy.log_std.data.fill_(start + (end - start) * fraction)

    def _on_rollout_end(self) -> None:
        set_actor_trainable(self.model.policy, updates_done(self.model) >= self.critic_warmup_updates)

    def _on_step(self) -> bool:
        return True


class Evaluation(BaseCallback):
    """Deterministic TTS on the config's ``eval_seeds`` every ``recipe.eval_every_updates``
    updates (``evaluations.json``): on the batched macro plant, or SUMO episodes in worker
    processes; with ``recipe.keep_best`` also before the first update, the best kept as ``best.zip``."""

    def __init__(
        self,
        progress: RunProgress,
        snapshot: PolicySnapshot,
        config: TrainConfig,
        calibration: Any,
        evaluations: list[dict[str, Any]],
    ):
        super().__init__(verbose=0)
        self.progress = progress
        self.snapshot = snapshot
        self.config = config
        self.calibration = calibration
        self.evaluations = evaluations

    def _on_training_start(self) -> None:
        if self.config.recipe.keep_best and self.config.eval_seeds and not self.evaluations:
            self.evaluate()  # the policy before any update (for fine-tuning, the source policy) is a candidate too

    def _on_rollout_start(self) -> None:
        every = self.config.recipe.eval_every_updates
        if self.progress.after_update and self.config.eval_seeds and updates_done(self.model) % every == 0:
            self.evaluate()

    def _on_step(self) -> bool:
        return True

    def evaluate(self) -> dict[str, Any]:
        config, snapshot, out = self.config, self.snapshot, self.config.out_dir
        if config.plant == "macro":
            venv = self.model.get_vec_normalize_env()
            assert venv is not None
            controller = PPOController(
                self.model.policy,
                state=snapshot.state,
                scales=snapshot.scales,
                normaliser=ObservationNormaliser.from_vec_normalize(venv),
                min_rate_veh_h=config.scenario.min_rate_veh_h,
                max_rate_veh_h=config.scenario.max_rate_veh_h,
                action=snapshot.layout,
            )
            tts = batch_tts_h(controller, config.scenario, config.eval_seeds, self.calibration)
            saved = None
        else:
            saved = snapshot.save(out / EVAL_POLICY_FILE, self.model, self._counted())
            workers = config.resolved_n_envs
            tts = micro_tts_h(saved, config.scenario, config.eval_seeds, workers=workers, plant=config.plant)
        record = {
            "wall_s_total": self.progress.wall_s_total,
            "episodes": self.progress.episodes_done,
            "timesteps": int(self.model.num_timesteps),
            "seeds": list(config.eval_seeds),
            "tts_h": tts.tolist(),
            "mean_tts_h": float(tts.mean()),
        }
        self.evaluations.append(record)
        self.logger.record("eval/mean_tts_h", record["mean_tts_h"])
        atomic_write_json(out / EVALUATIONS_FILE, self.evaluations)
        if config.recipe.keep_best:
            self._keep_if_best(record, saved)
        return record

    def _keep_if_best(self, record: dict[str, Any], saved: Any) -> None:
        out = self.config.out_dir
        best_file = out / BEST_STATE_FILE
        best = json.loads(best_file.read_text()) if best_file.is_file() else None
        if best is None or record["mean_tts_h"] < best["mean_tts_h"]:
            if saved is None:
                self.snapshot.save(out / BEST_POLICY_FILE, self.model, self._counted())
            else:
                saved.replace(out / BEST_POLICY_FILE)
            atomic_write_json(best_file, record)

    def _counted(self) -> dict[str, Any]:
        """The run's record with its counts so far."""
        episodes, steps = self.progress.episodes_done, int(self.model.num_timesteps)
        return {**self.snapshot.training, "episodes": episodes, "timesteps": steps}


class Checkpoint(BaseCallback):
    """``checkpoint.zip`` (with the run's state inside; ``checkpoint.json`` is a copy to read) every
    ``checkpoint_every_updates`` updates and at a stop, written atomically.

    The state holds the counts, the seed generator and every env's running episode (SUMO envs:
    :meth:`PerimeterEnv.in_flight`; the batched macro plant: :meth:`BatchPlantVecEnv.in_flight`),
    the return normaliser's running returns and the random generators of torch, numpy and
    Python, so that a resumed run goes on as if it had not stopped."""

    def __init__(self, progress: RunProgress, snapshot: PolicySnapshot, config: TrainConfig, earlier_events: list):
        super().__init__(verbose=0)
        self.progress = progress
        self.snapshot = snapshot
        self.config = config
        self.earlier_events = list(earlier_events)

    def _on_rollout_start(self) -> None:
        p = self.progress
        if p.after_update and (p.stopping or updates_done(self.model) % self.config.checkpoint_every_updates == 0):
            self.write(after_update=True)

    def _on_step(self) -> bool:
        return True

    def write(self, *, after_update: bool = False) -> None:
        """The checkpoint; ``after_update``: written right after an update, where a stop at any
        episode count past the one its rollout began at (``stops_after_from`` and up) stops."""
        model, p = self.model, self.progress
        update_from = p.update_from_episodes if after_update else None
        state: dict[str, Any] = {
            "episodes": p.episodes_done,
            "timesteps": int(model.num_timesteps),
            "updates": updates_done(model),
            "wall_s_total": p.wall_s_total,
            "seed_generator_state": None,
            "stops_after_from": None if update_from is None else update_from + 1,
        }
        env = model.get_env()
        in_flight: Any = None
        if env is not None and isinstance(env.unwrapped, BatchPlantVecEnv):
            state["seed_generator_state"] = env.unwrapped.rng_state()
            state["batch_in_flight"] = in_flight = env.unwrapped.in_flight()
        elif env is not None:
            records = env.env_method("in_flight")
            if all(r is not None for r in records):
                state["envs_in_flight"] = in_flight = records
        if in_flight is not None:
            venv = model.get_vec_normalize_env()
            assert venv is not None
            state["running_returns"] = [float(x) for x in venv.returns]
            state["random_generators"] = random_generator_states()
        out, training = self.config.out_dir, self.snapshot.training
        self.snapshot.save(out / CHECKPOINT_FILE, model, {**training, "checkpoint": state})
        atomic_write_json(out / CHECKPOINT_STATE_FILE, {**state, "training": training})
        write_worker_events(model, self.config, self.earlier_events)


def write_worker_events(model: PPO | None, config: TrainConfig, earlier: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The Ray workers' failures so far, this call's after those of the calls it resumed
    (``worker_events.json``; nothing is written when there were none)."""
    env = model.get_env() if model is not None else None
    events = list(getattr(env.unwrapped, "events", [])) if env is not None else []
    everything = list(earlier) + events
    if everything:
        atomic_write_json(config.out_dir / WORKER_EVENTS_FILE, everything)
    return everything


class ProgressBar(BaseCallback):
    """The episodes done of the budget, on tqdm's rich bar (the one SB3 uses)."""

    def __init__(self, progress: RunProgress):
        super().__init__(verbose=0)
        self.progress = progress
        self._bar: Any = None
        self._shown = progress.episodes_done

    def _on_training_start(self) -> None:
        from tqdm import TqdmExperimentalWarning
        from tqdm.rich import tqdm  # rich: imported only where a bar is drawn

        with warnings.catch_warnings():
            # tqdm calls its rich bar experimental on every construction
            warnings.simplefilter("ignore", TqdmExperimentalWarning)
            self._bar = tqdm(total=self.progress.budget_episodes, initial=self._shown, unit="episode")

    def _on_step(self) -> bool:
        done = self.progress.episodes_done
        if self._bar is not None and done > self._shown:
            self._bar.update(done - self._shown)
            self._shown = done
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()


class Timing(CallbackList):
    """The other callbacks, with where the wall time went [s]: ``collect_s`` (rollouts),
    ``update_s`` (PPO updates), ``evaluate_s`` (what the callbacks do between updates:
    evaluations, checkpoints) and ``plant_s`` (the plants' own time in the episodes completed)."""

    def __init__(self, callbacks: list[BaseCallback]):
        super().__init__(callbacks)
        self.timing = {"collect_s": 0.0, "update_s": 0.0, "evaluate_s": 0.0, "plant_s": 0.0}
        self._phase: tuple[str, float] | None = None

    def _on_rollout_start(self) -> None:
        self._enter("evaluate_s")
        super()._on_rollout_start()
        self._enter("collect_s")

    def _on_rollout_end(self) -> None:
        self._enter("update_s")
        super()._on_rollout_end()

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                self.timing["plant_s"] += float(info.get("plant_s", 0.0))
        return super()._on_step()

    def _on_training_end(self) -> None:
        self._enter(None)
        super()._on_training_end()

    def _enter(self, phase: str | None) -> None:
        """Charge the time since the last phase change to that phase, then start ``phase``."""
        now = time.perf_counter()
        if self._phase is not None:
            self.timing[self._phase[0]] += now - self._phase[1]
        self._phase = None if phase is None else (phase, now)


@dataclass
class TrainingCallbacks:
    """The run's callbacks by name (``timing`` is the list to give to ``learn``)."""

    progress: RunProgress
    evaluation: Evaluation
    checkpoint: Checkpoint
    timing: Timing


def training_callbacks(
    config: TrainConfig,
    progress: RunProgress,
    snapshot: PolicySnapshot,
    *,
    calibration: Any,
    evaluations: list[dict[str, Any]],
    earlier_events: list[dict[str, Any]],
    schedules: _Schedules,
    critic_warmup_updates: int,
) -> TrainingCallbacks:
    """The callbacks of one ``learn`` call, in the order they run (see the module docstring)."""
    evaluation = Evaluation(progress, snapshot, config, calibration, evaluations)
    checkpoint = Checkpoint(progress, snapshot, config, earlier_events)
    callbacks: list[BaseCallback] = [
        EpisodeBudget(progress),
        Schedules(progress, schedules, critic_warmup_updates),
        evaluation,
        checkpoint,
    ]
    if config.progress_bar:
        callbacks.append(ProgressBar(progress))
    return TrainingCallbacks(progress, evaluation, checkpoint, Timing(callbacks))
