"""Speed of the SUMO plant: simulated seconds per wall second, and the plant's overhead.

The overhead is the plant's wall time over that of the bare ``sumo`` binary running the same
episode (same network, trips, seed, detectors and the meter programmes the plant applied,
replayed from a ``.sumocfg``), measured in the same run on the same machine.

``--profile quick`` (default): the default network at demand scale 0.3 for the 135-min demand
period, a quarter of the cycles at a fixed rate then no control, twice (about 25 s in all).
``--profile full``: the default network at ``micro.RECOVERING_DEMAND_SCALE``, a whole episode
under PI.
"""

from __future__ import annotations

import resource
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from perimeter_dual.core import DEFAULT_SCENARIO, Scenario

pytestmark = [pytest.mark.micro, pytest.mark.slow]


def _scenario(profile: str) -> Scenario:
    from micro import RECOVERING_DEMAND_SCALE

    if profile == "full":
        return DEFAULT_SCENARIO.replace(demand_scale=RECOVERING_DEMAND_SCALE)
    return DEFAULT_SCENARIO.replace(demand_scale=0.3, episode_cap_s=DEFAULT_SCENARIO.demand_duration_s)


def _controller(profile: str, scenario: Scenario):
    from perimeter_dual.controllers.basic import FixedRate, PIController, pi_gains_from_mfd

    if profile == "full":
        # Critical accumulation of the micro plant: about 1,200 veh at peak completion (README).
        return PIController(pi_gains_from_mfd(1200.0, scenario.control_cycle_s))
    return FixedRate(150.0)


def _plant_episode(scenario: Scenario, mode: str, profile: str, seed: int, programmes: Path):
    """One timed plant episode (reset included: it starts SUMO); returns wall [s] and summary."""
    from micro import MicroPlant

    controller = _controller(profile, scenario)
    plant = MicroPlant(scenario, mode=mode)
    controller.reset(scenario)
    start, cpu_start = time.perf_counter(), time.process_time()
    obs = plant.reset(seed)
    cycles = 0
    while plant.status == "running":
        # quick: a quarter of the cycles metered, then none (both programme kinds replayed);
        # full: the controller (PI) throughout.
        metered = profile == "full" or cycles < scenario.n_control_cycles // 4
        action = controller.act(obs) if metered else None
        obs = plant.step(action)
        cycles += 1
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    plant.write_meter_programmes(programmes)
    plant.close()
    return wall, cpu, plant.summary(), controller.name


def _bare_episode(scenario: Scenario, mode: str, seed: int, end_s: float, programmes: Path, directory: Path):
    from micro import write_episode_files
    from micro.sumo_tools import sumo_binary

    files = write_episode_files(
        scenario, seed, mode=mode, directory=directory, end_s=end_s, meter_programmes=programmes
    )
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(
        [str(sumo_binary("sumo")), "-c", str(files.sumocfg)], capture_output=True, text=True, check=False
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    assert proc.returncode == 0, proc.stderr
    arrived = sum(
        1 for line in files.tripinfo.read_text().splitlines() if 'arrival="' in line and 'arrival="-1' not in line
    )
    return wall, cpu, arrived


@pytest.mark.parametrize("mode", ["micro", "meso"])
def test_plant_speed_and_overhead_vs_bare_sumo(mode: str, profile: str, write_result) -> None:
    import libsumo  # noqa: F401  (imported outside the timed part: setup, not plant work)

    scenario = _scenario(profile)
    seed = 1
    repeats = 2 if profile == "quick" else 1  # min over repeats: the machine may be shared
    plant_walls, bare_walls, plant_cpus, bare_cpus = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="bench-micro-") as tmp:
        programmes = Path(tmp) / "meters.add.xml"
        for r in range(repeats):
            wall, cpu, summary, controller_name = _plant_episode(scenario, mode, profile, seed, programmes)
            plant_walls.append(wall)
            plant_cpus.append(cpu)
            wall, cpu, bare_arrived = _bare_episode(
                scenario, mode, seed, summary.simulated_s, programmes, Path(tmp) / f"bare{r}"
            )
            bare_walls.append(wall)
            bare_cpus.append(cpu)
    plant_wall, bare_wall = min(plant_walls), min(bare_walls)
    simulated = summary.simulated_s
    overhead = plant_wall / bare_wall
    numbers = {
        "mode": mode,
        "scenario": scenario.to_dict(),
        "controller": controller_name,
        "simulated_s": simulated,
        "plant_wall_s": plant_wall,
        "bare_sumo_wall_s": bare_wall,
        "plant_wall_s_all": plant_walls,
        "bare_sumo_wall_s_all": bare_walls,
        "simulated_s_per_wall_s": simulated / plant_wall,
        "overhead_ratio": overhead,
        # CPU seconds (process vs child) are less sensitive to other jobs on a shared machine.
        "plant_cpu_s": min(plant_cpus),
        "bare_sumo_cpu_s": min(bare_cpus),
        "cpu_overhead_ratio": min(plant_cpus) / min(bare_cpus),
        "trips_completed_plant": summary.trips_completed,
        "trips_completed_bare": bare_arrived,
        "teleports": summary.teleports,
    }
    path = write_result(f"micro_speed_{mode}", numbers)
    assert path.is_file()
    assert simulated / plant_wall > 1.0
    # Same episode: the replay by the binary completes the same trips.
    assert abs(bare_arrived - summary.trips_completed) <= 0.02 * max(1.0, summary.trips_completed)
    # The plant's own Python work must stay small next to SUMO's (target <= 1.10 on a quiet
    # machine; the bound leaves room for a shared one).
    assert overhead < 1.5, numbers
    assert np.isfinite(overhead)
