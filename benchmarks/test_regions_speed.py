"""Multi-region speed (issue 35): the batched two-region plant against the single-region plant
in the same run, and the multi-region MPC's solve time at horizon 20 with four regions."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from macro import BatchMacroPlant, MacroOptions, default_region_model
from macro.mfd import GEROLIMINIS_2013
from macro.ntm import RegionModel
from macro.regions import RegionNetwork
from macro.regions_plant import RegionDemand, RegionsPlant
from perimeter_dual.controllers.regions_mpc import RegionsMPC, RegionsMPCOptions
from perimeter_dual.core import Scenario


def _scaled(model: RegionModel, share: float) -> RegionModel:
    mfd = model.mfd.scaled(share, share)
    return replace(
        model,
        mfd=mfd,
        jam_accumulation_veh=model.jam_accumulation_veh * share,
        receiving_onset_veh=model.receiving_onset_veh * share,
        provenance=f"placeholder: {share:.2f} of the study grid's default model (not calibrated)",
    )


def study_size_two_regions(scenario: Scenario) -> RegionsPlant:
    """Two regions the size of the study grid (placeholder models, not calibrated: the default
    region model shared 9/25 centre, 16/25 periphery), its 24 feeders as gates into the
    periphery, its cycle and sub-step, the study's exogenous trips over 1.5 h."""
    base = default_region_model()
    network = RegionNetwork(
        regions=(_scaled(base, 9 / 25), _scaled(base, 16 / 25)),
        names=("centre", "periphery"),
        boundaries=((0, 1), (1, 0)),
        boundary_capacity_veh_h=(12 * 900.0, 12 * 900.0),
        next_region=((0, 1), (0, 1)),
        gate_regions=(1,) * scenario.site.n_feeders,
    )
    per_gate = scenario.total_exogenous_trips / 1.5 / scenario.site.n_feeders  # veh/h
    times = np.array([0.0, 1800.0, 3600.0, 5400.0])
    shape = np.array([0.5, 1.0, 1.0, 0.5])[:, None, None]
    inner = shape * np.array([[1000.0, 1000.0], [1500.0, 1000.0]])
    gate = shape * np.tile([0.25 * per_gate, 0.25 * per_gate], (scenario.site.n_feeders, 1))[None]
    return RegionsPlant(
        network,
        RegionDemand(times, inner, gate),
        cycle_s=scenario.control_cycle_s,
        substep_s=12.0,
        max_duration_s=5 * 3600.0,
    )


def _episodes_per_s(run, batch: int) -> float:
    start = time.perf_counter()
    run(batch)
    return batch / (time.perf_counter() - start)


def _run_regions(scenario: Scenario, batch: int) -> None:
    plant = study_size_two_regions(scenario)
    obs = plant.reset(np.arange(1, batch + 1))
    while not (np.all(obs.done) or np.any(obs.truncated)):
        obs = plant.step(None, None)
    assert np.all(obs.done), "the two-region episodes did not complete"


def _run_single(scenario: Scenario, batch: int) -> None:
    plant = BatchMacroPlant(scenario, default_region_model(), MacroOptions(demand="expected"))
    plant.reset(np.arange(1, batch + 1))
    while not (plant.truncated or np.all(plant.finished)):
        plant.step(None)


def _four_region_ring() -> RegionsPlant:
    model = RegionModel(
        mfd=GEROLIMINIS_2013,
        trip_length_km=1.0,
        jam_accumulation_veh=10000.0,
        receiving_onset_veh=9000.0,
        entry_capacity_veh_h=30000.0,
        inner_entry_capacity_veh_h=30000.0,
    )
    k = 4
    boundaries = tuple((i, (i + d) % k) for i in range(k) for d in (1, -1))
    next_region = tuple(
        tuple(i if j == i else ((i + 1) % k if (j - i) % k in (1, 2) else (i - 1) % k) for j in range(k))
        for i in range(k)
    )
    network = RegionNetwork(
        (model,) * k, tuple(f"r{i}" for i in range(k)), boundaries, (30000.0,) * len(boundaries), next_region
    )
    flows = np.full((k, k), 0.5 * 3600.0)
    flows[0] *= 3.0  # region 0 sends much
    times = np.array([0.0, 3600.0, 7200.0])
    demand = RegionDemand(times, np.stack([flows, flows, 0 * flows]), np.zeros((3, 0, k)))
    return RegionsPlant(
        network,
        demand,
        initial_accumulation_veh=np.full((k, k), 800.0),
        cycle_s=60.0,
        substep_s=60.0,
        u_bounds=(0.1, 0.9),
    )


def test_regions_speed(write_result, profile):
    scenario = Scenario()
    batch = 1024
    for warm in (_run_regions, _run_single):
        warm(scenario, 8)
    regions = _episodes_per_s(lambda b: _run_regions(scenario, b), batch)
    single = _episodes_per_s(lambda b: _run_single(scenario, b), batch)

    plant = _four_region_ring()
    mpc = RegionsMPC(RegionsMPCOptions(horizon_cycles=20))
    obs = plant.reset([1])
    mpc.reset(plant)
    cycles = 20 if profile == "quick" else 60
    for _ in range(cycles):
        obs = plant.step(*mpc.act(obs))
    solve_ms = 1000 * np.array(mpc.solve_times_s)
    numbers = {
        "batch_size": batch,
        "two_region_episodes_per_s": regions,
        "single_region_episodes_per_s": single,
        "two_region_over_single_region": regions / single,
        "mpc_four_regions_horizon": 20,
        "mpc_solves": len(solve_ms),
        "mpc_median_solve_ms": float(np.median(solve_ms)),
        "mpc_p90_solve_ms": float(np.percentile(solve_ms, 90)),
        "mpc_failed_solves": mpc.failures,
    }
    write_result("regions_speed", numbers)
    print(numbers)
    assert regions >= 1000, numbers
    assert numbers["mpc_median_solve_ms"] < 100, numbers
    assert mpc.failures == 0, numbers
