"""What a training run is: the PPO :class:`Recipe` and the frozen :class:`TrainConfig` that holds it.

Every training option is declared once, as a field of :class:`TrainConfig` (PPO's
hyperparameters and schedules as a field of its :class:`Recipe`), with its unit in the
docstring, and validated once, in ``__post_init__``: a refused value raises
:class:`TrainConfigError`, one line that names the field, what was found and what is allowed
(a bool is not a number). Adding a training option is one field here and its flag in
``perimeter_dual/cli/train.py`` (``add_train``, the flag's ``dest`` the field's name, so that
the CLI's errors name the flag); nothing in between re-declares it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import DEFAULT_SCENARIO, Scenario
from perimeter_dual.rl.env import validate_replication_seeds
from perimeter_dual.rl.plants import training_plants
from perimeter_dual.rl.policy_io import check_policy_site, read_metadata
from perimeter_dual.rl.randomise import RANDOMISE
from perimeter_dual.rl.spaces import ACTIONS, PI_RESIDUAL_ACTIONS
from perimeter_dual.rl.state_designs import state_design, state_design_names

__all__ = [
    "BUDGET_FIELDS",
    "DEFAULT_EPISODES",
    "DEFAULT_RECIPE",
    "DEFAULT_TRAINING_SEEDS",
    "MESO_FINE_TUNING",
    "MICRO_FINE_TUNING",
    "STUDY_RECIPE",
    "VALIDATION_SEEDS",
    "VECTORISATIONS",
    "Recipe",
    "TrainConfig",
    "TrainConfigError",
    "config_differences",
    "env_kind",
]

DEFAULT_TRAINING_SEEDS: range = range(1001, 2001)
#: Default training budget [episodes]: twice the study's 1,200 (see :mod:`perimeter_dual.rl.training`).
DEFAULT_EPISODES = 2400
VECTORISATIONS: tuple[str, ...] = ("auto", "batch", "subprocess", "ray", "serial")
#: Validation seeds of :func:`~perimeter_dual.rl.trainer.fine_tune` (the benchmarks' evaluation seeds 1..3 stay out).
VALIDATION_SEEDS: tuple[int, ...] = (4, 5, 6)
#: Fields a resumed run may change: the budget, and how the run is shown and where its envs run
#: (none of them changes the policy). Any other difference from the folder's config is refused.
BUDGET_FIELDS: tuple[str, ...] = (
    "episodes",
    "stop_after_episodes",
    "out_dir",
    "resume",
    "progress_bar",
    "tensorboard",
    "torch_threads",
    "checkpoint_every_updates",
    "ray_address",
)

#: How a message names what is not a field of its own (the CLI passes its own words, see TrainConfigError.render).
_PHRASES = {
    "vectorisation=ray": "vectorisation 'ray'",
    "a pi-residual action": f"pi-residual action ({', '.join(PI_RESIDUAL_ACTIONS)})",
    "the batched macro plant": "plant 'macro' with vectorisation 'batch' (the batched macro plant)",
}


class TrainConfigError(ValueError):
    """A training option refused, in one line. ``field``: the option's field name.

    The message names options by their field names; :meth:`render` names them in another
    vocabulary (the CLI's flags), so that a check written once reads right in both.
    """

    def __init__(self, field_name: str, compose: Callable[[Callable[[str], str]], str]):
        self.field = field_name
        self._compose = compose
        super().__init__(compose(lambda name: _PHRASES.get(name, name)))

    def render(self, labels: Mapping[str, str]) -> str:
        """The message with each field (or phrase) named as ``labels`` names it."""
        return self._compose(lambda name: labels.get(name, _PHRASES.get(name, name)))


def _refuse(field_name: str, compose: Callable[[Callable[[str], str]], str]) -> TrainConfigError:
    return TrainConfigError(field_name, compose)


def _check_int(name: str, value: Any, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise _refuse(name, lambda n: f"{n(name)} must be an integer >= {minimum}; got {value!r}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise _refuse(name, lambda n: f"{n(name)} must be True or False; got {value!r}")


def _seeds(name: str, value: Any) -> tuple[int, ...]:
    """A non-empty sequence of integer seeds >= 0 as a tuple."""
    try:
        seeds = validate_replication_seeds(value)
    except (TypeError, ValueError):  # not a sequence, or not of integers >= 0
        seeds = None
    if not seeds:
        raise _refuse(name, lambda n: f"{n(name)} must be a non-empty sequence of integers >= 0; got {value!r}")
    return seeds


def _check_choice(name: str, value: Any, choices: Sequence[str]) -> None:
    if not isinstance(value, str) or value not in choices:
        raise _refuse(name, lambda n: f"{n(name)} must be one of {', '.join(choices)}; got {value!r}")


@dataclass(frozen=True)
class _Schedules:
    """Linear schedules over the fraction of the episode budget done (0 at the start, 1 at the end).

    ``learning_rate``: (start, end) [per step] or None (SB3's constant rate). ``log_std``:
    (start, end) of the Gaussian's log standard deviation, which is then not learned (its
    gradient is off, so the entropy bonus has no effect), or None (learned).
    """

    learning_rate: tuple[float, float] | None
    log_std: tuple[float, float] | None


@dataclass(frozen=True)
class Recipe:
    """What a training run learns with: PPO's hyperparameters, the schedules and the selection.

    ``episodes``: budget of completed training episodes (in total, when resuming).
    ``episodes_per_batch``: whole episodes per PPO update (the study's batch of 25).
    ``gamma`` (discount per control cycle, in (0, 1]), ``learning_rate`` [per step], ``ent_coef``,
    ``net_arch`` (actor and critic layer widths, tanh), ``n_epochs``, ``minibatch_size``
    [transitions], ``log_std_init`` (initial log standard deviation of the Gaussian in action
    units): PPO's hyperparameters.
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
    run's evaluation seeds [updates]. ``keep_best``: also evaluate the policy before the first
    update and keep the one with the lowest mean TTS there as ``best.zip`` (model selection on
    validation seeds, e.g. so that a noisy fine-tuning on micro cannot end worse than where it started).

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
            _check_int(name, getattr(self, name))
        _check_int("critic_warmup_updates", self.critic_warmup_updates, minimum=0)
        gamma = self.gamma
        if not (_is_number(gamma) and 0 < gamma <= 1):
            raise _refuse("gamma", lambda n: f"{n('gamma')} must be a number in (0, 1]; got {gamma!r}")
        rate = self.learning_rate
        if not (_is_number(rate) and rate > 0):
            raise _refuse("learning_rate", lambda n: f"{n('learning_rate')} must be a number > 0; got {rate!r}")
        if not (_is_number(self.ent_coef) and self.ent_coef >= 0):
            raise _refuse("ent_coef", lambda n: f"{n('ent_coef')} must be a number >= 0; got {self.ent_coef!r}")
        for name in ("log_std_init", "log_std_final", "fine_tune_log_std"):
            value = getattr(self, name)
            if (value is not None or name == "log_std_init") and not _is_number(value):
                raise _refuse(name, lambda n, name=name, v=value: f"{n(name)} must be a finite number; got {v!r}")
        final = self.learning_rate_final
        if final is not None and not (_is_number(final) and 0 < final <= rate):
            raise _refuse(
                "learning_rate_final",
                lambda n: f"{n('learning_rate_final')} must be None or in (0, learning_rate={rate}]; got {final!r}",
            )
        _check_bool("privileged_critic", self.privileged_critic)
        _check_bool("keep_best", self.keep_best)
        arch = self.net_arch
        if (
            not isinstance(arch, (tuple, list))
            or not arch
            or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in arch)
        ):
            raise _refuse(
                "net_arch", lambda n: f"{n('net_arch')} must be a non-empty tuple of widths >= 1; got {arch!r}"
            )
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


#: Ours (see :mod:`perimeter_dual.rl.training`): a privileged critic, annealed noise and learning rate, 2,400 episodes.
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


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One training run, every option in one place (see :mod:`perimeter_dual.rl.training`).

    ``out_dir``: the run's folder (policy, checkpoint, evaluations, ``train_config.json``; a
    folder belongs to one config, see :data:`BUDGET_FIELDS`). ``plant``: a registered plant
    (:func:`~perimeter_dual.rl.plants.training_plants`). ``state``: "1d", "2d" or "6d".
    ``scenario``: the scenario trained on. ``recipe``: PPO's hyperparameters and the episode
    budget (:class:`Recipe`). ``calibration``: the macro plant's calibration: a file, "shipped"
    or "placeholder"; None: the default (the shipped calibration where it fits the network);
    the SUMO plants ignore it. ``init_policy``: a saved policy to start from (fine-tuning; same
    state design and action design); its scales and normaliser statistics seed this run's.
    ``seed``: seed of PPO and of the replication-seed draws. ``training_seeds``: the pool of
    replication seeds (None: any seed). ``eval_seeds``: deterministic evaluation during training
    every ``recipe.eval_every_updates`` updates on the training plant; use seeds that the final
    evaluation does not. ``n_envs``: parallel envs (None: ``episodes_per_batch`` with the batch
    VecEnv, 2 otherwise). ``rollout_cycles_per_env`` [control cycles per env and update] (None:
    sized so that one update sees about ``episodes_per_batch`` episodes of half the episode cap).
    ``vectorisation``: "auto" (batch on macro, subprocess on SUMO), "batch", "subprocess",
    "ray" (each env a Ray actor on the cluster at ``ray_address``; None: a local Ray) or
    "serial". ``resume``: continue from ``out_dir/checkpoint.zip`` when it exists.
    ``stop_after_episodes``: run in pieces: stop at the first update after this many episodes
    in total [episodes], checkpoint and save the partial policy. ``checkpoint_every_updates``:
    how often the checkpoint is written [updates]. ``tensorboard``, ``progress_bar``: logs and
    the bar. ``torch_threads``: torch's thread count for the run (None leaves it as it is).
    ``randomise`` (macro, batched): what each training episode draws
    (:class:`~perimeter_dual.rl.randomise.Randomisation`). ``action``: one of
    :data:`~perimeter_dual.rl.spaces.ACTIONS`; ``residual_veh_h``: the reach of a pi-residual
    action [veh/h per gate] (None: ``PI_RESIDUAL_VEH_H``).

    Derived values are properties (:attr:`resolved_vectorisation`, :attr:`resolved_n_envs`,
    :attr:`resolved_rollout_cycles_per_env`); variants by :meth:`replace`.
    """

    out_dir: Path
    plant: str = "macro"
    state: str = "6d"
    scenario: Scenario = DEFAULT_SCENARIO
    recipe: Recipe = DEFAULT_RECIPE
    calibration: str | Path | None = None
    init_policy: Path | None = None
    seed: int = 1
    training_seeds: tuple[int, ...] | None = field(default=tuple(DEFAULT_TRAINING_SEEDS))
    eval_seeds: tuple[int, ...] = ()
    n_envs: int | None = None
    rollout_cycles_per_env: int | None = None
    vectorisation: str = "auto"
    ray_address: str | None = None
    resume: bool = True
    stop_after_episodes: int | None = None
    checkpoint_every_updates: int = 1
    tensorboard: bool = True
    progress_bar: bool = True
    torch_threads: int | None = 1
    randomise: str = "none"
    action: str = "homogeneous"
    residual_veh_h: float | None = None

    def __post_init__(self) -> None:
        self._normalise()
        _check_choice("plant", self.plant, training_plants())
        _check_choice("state", self.state, state_design_names())
        _check_choice("action", self.action, ACTIONS)
        _check_choice("randomise", self.randomise, RANDOMISE)
        _check_choice("vectorisation", self.vectorisation, VECTORISATIONS)
        if not isinstance(self.scenario, Scenario):
            raise _refuse("scenario", lambda n: f"{n('scenario')} must be a Scenario; got {self.scenario!r}")
        if not isinstance(self.recipe, Recipe):
            raise _refuse("recipe", lambda n: f"{n('recipe')} must be a Recipe; got {self.recipe!r}")
        _check_int("seed", self.seed, minimum=0)
        _check_int("checkpoint_every_updates", self.checkpoint_every_updates)
        for name in ("n_envs", "rollout_cycles_per_env", "stop_after_episodes", "torch_threads"):
            if getattr(self, name) is not None:
                _check_int(name, getattr(self, name))
        for name in ("resume", "tensorboard", "progress_bar"):
            _check_bool(name, getattr(self, name))
        if self.ray_address is not None and not isinstance(self.ray_address, str):
            raise _refuse("ray_address", lambda n: f"{n('ray_address')} must be a string; got {self.ray_address!r}")
        self._check_pairs()
        self._check_residual()
        self._check_site()
        self._check_init_policy()
        self._check_budget()

    def _normalise(self) -> None:
        """Paths as Paths, seed pools as tuples of ints (refused in one line when they are not)."""
        set_ = object.__setattr__
        if not isinstance(self.out_dir, (str, Path)):
            raise _refuse("out_dir", lambda n: f"{n('out_dir')} must be a folder's path; got {self.out_dir!r}")
        set_(self, "out_dir", Path(self.out_dir))
        if self.init_policy is not None:
            if not isinstance(self.init_policy, (str, Path)):
                raise _refuse(
                    "init_policy", lambda n: f"{n('init_policy')} must be a file's path; got {self.init_policy!r}"
                )
            set_(self, "init_policy", Path(self.init_policy))
        pool = self.training_seeds
        set_(self, "training_seeds", None if pool is None else _seeds("training_seeds", pool))
        evaluated = self.eval_seeds
        empty = evaluated is None or (isinstance(evaluated, (tuple, list, range)) and len(evaluated) == 0)
        set_(self, "eval_seeds", () if empty else _seeds("eval_seeds", evaluated))

    def _check_pairs(self) -> None:
        """Options that need another option."""
        if self.recipe.keep_best and not self.eval_seeds:
            raise _refuse(
                "eval_seeds", lambda n: f"keep_best selects by the evaluations on {n('eval_seeds')}: name them"
            )
        v = self.vectorisation
        if self.ray_address is not None and v != "ray":
            raise _refuse(
                "ray_address",
                lambda n: f"{n('ray_address')} needs {n('vectorisation=ray')}; got {n('vectorisation')} {v!r}",
            )
        if v == "batch" and self.plant != "macro":
            raise _refuse(
                "vectorisation",
                lambda n: f"{n('vectorisation')} 'batch' needs a batch plant: only 'macro' has one; got {self.plant!r}",
            )
        if self.randomise != "none" and self.resolved_vectorisation != "batch":
            raise _refuse(
                "randomise",
                lambda n: (
                    f"{n('randomise')} draws per episode on the macro plant: use {n('the batched macro plant')}; "
                    f"got {n('randomise')} {self.randomise!r} with plant {self.plant!r}, "
                    f"vectorisation {self.resolved_vectorisation!r}"
                ),
            )

    def _check_site(self) -> None:
        """On an imported site: a state and an action that mean the same there (no OD demand
        profile: not the 6D design; one rate for every gate, each times its weight), no randomisation."""
        if not isinstance(self.scenario.site, ImportedSite):
            return
        name = self.scenario.site.name
        if getattr(state_design(self.state), "reads_od_demand", False):
            raise _refuse(
                "state",
                lambda n: (
                    f"{n('state')} {self.state} reads the grid's OD demand profile; on imported site {name!r}: 1d or 2d"
                ),
            )
        if self.action != "homogeneous":
            raise _refuse(
                "action",
                lambda n: f"{n('action')} {self.action!r} does not run on imported site {name!r} yet: homogeneous",
            )
        if self.randomise != "none":
            raise _refuse(
                "randomise",
                lambda n: (
                    f"{n('randomise')} draws the grid's demand or a calibration's ensemble: "
                    f"none on imported site {name!r}"
                ),
            )

    def _check_residual(self) -> None:
        """``residual_veh_h`` belongs to a pi-residual action and is a finite number > 0."""
        reach = self.residual_veh_h
        if reach is None:
            return
        if self.action not in PI_RESIDUAL_ACTIONS:
            raise _refuse(
                "residual_veh_h",
                lambda n: (
                    f"{n('residual_veh_h')} is the reach of a {n('a pi-residual action')}; "
                    f"{n('action')} is {self.action!r}"
                ),
            )
        if not (_is_number(reach) and reach > 0):
            raise _refuse(
                "residual_veh_h",
                lambda n: f"{n('residual_veh_h')} must be a finite number > 0 [veh/h per gate]; got {reach!r}",
            )

    def _check_init_policy(self) -> None:
        """The initial policy is a policy file of this run's state and action designs."""
        path = self.init_policy
        if path is None:
            return
        if not path.is_file():
            raise _refuse("init_policy", lambda n: f"{n('init_policy')} {path}: no such file")
        source = read_metadata(path)
        if source.state != self.state:
            raise _refuse(
                "init_policy",
                lambda n: f"{n('init_policy')} {path} has state {source.state!r}; {n('state')} is {self.state!r}",
            )
        kind = "homogeneous" if source.action is None else source.action.kind
        if kind != self.action:
            raise _refuse(
                "init_policy",
                lambda n: f"{n('init_policy')} {path} has action {kind!r}; {n('action')} is {self.action!r}",
            )
        try:
            check_policy_site(path, self.scenario)
        except ValueError as exc:
            reason = str(exc).removeprefix("--policy ")
            raise _refuse("init_policy", lambda n: f"{n('init_policy')} {reason}") from None

    def _check_budget(self) -> None:
        """One PPO update must fit in the budget: the rollout of every env (n_envs x
        rollout_cycles_per_env transitions) is at most the budget's episodes of half the episode
        cap (the length the default rollout is sized by), or the budget stops before it trains."""
        per_episode = math.ceil(self.scenario.n_control_cycles / 2)
        update = self.resolved_n_envs * self.resolved_rollout_cycles_per_env
        needed = max(1, update // per_episode)
        episodes = self.recipe.episodes
        if episodes < needed:
            raise _refuse(
                "episodes",
                lambda n: (
                    f"{n('episodes')} {episodes} is too small for one PPO update: it collects "
                    f"{self.resolved_n_envs} envs x {self.resolved_rollout_cycles_per_env} cycles = {update} "
                    f"transitions, {needed} episodes of {per_episode} cycles; allowed: {n('episodes')} >= {needed}"
                ),
            )

    # -- derived values -----------------------------------------------------------------------
    @property
    def resolved_vectorisation(self) -> str:
        """The vectorisation used: "auto" is "batch" on macro and "subprocess" on the SUMO plants."""
        if self.vectorisation != "auto":
            return self.vectorisation
        return "batch" if self.plant == "macro" else "subprocess"

    @property
    def resolved_n_envs(self) -> int:
        if self.n_envs is not None:
            return self.n_envs
        return self.recipe.episodes_per_batch if self.resolved_vectorisation == "batch" else 2

    @property
    def resolved_rollout_cycles_per_env(self) -> int:
        """Cycles per env and update: one update sees about ``episodes_per_batch`` episodes of half the cap."""
        if self.rollout_cycles_per_env is not None:
            return self.rollout_cycles_per_env
        half = math.ceil(self.scenario.n_control_cycles / 2)
        return math.ceil(self.recipe.episodes_per_batch * half / self.resolved_n_envs)

    @property
    def episodes_until(self) -> int:
        """The episode count this call trains to: the budget, or the stop before it."""
        stop, budget = self.stop_after_episodes, self.recipe.episodes
        return budget if stop is None else min(budget, stop)

    def replace(self, **changes: Any) -> TrainConfig:
        """A variant (validated); unknown fields are refused."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig field(s) {unknown}; allowed: {sorted(known)}")
        return replace(self, **changes)

    def record(self) -> dict[str, Any]:
        """The config as JSON (``train_config.json``): derived values resolved, the scenario by its
        fingerprint, the recipe's fields flat beside the run's (a recipe field and a run field never
        share a name)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "recipe":
                out.update({k: list(v) if isinstance(v, tuple) else v for k, v in asdict(value).items()})
            elif f.name == "scenario":
                out["scenario"] = value.fingerprint()  # by content: canonical values, as the store keys it
            elif isinstance(value, Path):
                out[f.name] = str(value)
            elif isinstance(value, tuple):
                out[f.name] = _seed_pool(value)
            else:
                out[f.name] = value
        out["training_seeds"] = None if self.training_seeds is None else _seed_pool(self.training_seeds)
        out.update(
            vectorisation=env_kind(self.resolved_vectorisation),
            n_envs=self.resolved_n_envs,
            rollout_cycles_per_env=self.resolved_rollout_cycles_per_env,
        )
        return out


def _seed_pool(seeds: tuple[int, ...]) -> list[int] | dict[str, int]:
    """A seed tuple as JSON: a contiguous range as its ends (1,000 training seeds in one line)."""
    if len(seeds) > 3 and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
        return {"first": seeds[0], "last": seeds[-1]}
    return list(seeds)


def env_kind(vectorisation: str) -> str:
    """Vectorisations that give the same trajectories are one kind (SUMO envs in worker processes or Ray actors)."""
    return "workers" if vectorisation in ("subprocess", "ray") else vectorisation


def config_differences(stored: Mapping[str, Any], asked: Mapping[str, Any]) -> list[str]:
    """``field stored -> asked`` for each field (other than :data:`BUDGET_FIELDS`) that differs."""
    names = sorted((set(stored) | set(asked)) - set(BUDGET_FIELDS))
    return [f"{k} {stored.get(k)!r} -> {asked.get(k)!r}" for k in names if stored.get(k) != asked.get(k)]
