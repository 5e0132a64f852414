"""Speed of the SUMO plant: simulated seconds per wall second, and the plant's overhead.

The overhead is the plant's wall time over that of the bare ``sumo`` binary running the same
episode (same network, trips, seed, detectors and the meter programmes the plant applied,
replayed from a ``.sumocfg``), measured in the same run on the same machine.

``--profile quick`` (default): the default network at a reduced demand for a shortened
episode under a fixed-rate-then-NPC schedule (a few seconds). ``--profile full``: the default
scenario, a whole episode under PI.
"""

from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from perimeter_dual.core import DEFAULT_SCENARIO, Scenario

pytestmark = [pytest.mark.micro, pytest.mark.slow]


def _scenario(profile: str) -> Scenario:
    if profile == "full":
        return DEFAULT_SCENARIO
    return DEFAULT_SCENARIO.replace(demand_scale=0.3, episode_cap_s=DEFAULT_SCENARIO.demand_duration_s)


def _controller(profile: str, scenario: Scenario):
    from perimeter_dual.controllers.basic import FixedRate, PIController, pi_gains_from_mfd

    if profile == "full":
        return PIController(pi_gains_from_mfd(1800.0, scenario.control_cycle_s))
    return FixedRate(150.0)


@pytest.mark.parametrize("mode", ["micro", "meso"])
def test_plant_speed_and_overhead_vs_bare_sumo(mode: str, profile: str, write_result) -> None:
    from micro import MicroPlant, write_episode_files
    from micro.sumo_tools import sumo_binary

    scenario = _scenario(profile)
    controller = _controller(profile, scenario)
    seed = 1
    # -- the plant, timed over the episode (reset included: it starts SUMO) --
    plant = MicroPlant(scenario, mode=mode)
    controller.reset(scenario)
    start = time.perf_counter()
    obs = plant.reset(seed)
    cycles = 0
    while plant.status == "running":
        # Half the episode metered, the rest unrestricted: both programme kinds are replayed.
        action = controller.act(obs) if cycles < scenario.n_control_cycles // 4 else None
        obs = plant.step(action)
        cycles += 1
    plant_wall = time.perf_counter() - start
    simulated = plant.summary().simulated_s
    with tempfile.TemporaryDirectory(prefix="bench-micro-") as tmp:
        programmes = plant.write_meter_programmes(Path(tmp) / "meters.add.xml")
        plant.close()
        summary = plant.summary()
        # -- the bare binary on the same episode --
        files = write_episode_files(
            scenario, seed, mode=mode, directory=Path(tmp) / "bare", end_s=simulated, meter_programmes=programmes
        )
        start = time.perf_counter()
        proc = subprocess.run(
            [str(sumo_binary("sumo")), "-c", str(files.sumocfg)], capture_output=True, text=True, check=False
        )
        bare_wall = time.perf_counter() - start
        assert proc.returncode == 0, proc.stderr
        bare_arrived = sum(
            1 for line in files.tripinfo.read_text().splitlines() if 'arrival="' in line and 'arrival="-1' not in line
        )
    overhead = plant_wall / bare_wall
    numbers = {
        "mode": mode,
        "scenario": scenario.to_dict(),
        "controller": controller.name,
        "simulated_s": simulated,
        "plant_wall_s": plant_wall,
        "bare_sumo_wall_s": bare_wall,
        "simulated_s_per_wall_s": simulated / plant_wall,
        "overhead_ratio": overhead,
        "trips_completed_plant": summary.trips_completed,
        "trips_completed_bare": bare_arrived,
        "teleports": summary.teleports,
    }
    path = write_result(f"micro_speed_{mode}", numbers)
    assert path.is_file()
    assert simulated / plant_wall > 1.0
    # Same episode: the replay completes (nearly) the same trips (SUMO replays bit-identically
    # only where libsumo and the binary take the same code path; meters must match).
    assert abs(bare_arrived - summary.trips_completed) <= 0.02 * max(1.0, summary.trips_completed)
    # The plant's own Python work must stay small next to SUMO's (target <= 1.10 on a quiet machine;
    # the bound here leaves room for a shared CI machine).
    assert overhead < 1.5, numbers
    assert np.isfinite(overhead)
