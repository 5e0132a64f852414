from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from macro import BatchMacroPlant, MacroOptions, MacroPlant, default_region_model
from perimeter_dual.controllers import FixedRate, NoControl, PIController, pi_gains_from_mfd
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)


def _conservation_error(plant: BatchMacroPlant) -> np.ndarray:
    return plant.generated - plant.completed - plant.remaining_veh


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.2, 2.0),
    r=st.floats(1.0, 3.0),
    substep=st.sampled_from([4.0, 8.0, 12.0, 24.0, 96.0]),
    unmetered=st.booleans(),
)
def test_vehicles_are_conserved_at_every_step(seed, scale, r, substep, unmetered):
    s = Scenario(demand_scale=scale, peakedness=r, demand_duration_s=2700.0, episode_cap_s=6000.0)
    plant = BatchMacroPlant(s, options=MacroOptions(substep_s=substep))
    plant.reset([seed, seed + 1, seed + 2])
    rng = np.random.default_rng(seed)
    while not plant.truncated:
        action = None if unmetered and rng.random() < 0.3 else rng.uniform(0, 400, size=(3, s.site.n_feeders))
        obs = plant.step(action)
        assert np.all(np.abs(_conservation_error(plant)) < 1e-6 * max(1.0, s.total_trips))
        for arr in (plant.accumulation, plant.queue, plant.inner_backlog, obs.trips_completed_veh):
            assert np.all(arr >= 0)
        if np.all(plant.finished):
            break


def test_unmetered_and_metered_rates_respect_the_bound():
    s = SMALL
    plant = MacroPlant(s)
    plant.reset(1)
    obs = plant.step(np.full(s.site.n_feeders, 50.0))
    # exogenous trips generated in the cycle minus those still queued = those that entered
    exogenous = obs.trips_generated_veh - plant._batch._endo[0].sum() * plant._batch.substeps_per_cycle
    entered = exogenous - obs.feeder_queue_veh.sum()
    assert entered > 0
    assert entered <= s.site.n_feeders * 50.0 * s.control_cycle_s / 3600.0 + 1e-9


def test_npc_shows_the_mechanism_and_pi_lowers_tts():
    s = Scenario()
    model = default_region_model()
    npc = run_episode(MacroPlant(s, model), NoControl(), 1)
    pi = run_episode(MacroPlant(s, model), PIController(pi_gains_from_mfd(model.critical_accumulation_veh, 96)), 1)
    n = np.asarray(npc.series.accumulation_veh)
    rate = np.asarray(npc.series.completion_rate_veh_s)
    n_crit = model.critical_accumulation_veh
    assert n.max() > 2.5 * n_crit  # far past critical
    peak = int(np.argmax(n))
    # completion drops while the region is overloaded, then recovers as it unloads
    loading_best = rate[: np.argmax(n > n_crit)].max()
    assert rate[peak] < 0.6 * loading_best
    assert rate[peak:].max() > 1.3 * rate[peak]
    assert npc.summary.status == "completed" and pi.summary.status == "completed"
    assert pi.tts_h < 0.5 * npc.tts_h
    # PI holds the region far closer to the set-point than NPC
    assert max(pi.series.accumulation_veh) < 0.5 * n.max()


def test_seeded_determinism_and_seed_variation():
    a = run_episode(MacroPlant(SMALL), FixedRate(120), 4)
    b = run_episode(MacroPlant(SMALL), FixedRate(120), 4)
    c = run_episode(MacroPlant(SMALL), FixedRate(120), 5)
    assert a.summary == b.summary
    assert a.series == b.series
    assert a.summary.trips_generated != c.summary.trips_generated


def test_batch_equals_single_episodes():
    seeds = [1, 2, 3]
    batch = BatchMacroPlant(SMALL)
    batch.reset(seeds)
    while not batch.truncated and not np.all(batch.finished):
        batch.step(np.full(SMALL.site.n_feeders, 150.0))
    for seed, summary in zip(seeds, batch.summaries()):
        single = run_episode(MacroPlant(SMALL), FixedRate(150), seed).summary
        assert summary.tts_h == pytest.approx(single.tts_h, rel=1e-12)
        assert summary.trips_completed == pytest.approx(single.trips_completed, rel=1e-12)


def test_expected_demand_and_scatter_options():
    base = run_episode(MacroPlant(SMALL, options=MacroOptions(demand="expected")), NoControl(), 1)
    assert base.summary.trips_generated == pytest.approx(SMALL.total_trips, rel=1e-9)
    a = run_episode(MacroPlant(SMALL, options=MacroOptions(scatter_sigma=0.1)), NoControl(), 1)
    b = run_episode(MacroPlant(SMALL, options=MacroOptions(scatter_sigma=0.1)), NoControl(), 1)
    plain = run_episode(MacroPlant(SMALL), NoControl(), 1)
    assert a.summary == b.summary
    assert a.tts_h != plain.tts_h


def test_bad_input_gets_clear_errors():
    with pytest.raises(ValueError, match=r"substep_s.*divide"):
        MacroPlant(SMALL, options=MacroOptions(substep_s=10.0))
    with pytest.raises(ValueError, match="demand"):
        MacroOptions(demand="bogus")
    plant = MacroPlant(SMALL)
    with pytest.raises(ValueError, match="seed"):
        plant.reset(-3)
    plant.reset(1)
    with pytest.raises(ValueError, match="finite"):
        plant.step(np.full(SMALL.site.n_feeders, np.nan))
    with pytest.raises(ValueError, match="finite"):
        plant.step(np.full(SMALL.site.n_feeders, np.inf))
    with pytest.raises(ValueError, match="one rate per meter"):
        plant.step(np.full(3, 100.0))


def test_out_of_bounds_actions_are_clipped_and_counted():
    plant = MacroPlant(SMALL)
    plant.reset(1)
    rates = np.full(SMALL.site.n_feeders, 100.0)
    rates[:5] = 1000.0
    rates[5:7] = 1.0
    plant.step(rates)
    assert plant.summary().clipped_actions == 7
