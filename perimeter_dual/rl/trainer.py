"""The trainer: one :class:`~perimeter_dual.rl.config.TrainConfig` run in named steps, as SB3 splits an algorithm.

:meth:`Trainer.setup` (the folder's lock and config, the region model, the initial policy, the
effective recipe, the run's record, the envs), :meth:`Trainer.build_model` (new, fine-tuned or
resumed), :meth:`Trainer.learn` (with the callbacks of :mod:`perimeter_dual.rl.callbacks`),
:meth:`Trainer.save`; :meth:`Trainer.train` runs them. :func:`train` and :func:`fine_tune` build
the config from keywords (the config's fields, declared once there) and run it.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecNormalize

from macro.builders import resolve_calibration
from perimeter_dual.controllers.builders import pi_gains_for
from perimeter_dual.core.versions import versions
from perimeter_dual.rl.callbacks import (
    RunProgress,
    TrainingCallbacks,
    training_callbacks,
    updates_done,
    write_worker_events,
)
from perimeter_dual.rl.checkpoint import (
    BEST_POLICY_FILE,
    BEST_STATE_FILE,
    CHECKPOINT_FILE,
    CONFIG_FILE,
    EVAL_POLICY_FILE,
    EVALUATIONS_FILE,
    LOCK_FILE,
    POLICY_FILE,
    WORKER_EVENTS_FILE,
    FolderLock,
    PolicySnapshot,
    behind,
    check_budget,
    check_folder_config,
    check_stop,
    file_sha256,
    load_return_normaliser,
    resume_seed,
    set_random_generator_states,
)
from perimeter_dual.rl.config import MICRO_FINE_TUNING, VALIDATION_SEEDS, Recipe, TrainConfig, env_kind
from perimeter_dual.rl.policy import PrivilegedCriticPolicy
from perimeter_dual.rl.policy_io import PolicyMetadata, read_metadata
from perimeter_dual.rl.randomise import Randomisation
from perimeter_dual.rl.spaces import (
    PI_RESIDUAL_ACTIONS,
    PI_RESIDUAL_VEH_H,
    ActionLayout,
    ObservationScales,
    actor_dimension,
)
from perimeter_dual.rl.vec_env import BatchPlantVecEnv
from perimeter_dual.rl.venvs import make_venv

__all__ = ["TrainResult", "Trainer", "fine_tune", "region_model_fingerprint", "train"]


@dataclass(frozen=True)
class TrainResult:
    """What one training call did.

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


