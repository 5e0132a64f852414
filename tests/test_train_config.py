"""TrainConfig: every training option declared and validated once; the CLI sets it by flag."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

from perimeter_dual.cli import build_parser
from perimeter_dual.core import Scenario
from perimeter_dual.rl.config import DEFAULT_RECIPE, Recipe, TrainConfig, TrainConfigError

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, endogenous_trips=2500.0, exogenous_trips=1500.0)
RECIPE = DEFAULT_RECIPE.replace(episodes_per_batch=4, net_arch=(16, 16), n_epochs=2, minibatch_size=32)
#: TrainConfig fields the train command sets otherwise (scenario and calibration flags, --executor)
#: or leaves to the API; any other field needs a flag whose dest is its name.
NOT_FLAGS = {
    "scenario",
    "recipe",
    "calibration",
    "vectorisation",
    "training_seeds",
    "rollout_cycles_per_env",
    "resume",
    "checkpoint_every_updates",
    "tensorboard",
    "torch_threads",
}


def test_every_training_option_is_a_field_and_its_flag() -> None:
    train_parser = build_parser()._subparsers._group_actions[0].choices["train"]  # type: ignore[union-attr]
    dests = {a.dest for a in train_parser._actions}
    missing = {f.name for f in fields(TrainConfig)} - NOT_FLAGS - dests
    assert not missing, f"TrainConfig fields without a train flag (dest = the field): {sorted(missing)}"
    assert {"episodes", "gamma"} <= dests & {f.name for f in fields(Recipe)}


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"seed": True}, "seed must be an integer >= 0; got True"),
        ({"n_envs": 2.0}, "n_envs must be an integer >= 1; got 2.0"),
        ({"progress_bar": 1}, "progress_bar must be True or False; got 1"),
        ({"plant": "mezzo"}, "plant must be one of"),
        ({"eval_seeds": (1, -2)}, "eval_seeds must be a non-empty sequence of integers >= 0"),
        ({"recipe": RECIPE.replace(keep_best=True)}, "keep_best selects by the evaluations on eval_seeds"),
        ({"stop_after_episodes": 0}, "stop_after_episodes must be an integer >= 1; got 0"),
    ],
)
def test_a_config_is_validated_once_in_one_line(tmp_path: Path, changes: dict, needle: str) -> None:
    with pytest.raises(TrainConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        TrainConfig(out_dir=tmp_path, scenario=SMALL, **changes)


def test_a_recipe_refuses_a_bool_for_a_number() -> None:
    with pytest.raises(TrainConfigError, match="gamma must be a number in"):
        RECIPE.replace(gamma=True)
