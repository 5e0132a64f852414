"""`train`: PPO on a plant, the parsed options turned into one TrainConfig."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perimeter_dual.cli.options import (
    EXIT_INCOMPLETE,
    EXIT_OK,
    add_scenario_options,
    calibration_from,
    folder_to_write,
    positive_float,
    registry_names,
    scenario_from,
    seed_number,
    worker_count,
)

if TYPE_CHECKING:
    pass

#: train's pi-residual action designs (rl.spaces.PI_RESIDUAL_ACTIONS, named here so the CLI starts
#: without importing torch; a test keeps the two equal).
PI_RESIDUAL_ACTIONS = ("pi-residual", "pi-residual-homogeneous")


def add_train(sub: Any) -> None:
    tr = sub.add_parser(
        "train",
        help="train PPO (stable-baselines3) on a plant (macro: the calibrated model by default); saves DIR/policy.zip",
    )
    tr.add_argument("--plant", choices=registry_names("plant"), default="macro")
    tr.add_argument(
        "--state",
        choices=registry_names("state"),
        default=None,
        help="state design of the study (default 6d; on an imported site, which has no OD demand profile, 2d)",
    )
    tr.add_argument(
        "--episodes", type=int, default=None, help="training episodes in total (default: 2400, twice the study's 1200)"
    )
    tr.add_argument(
        "--init",
        dest="init_policy",
        type=Path,
        default=None,
        help="fine-tune a saved policy (transfer; e.g. a macro policy on --plant micro) with the fine-tuning "
        "recipe: 24 episodes by default in batches of 4 (--plant meso: 240 in batches of 8), the best policy "
        "on --eval-seeds kept as DIR/best.zip",
    )
    tr.add_argument(
        "--stop-after",
        dest="stop_after_episodes",
        type=int,
        default=None,
        metavar="N",
        help="run in pieces: stop at the first update after N episodes in total and save the partial policy; "
        "the same command again (with a larger N, or without it) goes on to --episodes; an N whose stop the "
        "folder has trained past is refused",
    )
    tr.add_argument(
        "--eval-seeds",
        type=seed_number,
        nargs="+",
        default=None,
        help="validation seeds evaluated during training (with --init: default 4 5 6, the best policy is kept)",
    )
    tr.add_argument(
        "--out", dest="out_dir", type=Path, required=True, help="output folder (checkpoints, logs, policy.zip)"
    )
    tr.add_argument("--seed", type=seed_number, default=1, help="seed of PPO and of the training replications")
    tr.add_argument(
        "--gamma",
        type=positive_float("--gamma"),
        default=None,
        help="discount (default 0.9; the study: 0.95, 0.9, 0.85)",
    )
    _add_train_designs(tr)
    tr.add_argument(
        "--envs",
        dest="n_envs",
        type=worker_count,
        default=None,
        help="parallel envs (default: 2 SUMO worker processes or Ray actors; on macro the batch of 25)",
    )
    tr.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: SUMO envs in worker processes (macro: one batched plant); ray: each env a Ray actor that "
        "owns one SUMO process (a dead or hung worker is replaced and its episode replayed)",
    )
    tr.add_argument(
        "--address", dest="ray_address", default=None, help="with --executor ray: the cluster (default: a local Ray)"
    )
    tr.add_argument("--no-progress", dest="progress_bar", action="store_false", help="no progress bar")
    add_scenario_options(tr)


def _add_train_designs(tr: Any) -> None:
    """train's choices of what a policy is trained across and what its actions set."""
    tr.add_argument(
        "--randomise",
        choices=("none", "calibration", "demand", "both"),
        default="none",
        help="macro: what each training episode draws: a member of the calibration's ensemble, a demand "
        "(factor 0.8..1.2 of --demand-scale, peakedness 1..3), or both (default none)",
    )
    tr.add_argument(
        "--action",
        choices=registry_names("action"),
        default="homogeneous",
        help="one rate for every meter (the study's); one rate whose total is split over the gates by "
        "queue balancing; one per class of gates of equal demand share (see --feeder-skew); one per gate; "
        "a correction of PI's rate (up to +-100 veh/h per gate, --residual-reach), split by queue balancing "
        "as pi-balanced; the same correction with every gate at the corrected rate (a = 0 is PI)",
    )
    tr.add_argument(
        "--residual-reach",
        dest="residual_veh_h",
        type=positive_float("--residual-reach"),
        default=None,
        metavar="VEH_H",
        help="pi-residual actions: how far a = +-1 moves PI's rate [veh/h per gate] (default 100); a smaller "
        "reach keeps the policy near PI",
    )