def region_model_fingerprint(region_model: Any) -> str:
    """A short hash of a macro region model's parameters."""
    text = json.dumps(region_model.to_dict(), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


#: Training-record keys a checkpoint must share with the call that resumes it, where the folder
#: has no ``train_config.json`` (a folder of an earlier version): all but these.
_RECORD_KEYS_FREE = ("episodes_budget", "episodes", "timesteps", "checkpoint", "versions", "init_policy")
#: (The calibration, the scenario and the vectorisation are compared as calibration_sha256,
#: scenario_fingerprint and the env kind.)
_RECORD_KEYS_FREE += ("calibration", "scenario", "vectorisation")


def _take_back(out_dir: Path, files: set[str], folders: list[Path]) -> None:
    """Remove ``files`` of ``out_dir`` and the ``folders`` made for it (deepest first) where they
    are empty: what a training refused in its setup wrote (the lock, the folder's config)."""
    for name in files:
        (out_dir / name).unlink(missing_ok=True)
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:  # not empty (or not ours to remove): kept
            return


class Trainer:
    """Trains the PPO policy of one :class:`TrainConfig` into ``config.out_dir``
    (see :mod:`perimeter_dual.rl.training`)."""

    def __init__(self, config: TrainConfig):
        self.config = config
        self.recipe: Recipe = config.recipe
        self.lock = FolderLock(config.out_dir)

    def train(self) -> TrainResult:
        if self.config.torch_threads is not None:
            torch.set_num_threads(self.config.torch_threads)
        out_dir = self.config.out_dir
        made = [p for p in (out_dir, *out_dir.absolute().parents) if not p.exists()]
        before = {name for name in (LOCK_FILE, CONFIG_FILE) if (out_dir / name).exists()}
        out_dir.mkdir(parents=True, exist_ok=True)
        self.lock.acquire()
        try:
            try:
                self.setup()
                self.build_model()
            except BaseException:  # refused before training: leave nothing this call wrote
                self.lock.release()
                _take_back(out_dir, {LOCK_FILE, CONFIG_FILE} - before, made)
                raise
            self.learn()
            return self.save()
        finally:
            self.lock.release()

    # -- setup ----------------------------------------------------------------------------
    def setup(self) -> None:
        config = self.config
        self.calibration = resolve_calibration(config.calibration, config.scenario) if config.plant == "macro" else None
        models = self.calibration.ensemble_models() if config.randomise in ("calibration", "both") else ()
        self.randomisation = Randomisation(config.randomise, models)
        self.checkpoint_path = config.out_dir / CHECKPOINT_FILE
        self.resumed = config.resume and self.checkpoint_path.is_file()
        self.init_metadata = read_metadata(config.init_policy) if config.init_policy is not None else None
        self.source = PPO.load(config.init_policy, device="cpu") if config.init_policy is not None else None
        self.recipe = self._effective_recipe()
        if self.resumed:  # before the folder's config is written
            saved = read_metadata(self.checkpoint_path)
            check_budget(config.out_dir, saved, self.recipe.episodes)
            check_stop(config.out_dir, saved, config.stop_after_episodes)
        # The states keep the meaning they had for the policy: a fine-tuned policy keeps its
        # source's scales, a resumed one its checkpoint's.
        if self.resumed:
            self.scales = read_metadata(self.checkpoint_path).scales
        elif self.init_metadata is not None:
            self.scales = self.init_metadata.scales
        else:
            self.scales = ObservationScales.for_scenario(config.scenario)
        self.layout = self._action_layout()
        self.training = self._training_record()
        check_folder_config(config.out_dir, self._folder_record(), resuming=self.resumed)
        if not self.resumed:
            for stale in (BEST_POLICY_FILE, BEST_STATE_FILE, EVAL_POLICY_FILE, WORKER_EVENTS_FILE):
                (config.out_dir / stale).unlink(missing_ok=True)
        venv = make_venv(
            config,
            scales=self.scales,
            calibration=self.calibration,
            critic_state=self.recipe.privileged_critic,
            randomisation=self.randomisation,
            layout=self.layout,
        )
        self.venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=self.recipe.gamma)
        self.tb_dir = config.out_dir / "tensorboard" if config.tensorboard else None

    def _action_layout(self) -> ActionLayout | None:
        """What the actions set (None: one rate for every meter): a resumed run's checkpoint's, a
        fine-tuned policy's source's (whose kind TrainConfig checked), else the config's on its scenario."""
        config = self.config
        self.law_calibration = self.calibration  # what the record names (a SUMO plant's PI law: below)
        if self.resumed:
            saved = read_metadata(self.checkpoint_path).action
            kind = "homogeneous" if saved is None else saved.kind
            if kind != config.action:
                raise ValueError(
                    f"cannot resume {self.checkpoint_path}: it was trained with action={kind!r}, this call asks for "
                    f"{config.action!r} (use another out_dir or resume=False)"
                )
            return self._same_reach(saved, f"cannot resume {self.checkpoint_path}")
        if self.init_metadata is not None:
            return self._same_reach(self.init_metadata.action, f"init_policy {config.init_policy}")
        if config.action == "homogeneous":
            return None
        if config.action not in PI_RESIDUAL_ACTIONS:
            return ActionLayout.for_scenario(config.action, config.scenario)
        # pi-residual: the PI law of the calibration (on SUMO plants: the one named, or the default), as `pi` builds it
        self.law_calibration = self.calibration or resolve_calibration(config.calibration, config.scenario)
        gains = pi_gains_for(config.scenario, self.law_calibration)
        reach = PI_RESIDUAL_VEH_H if config.residual_veh_h is None else float(config.residual_veh_h)
        return ActionLayout.for_scenario(config.action, config.scenario, gains, reach)

    def _same_reach(self, layout: ActionLayout | None, what: str) -> ActionLayout | None:
        """``layout`` (a checkpoint's or a source policy's), unless the config asks for another reach."""
        asked = self.config.residual_veh_h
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
        """What the policy file records of its training (its keys unchanged since version 0.1:
        a policy's file, and so the keys of the results stored for it, depend on them)."""
        config, r = self.config, self.recipe
        pool = config.training_seeds
        return {
            "plant": config.plant,
            "state": config.state,
            "scenario": config.scenario.to_dict(),
            "scenario_fingerprint": config.scenario.fingerprint(),
            "episodes_budget": r.episodes,
            "episodes_per_batch": r.episodes_per_batch,
            "n_envs": config.resolved_n_envs,
            "rollout_cycles_per_env": config.resolved_rollout_cycles_per_env,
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
            "seed": config.seed,
            "init_policy": None if config.init_policy is None else str(config.init_policy),
            "vectorisation": config.resolved_vectorisation,
            **self._calibration_record(),
            "randomise": self.randomisation.record(),
            "versions": versions(),
            # written only for the per-gate designs: a homogeneous run's record is unchanged
            **({} if self.layout is None else {"action": self.layout.kind}),
            # written only for a pi-residual reach other than the default: earlier records are unchanged
            **self._reach_record(),
        }

    def _calibration_record(self) -> dict[str, Any]:
        """The calibration the run reads: the macro plant's, or on a SUMO plant its pi-residual PI
        law's (a resumed or fine-tuned run's law is its checkpoint's or its source's, as they record it)."""
        keys, cal = ("calibration", "calibration_sha256", "region_model_fingerprint"), self.law_calibration
        law_of = read_metadata(self.checkpoint_path) if self.resumed else self.init_metadata
        if cal is None and self.layout is not None and self.layout.kind in PI_RESIDUAL_ACTIONS and law_of is not None:
            return {key: law_of.training.get(key) for key in keys}
        if cal is None:
            return dict.fromkeys(keys)
        return dict(zip(keys, (cal.name, cal.sha256, region_model_fingerprint(cal.model)), strict=True))

    def _reach_record(self) -> dict[str, float]:
        layout = self.layout
        if layout is None or layout.kind not in PI_RESIDUAL_ACTIONS or layout.residual_veh_h == PI_RESIDUAL_VEH_H:
            return {}
        return {"residual_veh_h": layout.residual_veh_h}

    def _folder_record(self) -> dict[str, Any]:
        """The config the folder belongs to (``train_config.json``): files by content, not by path."""
        record = self.config.record()
        record["calibration"] = self.training["calibration_sha256"]
        record["region_model_fingerprint"] = self.training["region_model_fingerprint"]
        init = self.config.init_policy
        record["init_policy"] = None if init is None else file_sha256(init)
        return record

    # -- the model --------------------------------------------------------------------------
    def build_model(self) -> None:
        self.episodes_done, self.wall_s_before = 0, 0.0
        self.evaluations: list[dict[str, Any]] = []
        events_file = self.config.out_dir / WORKER_EVENTS_FILE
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
                load_return_normaliser(self.venv, self.init_metadata)  # so the critic's scale matches
        if self.tb_dir is None:
            # Without a folder of its own SB3 makes an empty one under the system's temporary
            # directory on every learn(); a logger with no outputs writes nothing.
            self.model.set_logger(Logger(folder=None, output_formats=[]))

    def _new_model(self) -> PPO:
        r, config = self.recipe, self.config
        with warnings.catch_warnings():
            # A last, shorter minibatch per epoch is fine (SB3 warns when the rollout is not a multiple).
            warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
            return PPO(
                PrivilegedCriticPolicy if r.privileged_critic else "MlpPolicy",
                self.venv,
                learning_rate=r.learning_rate,
                n_steps=config.resolved_rollout_cycles_per_env,
                batch_size=r.minibatch_size,
                n_epochs=r.n_epochs,
                gamma=r.gamma,
                ent_coef=r.ent_coef,
                policy_kwargs={
                    "net_arch": {"pi": list(r.net_arch), "vf": list(r.net_arch)},
                    "activation_fn": torch.nn.Tanh,
                    "log_std_init": r.log_std_init,
                    **({"actor_state_dim": actor_dimension(config.state, self.layout)} if r.privileged_critic else {}),
                },
                tensorboard_log=None if self.tb_dir is None else str(self.tb_dir),
                seed=config.seed,
                device="cpu",
                verbose=0,
            )

    def _resume(self) -> None:
        metadata = read_metadata(self.checkpoint_path)
        saved = {**metadata.training["checkpoint"], "training": metadata.training}
        self._check_record(saved["training"])
        metadata.normaliser.load_into(self.venv)
        load_return_normaliser(self.venv, metadata)
        tb = None if self.tb_dir is None else str(self.tb_dir)
        self.model = PPO.load(self.checkpoint_path, env=self.venv, device="cpu", tensorboard_log=tb)
        self.episodes_done = int(saved["episodes"])
        learning = self.episodes_done < self.config.episodes_until  # else nothing to learn: no replay
        batch = self.venv.unwrapped if isinstance(self.venv.unwrapped, BatchPlantVecEnv) else None
        if batch is not None:
            if saved["seed_generator_state"] is not None:
                batch.set_rng_state(saved["seed_generator_state"])
            if saved.get("batch_in_flight") is not None and learning:
                self._resume_batch_in_flight(batch, saved)
        elif saved.get("envs_in_flight") is not None:
            if learning:
                self._resume_episodes_in_flight(saved)
        else:
            # A checkpoint of an earlier version, without its envs' episodes: SB3's load seeds the
            # envs as at the run's start, so they would draw the replication seeds of the first
            # episodes again; the rest of the run draws from a seed of its own.
            self.venv.seed(resume_seed(self.config.seed, self.episodes_done))
        self.wall_s_before = float(saved["wall_s_total"])
        evaluations_file = self.config.out_dir / EVALUATIONS_FILE
        if evaluations_file.is_file():
            # Only what the checkpoint had seen (an evaluation may have been written after it).
            steps = int(saved["timesteps"])
            self.evaluations = [e for e in json.loads(evaluations_file.read_text()) if e["timesteps"] <= steps]

    def _check_record(self, stored: dict[str, Any]) -> None:
        """The checkpoint's training record against this call's (what a folder of an earlier
        version, without ``train_config.json``, is checked by)."""
        kinds = [env_kind(str(record.get("vectorisation"))) for record in (stored, self.training)]
        if kinds[0] != kinds[1]:
            raise ValueError(
                f"cannot resume {self.checkpoint_path}: its envs ran as {kinds[0]!r}, this call's as {kinds[1]!r}"
            )
        for key in sorted((set(stored) | set(self.training)) - set(_RECORD_KEYS_FREE)):
            if stored.get(key) != self.training.get(key):
                raise ValueError(
                    f"cannot resume {self.checkpoint_path}: it was trained with {key}={stored.get(key)!r}, "
                    f"this call asks for {self.training.get(key)!r} (use another out_dir or resume=False)"
                )

    def _resume_episodes_in_flight(self, saved: dict[str, Any]) -> None:
        """Take every env back into the episode it was running at the checkpoint (replayed from its
        record), with the normaliser, the running returns and the random generators of that moment:
        the rest of the run is the one an uninterrupted run would have had."""
        records = saved["envs_in_flight"]
        self.venv.set_options([{"resume": record} for record in records])
        self.venv.training = False  # the replayed states were counted in the normaliser already
        observation = self.venv.reset()
        self.venv.training = True
        self._restore_moment(saved, observation, np.array([not record["actions"] for record in records]))

    def _resume_batch_in_flight(self, batch: BatchPlantVecEnv, saved: dict[str, Any]) -> None:
        """The batched macro plant's cohorts replayed to where the checkpoint found them (as
        :meth:`_resume_episodes_in_flight` does for envs in worker processes)."""
        states = batch.resume_in_flight(saved["batch_in_flight"])
        self.venv.old_obs = states
        self._restore_moment(saved, self.venv.normalize_obs(states), batch.episode_starts())

    def _restore_moment(self, saved: dict[str, Any], observation: Any, starts: np.ndarray) -> None:
        self.venv.returns = np.asarray(saved["running_returns"], dtype=np.float64)
        self.model._last_obs = observation  # type: ignore[assignment]
        self.model._last_episode_starts = starts
        set_random_generator_states(saved["random_generators"])

    # -- learn and save ---------------------------------------------------------------------
    def learn(self) -> None:
        config, r = self.config, self.recipe
        progress = RunProgress(r.episodes, self.episodes_done, self.wall_s_before, config.stop_after_episodes)
        snapshot = PolicySnapshot(
            state=config.state, scales=self.scales, scenario=config.scenario, layout=self.layout, training=self.training
        )
        self.callbacks: TrainingCallbacks = training_callbacks(
            config,
            progress,
            snapshot,
            calibration=self.calibration,
            evaluations=self.evaluations,
            earlier_events=self.earlier_worker_events,
            schedules=r.schedules,
            critic_warmup_updates=r.critic_warmup_updates,
        )
        self.snapshot = snapshot
        self.start = time.perf_counter()
        self.learned = self.episodes_done < config.episodes_until
        if not self.learned:
            return
        # An upper bound (the callbacks stop at the budget): every env runs at most one episode
        # more than its share of what is left, each at most the episode cap, plus one rollout.
        n_envs, cycles = config.resolved_n_envs, config.scenario.n_control_cycles
        per_env = math.ceil((r.episodes - self.episodes_done) / n_envs) + 1
        bound = n_envs * (per_env * cycles + config.resolved_rollout_cycles_per_env)
        reset = not self.resumed
        self.model.learn(
            total_timesteps=bound, callback=self.callbacks.timing, reset_num_timesteps=reset, tb_log_name="ppo"
        )

    def save(self) -> TrainResult:
        config, model, callbacks = self.config, self.model, self.callbacks
        progress = callbacks.progress
        updates = updates_done(model)
        stopped = progress.stopped_at_timesteps
        if self.learned:
            # A resumed run that had already reached its budget has nothing new to evaluate or keep.
            evaluations = self.evaluations
            if config.eval_seeds and (
                not evaluations or evaluations[-1]["timesteps"] not in (model.num_timesteps, stopped)
            ):
                callbacks.evaluation.evaluate()
            if stopped is None:  # a stop was checkpointed where it stopped
                callbacks.checkpoint.write()
        self.training["episodes"] = progress.episodes_done
        self.training["timesteps"] = int(model.num_timesteps if stopped is None else stopped)
        policy_path = config.out_dir / POLICY_FILE
        # A run that had already reached its budget keeps its policy file byte for byte: stored
        # results are keyed by the file's SHA-256, and rewriting the same policy would rerun them.
        # A policy file behind the checkpoint (a call stopped by a kill, not at its stop) is rewritten.
        if self.learned or not policy_path.is_file() or behind(policy_path, self.training["timesteps"]):
            self.snapshot.save(policy_path, model, self.training)
        worker_events = write_worker_events(model, config, self.earlier_worker_events)
        self.venv.close()
        keep_best = self.recipe.keep_best
        return TrainResult(
            policy_path=policy_path,
            out_dir=config.out_dir,
            episodes=progress.episodes_done,
            timesteps=int(self.training["timesteps"]),
            updates=updates,
            wall_s=time.perf_counter() - self.start,
            wall_s_total=progress.wall_s_total,
            resumed=self.resumed,
            evaluations=list(self.evaluations),
            best_policy_path=config.out_dir / BEST_POLICY_FILE if keep_best else None,
            best_evaluation=json.loads((config.out_dir / BEST_STATE_FILE).read_text()) if keep_best else None,
            worker_events=worker_events,
            timing=dict(callbacks.timing.timing),
            budget_episodes=self.recipe.episodes,
        )


