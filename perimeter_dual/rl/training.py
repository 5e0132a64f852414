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

Output folder ``out_dir``: ``train_config.json`` (the config the folder belongs to: resuming it
with another config, other than the budget, is refused with the differing fields named; see
:data:`~perimeter_dual.rl.config.BUDGET_FIELDS`), ``.train.lock`` (held while a training writes
there: a second one into the same folder at once is refused), ``policy.zip`` (the final
policy; SB3 archive with the scales and VecNormalize statistics inside, see :mod:`perimeter_dual.rl.policy_io`),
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
resumed run starts new episodes instead. The batched macro plant's checkpoint keeps its
cohorts (each one's seeds, variants and actions so far, replayed on resume) in the same way, so
a macro run in pieces is the uninterrupted run too (tested). Evaluations and checkpoints fall on
the run's update count, wherever it was resumed.

The code: :mod:`~perimeter_dual.rl.config` (:class:`Recipe`, :class:`TrainConfig`: every option,
declared and validated once; a new option is one field there and its flag in the CLI),
:mod:`~perimeter_dual.rl.trainer` (:class:`Trainer`, :func:`train`, :func:`fine_tune`),
:mod:`~perimeter_dual.rl.callbacks` (budget, schedules, evaluation and best policy, checkpoint,
progress, timing), :mod:`~perimeter_dual.rl.checkpoint` (the folder: files, lock, config, the
random generators), :mod:`~perimeter_dual.rl.evaluation`. This module gathers their public names.

Vectorisation: ``"batch"`` steps all envs in one :class:`BatchPlantVecEnv` (macro only; the
default there); ``"subprocess"`` runs one ``PerimeterEnv`` per worker process (the default for
micro and meso: libsumo runs one simulation per process); ``"ray"`` runs each in a Ray actor
(:class:`~perimeter_dual.rl.ray_vec_env.RayVecEnv`: a local Ray or the cluster at
``ray_address``; a worker that dies or hangs is replaced and its episode replayed, or reported
lost in ``worker_events.json``); ``"serial"`` runs them in this process. Subprocess and Ray
give the same trajectories, and the same policy, for the same seeds.
"""

from __future__ import annotations

from perimeter_dual.rl.callbacks import actor_parameters, set_actor_trainable
from perimeter_dual.rl.checkpoint import (
    BEST_POLICY_FILE,
    BEST_STATE_FILE,
    CHECKPOINT_FILE,
    CHECKPOINT_STATE_FILE,
    CONFIG_FILE,
    EVAL_POLICY_FILE,
    EVALUATIONS_FILE,
    LOCK_FILE,
    POLICY_FILE,
    WORKER_EVENTS_FILE,
    random_generator_states,
    resume_seed,
    set_random_generator_states,
)
from perimeter_dual.rl.config import (
    BUDGET_FIELDS,
    DEFAULT_EPISODES,
    DEFAULT_RECIPE,
    DEFAULT_TRAINING_SEEDS,
    MESO_FINE_TUNING,
    MICRO_FINE_TUNING,
    STUDY_RECIPE,
    VALIDATION_SEEDS,
    VECTORISATIONS,
    Recipe,
    TrainConfig,
    TrainConfigError,
)
from perimeter_dual.rl.evaluation import batch_tts_h, micro_tts_h
from perimeter_dual.rl.trainer import Trainer, TrainResult, fine_tune, region_model_fingerprint, train
from perimeter_dual.rl.venvs import _EnvFactory, make_venv

__all__ = [
    "BEST_POLICY_FILE",
    "BEST_STATE_FILE",
    "BUDGET_FIELDS",
    "CHECKPOINT_FILE",
    "CHECKPOINT_STATE_FILE",
    "CONFIG_FILE",
    "DEFAULT_EPISODES",
    "DEFAULT_RECIPE",
    "DEFAULT_TRAINING_SEEDS",
    "EVALUATIONS_FILE",
    "EVAL_POLICY_FILE",
    "LOCK_FILE",
    "MESO_FINE_TUNING",
    "MICRO_FINE_TUNING",
    "POLICY_FILE",
    "STUDY_RECIPE",
    "VALIDATION_SEEDS",
    "VECTORISATIONS",
    "WORKER_EVENTS_FILE",
    "Recipe",
    "TrainConfig",
    "TrainConfigError",
    "TrainResult",
    "Trainer",
    "_EnvFactory",
    "actor_parameters",
    "batch_tts_h",
    "fine_tune",
    "make_venv",
    "micro_tts_h",
    "random_generator_states",
    "region_model_fingerprint",
    "resume_seed",
    "set_actor_trainable",
    "set_random_generator_states",
    "train",
]
