"""Issue 33, row 16: a policy file with bad numbers is refused where it is read.

A normaliser mean of NaN, a variance of -1, a bool or a string where a number belongs, or rate
bounds edited away from the training scenario's (the scenario the file records) are refused
with one line naming the file and the field, before torch sees a number.
"""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

import gymnasium as gym
from stable_baselines3 import PPO

from perimeter_dual.cli import main
from perimeter_dual.core import Scenario
from perimeter_dual.rl.policy_io import (
    METADATA_MEMBER,
    METADATA_SHA256,
    ObservationNormaliser,
    PolicyMetadata,
    metadata_sha256,
    read_metadata,
    save_policy,
)
from perimeter_dual.rl.spaces import ObservationScales


class _OneState(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    """A 1D policy file as training writes it (an untrained network: only its metadata matters)."""
    scenario = Scenario()
    model = PPO("MlpPolicy", _OneState(), n_steps=8, batch_size=8, policy_kwargs={"net_arch": [4]}, device="cpu")
    metadata = PolicyMetadata(
        state="1d",
        scales=ObservationScales(100.0, 100.0, (0.0, 10.0, 0.0, 10.0), 50.0),
        min_rate_veh_h=scenario.min_rate_veh_h,
        max_rate_veh_h=scenario.max_rate_veh_h,
        normaliser=ObservationNormaliser((0.1,), (0.01,), 100.0, 10.0, 1e-8),
        return_normaliser=(1.0, 2.0, 100.0),
        training={"plant": "macro", "scenario": scenario.to_dict(), "scenario_fingerprint": scenario.fingerprint()},
    )
    return save_policy(tmp_path_factory.mktemp("policy") / "policy.zip", model, metadata)


def _edited(policy, tmp_path, edit):
    """A copy of ``policy`` whose metadata member ``edit(doc)`` changed (by hand, as a user might)."""
    out = tmp_path / "edited.zip"
    with zipfile.ZipFile(policy) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == METADATA_MEMBER:
                doc = json.loads(data)
                edit(doc)
                data = json.dumps(doc).encode()
            dst.writestr(item, data)
    return out


def _put(path, value):
    def edit(doc):
        *parents, last = path
        node = doc
        for key in parents:
            node = node[key]
        node[last] = value

    return edit


def test_a_policy_as_written_reads_back(policy):
    metadata = read_metadata(policy)
    assert metadata.normaliser.var == (0.01,) and metadata.max_rate_veh_h == 300.0


@pytest.mark.parametrize(
    ("path", "value", "needle"),
    [
        (("normaliser", "mean", 0), math.nan, "normaliser.mean[0] is NaN; allowed: a finite number"),
        (("normaliser", "var", 0), -1.0, "normaliser.var[0] is -1.0; allowed: a finite number >= 0"),
        (("normaliser", "var", 0), True, "normaliser.var[0] is True"),
        (("normaliser", "count"), "100", "normaliser.count is '100'"),
        (("normaliser", "clip_obs"), 0.0, "normaliser.clip_obs is 0.0; allowed: a number > 0"),
        (("return_normaliser", 1), -2.0, "return_normaliser[1] is -2.0"),
        (("scales", "inner_density_veh_km"), math.inf, "scales.inner_density_veh_km is inf"),
        (("min_rate_veh_h",), 10.0, "min_rate_veh_h is 10.0; allowed: 50.0, training.scenario.min_rate_veh_h"),
        (("max_rate_veh_h",), 1000.0, "max_rate_veh_h is 1000.0; allowed: 300.0, training.scenario.max_rate_veh_h"),
        (("max_rate_veh_h",), math.nan, "max_rate_veh_h is NaN; allowed: a finite number"),
    ],
)
def test_a_bad_number_is_refused_naming_the_file_and_field(policy, tmp_path, path, value, needle):
    bad = _edited(policy, tmp_path, _put(path, value))
    with pytest.raises(ValueError) as info:
        read_metadata(bad)
    message = str(info.value)
    assert str(bad) in message and needle in message and "\n" not in message, message


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (_put(("format",), 3), "unsupported policy metadata format 3; expected one of (1, 2)"),
        (_put(("format",), True), "unsupported policy metadata format True"),
        (_put(("training", "episodes"), 99), "is not the one written (metadata_sha256 differs: edited by hand?)"),
        (_put(("training", "plant"), "micro"), "metadata_sha256 differs"),
        (lambda doc: doc.pop(METADATA_SHA256), "has no metadata_sha256, so it cannot be trusted"),
    ],
)
def test_an_unknown_format_or_an_edited_training_record_is_refused(policy, tmp_path, edit, needle):
    """The second probe, row 16: a format this package does not write, or metadata that is not
    what was saved (its fields still valid, so only its SHA-256 tells)."""
    bad = _edited(policy, tmp_path, edit)
    with pytest.raises(ValueError) as info:
        read_metadata(bad)
    message = str(info.value)
    assert str(bad) in message and needle in message and "\n" not in message, message


def test_a_policy_records_the_sha256_of_its_metadata(policy):
    with zipfile.ZipFile(policy) as archive:
        doc = json.loads(archive.read(METADATA_MEMBER))
    assert doc[METADATA_SHA256] == metadata_sha256(doc) and len(doc[METADATA_SHA256]) == 64


def test_bounds_edited_together_with_the_recorded_scenario_are_refused_by_its_fingerprint(policy, tmp_path):
    def edit(doc):
        doc["min_rate_veh_h"] = doc["training"]["scenario"]["min_rate_veh_h"] = 10.0

    with pytest.raises(
        ValueError, match=r"training\.scenario_fingerprint is '[0-9a-f]+'; allowed: '[0-9a-f]+', that of"
    ):
        read_metadata(_edited(policy, tmp_path, edit))


def test_the_cli_refuses_a_nan_normaliser_in_one_line(policy, tmp_path, capsys):
    bad = _edited(policy, tmp_path, _put(("normaliser", "mean", 0), math.nan))
    code = main(["evaluate", "--plant", "macro", "--controller", "ppo", "--policy", str(bad), "--seeds", "1"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and str(bad) in err and "normaliser.mean[0] is NaN" in err, err