_CONFIG_FIELDS = frozenset(f.name for f in fields(TrainConfig))


def train(**options: Any) -> TrainResult:
    """Train a PPO policy and save it as ``out_dir/policy.zip``: ``options`` are the fields of
    :class:`~perimeter_dual.rl.config.TrainConfig` (documented there, declared nowhere else;
    an unknown one is refused), e.g. ``train(out_dir=..., recipe=DEFAULT_RECIPE.replace(episodes=1200))``."""
    unknown = sorted(set(options) - _CONFIG_FIELDS)
    if unknown:
        raise TypeError(
            f"train() got unknown option(s) {unknown}; allowed: the fields of TrainConfig {sorted(_CONFIG_FIELDS)}"
        )
    return Trainer(TrainConfig(**options)).train()


def fine_tune(*, init_policy: str | Path, **options: Any) -> TrainResult:
    """Transfer: continue training a saved policy (e.g. macro-trained) on ``plant`` (default "micro")
    with ``recipe`` (default :data:`MICRO_FINE_TUNING`; a variant: ``MICRO_FINE_TUNING.replace(episodes=48)``),
    validated on ``eval_seeds`` (default :data:`VALIDATION_SEEDS`); other ``options``: as :func:`train`'s.

    The state design and the action design come from ``init_policy`` (as do the action layout,
    the scales and the normaliser statistics). Returns :func:`train`'s result; ``best_policy_path``
    is the policy to use (the best on ``eval_seeds``, which may be the source policy itself).
    """
    metadata: PolicyMetadata = read_metadata(init_policy)
    defaults = {"plant": "micro", "recipe": MICRO_FINE_TUNING, "eval_seeds": VALIDATION_SEEDS}
    action = "homogeneous" if metadata.action is None else metadata.action.kind
    return train(**{**defaults, **options, "init_policy": init_policy, "state": metadata.state, "action": action})