#: How train's errors name what is not one flag (the flags themselves are read from the parser).
_TRAIN_PHRASES = {
    "vectorisation": "--executor",
    "vectorisation=ray": "--executor ray",
    "the batched macro plant": "--plant macro",
    "a pi-residual action": f"new {' or '.join(PI_RESIDUAL_ACTIONS)} policy (--action)",
}


def _train_flags() -> dict[str, str]:
    """The flag of each TrainConfig (or Recipe) field the train command sets, by the field's name
    (each flag's ``dest`` is its field), for TrainConfigError.render."""
    sub = argparse.ArgumentParser(prog="perimeter-dual").add_subparsers()
    add_train(sub)
    train_parser = sub.choices["train"]
    flags = {a.dest: a.option_strings[0] for a in train_parser._actions if a.option_strings}
    return {**flags, **_TRAIN_PHRASES}


def _train_config(args: argparse.Namespace) -> Any:
    """The parsed train options as a TrainConfig, which validates them. Every flag whose ``dest``
    is a field of TrainConfig or of its Recipe goes there as given (a new training option is a
    field and its flag, nothing here); with --init the fine-tuning recipe and validation seeds
    are the defaults; --executor names the vectorisation."""
    from dataclasses import fields

    from perimeter_dual.rl.training import (
        DEFAULT_RECIPE,
        MESO_FINE_TUNING,
        MICRO_FINE_TUNING,
        VALIDATION_SEEDS,
        Recipe,
        TrainConfig,
    )

    given = {k: v for k, v in vars(args).items() if v is not None}
    special = {"out_dir", "scenario", "recipe", "calibration", "vectorisation", "eval_seeds"}
    options = {k: v for k, v in given.items() if k in {f.name for f in fields(TrainConfig)} - special}
    fine_tuning = args.init_policy is not None
    base = DEFAULT_RECIPE if not fine_tuning else (MESO_FINE_TUNING if args.plant == "meso" else MICRO_FINE_TUNING)
    recipe = base.replace(**{k: v for k, v in given.items() if k in {f.name for f in fields(Recipe)}})
    scenario = scenario_from(args)
    if args.state is None:
        options["state"] = "2d" if args.site is not None else "6d"
    eval_seeds = args.eval_seeds if args.eval_seeds is not None else (VALIDATION_SEEDS if fine_tuning else ())
    return TrainConfig(
        **options,
        out_dir=folder_to_write(args.out_dir),  # the trainer makes it once the config holds
        scenario=scenario,
        recipe=recipe,
        calibration=calibration_from(args, scenario),
        vectorisation="ray" if args.executor == "ray" else "auto",
        eval_seeds=tuple(eval_seeds),
    )


def train(args: argparse.Namespace) -> int:
    from perimeter_dual.rl.training import TrainConfigError, Trainer

    try:
        result = Trainer(_train_config(args)).train()
    except TrainConfigError as exc:
        raise ValueError(exc.render(_train_flags())) from None
    print(
        f"policy: {result.policy_path} ({result.episodes} episodes, {result.updates} updates, "
        f"{result.wall_s_total:.0f} s of training)"
    )
    if not result.complete:
        print(
            f"partial: {result.episodes} of {result.budget_episodes} episodes; the same command again goes on "
            "(with a larger --stop-after, or without it to finish)"
        )
    if result.updates == 0:
        print(
            f"perimeter-dual: train made no PPO update: its {result.episodes} episodes ended before the first "
            "rollout filled (this plant's episodes are shorter than the budget assumes); the policy saved is the "
            "initial one: raise --episodes",
            file=sys.stderr,
        )
    if result.best_evaluation is not None:
        best = result.best_evaluation
        print(
            f"best on seeds {best['seeds']}: {result.best_policy_path} (after {best['episodes']} episodes, "
            f"mean TTS {best['mean_tts_h']:.1f} h)"
        )
    return EXIT_INCOMPLETE if result.updates == 0 else EXIT_OK
