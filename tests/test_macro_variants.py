"""One region model and one demand per episode of a macro batch (training across an ensemble)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from macro import BatchMacroPlant, MacroOptions, MacroPlant, default_region_model
from macro.calibration_file import resolve
from macro.ntm import StackedRegionModel
from macro.plant import EpisodeVariant
from perimeter_dual.controllers import FixedRate
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_batch_episodes, run_episode

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)


def _alone(scenario, model, seed, options=None):
    return run_episode(MacroPlant(scenario, model, options), FixedRate(150.0), seed).summary


def _batch(scenario, model, seeds, variants, options=None):
    plant = BatchMacroPlant(scenario, model, options)
    controller = FixedRate(150.0)
    controller.reset(scenario)
    obs = plant.reset(seeds, variants)
    first_demand = obs.future_demand_veh.copy()
    while not np.all(obs.done | obs.truncated):
        obs = plant.step(controller.act(obs))
    return plant.summaries(), first_demand


def test_variants_of_the_plants_own_model_and_demand_change_nothing():
    model = default_region_model()
    plain = run_batch_episodes(BatchMacroPlant(SMALL, model), FixedRate(150.0), [1, 2])
    same, _ = _batch(SMALL, model, [1, 2], [EpisodeVariant(), EpisodeVariant(model=model)])
    assert [s.tts_h for s in same] == [s.tts_h for s in plain]


def test_each_episode_runs_its_own_region_model():
    placeholder = default_region_model()
    shipped = resolve("shipped", Scenario()).model
    scenario = SMALL
    variants = [EpisodeVariant(shipped), EpisodeVariant(), EpisodeVariant(shipped)]
    summaries, _ = _batch(scenario, placeholder, [1, 1, 2], variants)
    expected = [_alone(scenario, shipped, 1), _alone(scenario, placeholder, 1), _alone(scenario, shipped, 2)]
    for got, want in zip(summaries, expected, strict=True):
        # G(N) tabulated on a 1-veh grid: equal to well within a vehicle-hour
        assert got.tts_h == pytest.approx(want.tts_h, rel=1e-4)
        assert got.trips_completed == pytest.approx(want.trips_completed, rel=1e-6)


def test_each_episode_draws_its_own_demand():
    heavier = replace(SMALL, demand_scale=0.6)
    peaked = replace(SMALL, peakedness=3.0)
    variants = [EpisodeVariant(demand_scale=0.6), EpisodeVariant(peakedness=3.0)]
    for options in (None, MacroOptions(demand="expected")):
        summaries, demand = _batch(SMALL, None, [4, 4], variants, options)
        assert summaries[0].tts_h == _alone(heavier, None, 4, options).tts_h
        assert summaries[1].tts_h == _alone(peaked, None, 4, options).tts_h
        assert demand[0] == pytest.approx(MacroPlant(heavier, None, options).reset(4).future_demand_veh)
        assert not np.allclose(demand[0], demand[1])


def test_bad_variants_are_refused():
    plant = BatchMacroPlant(SMALL)
    with pytest.raises(ValueError, match="one per seed"):
        plant.reset([1, 2], [EpisodeVariant()])
    with pytest.raises(ValueError, match="demand_scale"):
        plant.reset([1], [EpisodeVariant(demand_scale=-1.0)])
    with pytest.raises(ValueError, match="at least one"):
        StackedRegionModel([])


def test_inner_origins_may_have_their_own_receiving_fraction():
    shared = default_region_model()
    separate = replace(shared, inner_receiving_onset_veh=200.0, inner_jam_accumulation_veh=600.0)
    assert shared.receiving_structure == "shared" and separate.receiving_structure == "inner-separate"
    assert "inner_receiving_onset_veh" not in shared.to_dict()
    assert type(shared).from_dict(separate.to_dict()) == separate
    assert separate.inner_receiving_fraction(400.0) == pytest.approx(0.5)
    assert separate.receiving_fraction(400.0) == shared.receiving_fraction(400.0) == 1.0
    # inner trips wait longer to be inserted once the region holds a few hundred vehicles
    a, b = _alone(SMALL, shared, 1), _alone(SMALL, separate, 1)
    assert b.tts_outside_h > a.tts_outside_h
    # a batch mixing both structures runs each episode as it runs alone
    summaries, _ = _batch(SMALL, shared, [1, 1], [EpisodeVariant(), EpisodeVariant(separate)])
    assert summaries[1].tts_h == pytest.approx(b.tts_h, rel=1e-4)
    assert summaries[0].tts_h == pytest.approx(a.tts_h, rel=1e-4)
    with pytest.raises(ValueError, match="go together"):
        replace(shared, inner_receiving_onset_veh=200.0)
    with pytest.raises(ValueError, match="inner_receiving_onset_veh < inner_jam"):
        replace(shared, inner_receiving_onset_veh=700.0, inner_jam_accumulation_veh=600.0)
