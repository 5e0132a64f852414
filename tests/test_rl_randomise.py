"""Training across the calibration's ensemble and across demands (domain randomisation on macro)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

from macro.calibration_file import SHIPPED_CALIBRATION, resolve
from perimeter_dual.cli import main
from perimeter_dual.core import Scenario
from perimeter_dual.rl import read_metadata, train
from perimeter_dual.rl.plants import batch_macro_plant_factory
from perimeter_dual.rl.randomise import Randomisation
from perimeter_dual.rl.training import DEFAULT_RECIPE
from perimeter_dual.rl.vec_env import BatchPlantVecEnv

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, endogenous_trips=2500.0, exogenous_trips=1500.0)


def _calibration_with_ensemble(tmp_path: Path) -> Path:
    """The shipped calibration with a two-member ensemble (its own model and one with less receiving capacity)."""
    doc = json.loads(SHIPPED_CALIBRATION.read_text())
    model = resolve("shipped", Scenario()).model
    other = replace(model, entry_capacity_veh_h=0.8 * model.entry_capacity_veh_h)
    doc["format_version"] = 2
    doc["ensemble"] = [{"region_model": m.to_dict()} for m in (model, other)]
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(doc))
    return path


def test_draws_are_reproducible_and_within_their_ranges():
    models = ("a", "b", "c")
    both = Randomisation("both", models)
    first = both.draw(np.random.default_rng(3), 50, SMALL)
    again = both.draw(np.random.default_rng(3), 50, SMALL)
    assert first == again
    assert {v.model for v in first} == set(models)
    scales = np.array([v.demand_scale for v in first]) / SMALL.demand_scale
    assert scales.min() >= 0.8 and scales.max() <= 1.2 and scales.std() > 0.05
    assert all(1.0 <= v.peakedness <= 3.0 for v in first)
    assert Randomisation("none").draw(np.random.default_rng(3), 4, SMALL) is None
    assert {v.demand_scale for v in Randomisation("calibration", models).draw(np.random.default_rng(1), 8, SMALL)} == {
        None
    }
    with pytest.raises(ValueError, match="holds none"):
        Randomisation("calibration")
    with pytest.raises(ValueError, match="randomise must be one of"):
        Randomisation("weather")


def test_the_batched_env_gives_each_new_episode_its_draw():
    factory = batch_macro_plant_factory(SMALL, "placeholder")
    plain = BatchPlantVecEnv(factory, 4, seed=0).reset_with_seeds([5, 5, 5, 5])
    assert np.all(plain == plain[0])
    varied = BatchPlantVecEnv(factory, 4, seed=0, draw_variants=Randomisation("demand").draw)
    states = varied.reset_with_seeds([5, 5, 5, 5])  # same trips seed, each its own demand
    assert len({tuple(row) for row in states.round(6)}) == 4


def test_training_across_the_ensemble_records_what_it_drew(tmp_path):
    calibration = _calibration_with_ensemble(tmp_path)
    recipe = DEFAULT_RECIPE.replace(episodes=8, episodes_per_batch=4, net_arch=(16, 16), n_epochs=2, minibatch_size=32)
    common = {
        "scenario": SMALL,
        "recipe": recipe,
        "n_envs": 4,
        "rollout_cycles_per_env": 16,
        "training_seeds": range(1001, 1050),
        "progress_bar": False,
        "tensorboard": False,
        "calibration": calibration,
    }
    result = train(out_dir=tmp_path / "both", randomise="both", **common)
    record = read_metadata(result.policy_path).training["randomise"]
    assert record == {
        "kind": "both",
        "ensemble_members": 2,
        "demand_factor_range": [0.8, 1.2],
        "peakedness_range": [1.0, 3.0],
    }
    with pytest.raises(ValueError, match="randomise"):  # a resume must train across the same draws
        train(out_dir=tmp_path / "both", randomise="none", **{**common, "recipe": recipe.replace(episodes=12)})
    with pytest.raises(ValueError, match="holds no ensemble"):
        train(out_dir=tmp_path / "none", randomise="calibration", **{**common, "calibration": "placeholder"})
    with pytest.raises(ValueError, match="batched macro plant"):
        train(out_dir=tmp_path / "sub", randomise="demand", vectorisation="serial", **common)


def test_cli_randomise_is_for_macro_training(capsys, tmp_path):
    argv = ["train", "--plant", "micro", "--randomise", "demand", "--out", str(tmp_path)]
    assert main(argv) == 2
    assert "--randomise draws per episode on the macro plant" in capsys.readouterr().err
