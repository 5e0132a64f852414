"""A PPO state design added in one call (``register_state_design``): the trainer trains on it,
the saved policy runs on it, and the study's designs go through the same objects."""

from __future__ import annotations

import numpy as np
import pytest

from perimeter_dual.core import Scenario
from perimeter_dual.core.registry import REGISTRY, build_plant, register_state_design
from perimeter_dual.core.runner import run_episode
from perimeter_dual.rl import PPOController, read_metadata, state_vector, train
from perimeter_dual.rl.config import TrainConfigError
from perimeter_dual.rl.spaces import ObservationScales
from perimeter_dual.rl.state_designs import BUILTIN_STATE_DESIGNS, StudyState, state_design
from perimeter_dual.rl.training import DEFAULT_RECIPE

SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, endogenous_trips=2500.0, exogenous_trips=1500.0)
#: One PPO update of 4 short macro episodes.
ONE_UPDATE = DEFAULT_RECIPE.replace(
    episodes=4, episodes_per_batch=4, net_arch=(16, 16), n_epochs=2, minibatch_size=32
)  # fmt: skip


class WithThroughput:
    """A toy design: D_p, D_f and the last cycle's completed trips (by the reward's scale); counts its calls."""

    dimension = 3

    def __init__(self) -> None:
        self.calls = 0

    def features(self, observation, scales):
        self.calls += 1
        columns = (
            np.asarray(observation.inner_density_veh_km, dtype=float) / scales.inner_density_veh_km,
            np.asarray(observation.feeder_density_veh_km, dtype=float) / scales.feeder_density_veh_km,
            np.asarray(observation.trips_completed_veh, dtype=float) / scales.reward_veh,
        )
        return np.stack(columns, axis=-1)


class WrongShape(WithThroughput):
    def features(self, observation, scales):
        return super().features(observation, scales)[..., :2]


@pytest.fixture
def throughput():
    design = WithThroughput()
    register_state_design("3d-throughput", design, summary="[D_p, D_f, completed trips]")
    yield design
    if "3d-throughput" in REGISTRY.names("state"):
        REGISTRY.unregister("state", "3d-throughput")


def test_a_state_design_registered_in_one_call_trains_and_its_policy_runs(tmp_path, throughput):
    result = train(
        out_dir=tmp_path / "run", recipe=ONE_UPDATE, scenario=SMALL, state="3d-throughput",
        n_envs=4, rollout_cycles_per_env=19, progress_bar=False, tensorboard=False,
    )  # fmt: skip
    assert result.updates == 1 and result.episodes == 4
    metadata = read_metadata(result.policy_path)
    assert metadata.state == "3d-throughput" and metadata.actor_dimension == 3
    trained_calls = throughput.calls
    assert trained_calls > 0, "the trainer read the registered design's features"

    controller = PPOController.from_file(result.policy_path)
    episode = run_episode(build_plant("macro", SMALL), controller, seed=1)
    assert episode.summary.status == "completed"
    assert throughput.calls > trained_calls, "the PPO controller read the registered design's features"

    REGISTRY.unregister("state", "3d-throughput")
    with pytest.raises(ValueError, match="3d-throughput"):
        PPOController.from_file(result.policy_path)


def test_the_study_designs_are_objects_read_through_the_same_path():
    assert REGISTRY.names("state") == tuple(BUILTIN_STATE_DESIGNS) == ("1d", "2d", "6d")
    assert [state_design(name).dimension for name in ("1d", "2d", "6d")] == [1, 2, 6]
    assert state_design("6d").reads_od_demand and not state_design("2d").reads_od_demand
    scales = ObservationScales.for_scenario(SMALL)
    observation = build_plant("macro", SMALL).reset(1)
    for name, design in BUILTIN_STATE_DESIGNS.items():
        expected = np.clip(design.features(observation, scales), 0.0, 1.0)
        np.testing.assert_array_equal(state_vector(observation, name, scales), expected.astype(np.float32))
    with pytest.raises(ValueError, match="1, 2 or 6"):
        StudyState(3)


def test_a_design_that_lacks_what_it_must_supply_is_refused(tmp_path):
    class NoFeatures:
        dimension = 2

    class NoDimension:
        def features(self, observation, scales):
            return np.zeros(1)

    with pytest.raises(ValueError, match="has no features"):
        register_state_design("broken", NoFeatures(), summary="none")
    with pytest.raises(ValueError, match="dimension must be an int >= 1"):
        register_state_design("broken", NoDimension(), summary="none")
    with pytest.raises(ValueError, match="needs its object"):
        register_state_design("broken", None, summary="none")
    assert "broken" not in REGISTRY.names("state")
    with pytest.raises(TrainConfigError, match="must be one of 1d, 2d, 6d"):
        train(out_dir=tmp_path / "run", recipe=ONE_UPDATE, scenario=SMALL, state="unregistered")

    register_state_design("wrong-shape", WrongShape(), summary="two variables for a dimension of three")
    try:
        observation = build_plant("macro", SMALL).reset(1)
        with pytest.raises(ValueError, match=r"features gave shape \(2,\), not \(3,\)"):
            state_vector(observation, "wrong-shape", ObservationScales.for_scenario(SMALL))
    finally:
        REGISTRY.unregister("state", "wrong-shape")


def test_a_design_named_by_its_entry_point_is_imported_on_first_use():
    register_state_design("by-name", "test_state_designs:BY_NAME", summary="imported on first use")
    try:
        assert state_design("by-name") is BY_NAME
    finally:
        REGISTRY.unregister("state", "by-name")


BY_NAME = WithThroughput()
