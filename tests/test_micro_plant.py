"""The SUMO plant on a small scenario (seconds per test), plus one full-size episode (slow)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from micro import RECOVERING_DEMAND_SCALE, MicroOptions, MicroPlant, build_network, layout
from micro.episode import _EPISODE_DIR, _host, remove_orphaned_episode_directories
from micro.meters import meter_phases, release_counts
from perimeter_dual.core import DEFAULT_SCENARIO, Observation, Plant, Scenario
from perimeter_dual.core.site import GridSite

pytestmark = pytest.mark.micro

SMALL = Scenario(
    name="micro-test", site=GridSite(grid_blocks=2, n_inner_od_points=10), demand_scale=0.05, episode_cap_s=3 * 3600.0
)
#: Heavy feeder demand on the small grid so that meters hold queues.
QUEUED = SMALL.replace(exogenous_trips=60000.0, demand_scale=0.05, demand_duration_s=1800.0, n_demand_intervals=1)


def run(plant: MicroPlant, seed: int, action: object = None, max_cycles: int | None = None) -> list[Observation]:
    obs = [plant.reset(seed)]
    while plant.status == "running" and (max_cycles is None or len(obs) <= max_cycles):
        obs.append(plant.step(action(obs[-1]) if callable(action) else action))
    return obs


# -- pure parts (no SUMO) ------------------------------------------------------------------
def test_release_counts_carry_fractional_remainders() -> None:
    rate = np.array([50.0, 137.0, 300.0])
    remainder = np.zeros(3)
    total = np.zeros(3)
    for _ in range(100):
        counts, remainder = release_counts(rate, 96.0, remainder)
        total += counts
    assert np.allclose(total, rate * 96.0 * 100 / 3600.0, atol=1.0)
    assert np.all((remainder >= 0) & (remainder < 1))


@pytest.mark.parametrize("count", [0, 1, 2, 3, 7, 8])
def test_meter_phases_release_the_count_and_fill_the_cycle(count: int) -> None:
    phases = meter_phases(count, 96.0, 2, 1.0, first_lane=1)
    assert sum(d for d, _ in phases) == 96.0
    opened = sum(state.count("G") for _, state in phases)
    assert opened == count


def test_unrepresentable_scenarios_are_refused() -> None:
    # 1 block: 8 directed links, 16 connectors (and a demand such a grid can take)
    too_many = Scenario(site=GridSite(grid_blocks=1, n_inner_od_points=17), demand_scale=0.05)
    with pytest.raises(ValueError, match="n_inner_od_points"):
        layout(too_many)
    with pytest.raises(ValueError, match="mode"):
        MicroPlant(SMALL, mode="macro")
    with pytest.raises(ValueError, match="routing_random_factor"):
        MicroOptions(routing_random_factor=0.5)


def test_default_layout_matches_the_study() -> None:
    lay = layout(DEFAULT_SCENARIO)
    assert len(lay.intersections) == 36
    assert len(lay.meter_tls) == len(lay.feeder_up_edges) == 24
    assert len(lay.od_in_edges) == len(set(lay.od_in_edges)) == 100


# -- with SUMO -------------------------------------------------------------------------------
def test_network_is_cached_and_has_split_phase_signals(tmp_path: object) -> None:
    import sumolib

    a = build_network(SMALL, cache_dir=tmp_path)  # type: ignore[arg-type]
    b = build_network(SMALL, cache_dir=tmp_path)  # type: ignore[arg-type]
    assert a.net == b.net and a.net.is_file()
    net = sumolib.net.readNet(str(a.net))
    for edge in a.layout.grid_edges + a.layout.feeder_up_edges:
        assert net.getEdge(edge).getLaneNumber() == SMALL.site.lanes_per_link
    for edge in a.layout.od_in_edges:
        assert net.getEdge(edge).getLaneNumber() == SMALL.site.connector_lanes
    programmes = a.signals.read_text()
    assert programmes.count('programID="fixed"') == SMALL.site.n_intersections


def test_two_builds_of_one_scenario_give_byte_equal_networks(tmp_path: Path) -> None:
    """A site imported from the grid is keyed by its network's SHA-256, which seeds its draws:
    netconvert's generation time must not reach the file."""
    import time

    a = build_network(SMALL, cache_dir=tmp_path / "a")
    time.sleep(1.1)
    b = build_network(SMALL, cache_dir=tmp_path / "b")
    assert a.net.read_bytes() == b.net.read_bytes()
    assert b"generated on" not in a.net.read_bytes()[:400]


def test_plant_protocol_and_episode_accounting() -> None:
    plant = MicroPlant(SMALL)
    assert isinstance(plant, Plant)
    obs = run(plant, seed=3)
    s = plant.summary()
    assert s.status == "completed" and obs[-1].done
    assert s.trips_completed == s.trips_generated == len(plant._trips)
    # Conservation: every trip completed is counted once per cycle.
    assert sum(o.trips_completed_veh for o in obs) == s.trips_completed
    assert all(o.accumulation_veh >= 0 and np.all(o.feeder_queue_veh >= 0) for o in obs)
    assert max(o.production_veh_km_h for o in obs) > 0
    # TTS: SUMO's tripinfo against the integral of vehicles present, within 1 %.
    assert s.tts_h == pytest.approx(s.extra["tts_integral_h"], rel=0.01)
    assert s.tts_inside_h > 0 and s.tts_outside_h > 0
    assert s.tts_inside_h + s.tts_outside_h == pytest.approx(s.tts_h)
    assert s.tts_h == pytest.approx(s.extra["tts_exogenous_h"] + s.extra["tts_endogenous_h"])
    assert s.teleports == {"jam": 0, "yield": 0, "wrongLane": 0}
    plant.close()


def test_same_seed_same_summary_and_other_seed_differs() -> None:
    plant = MicroPlant(SMALL)
    first = [dataclasses.replace(o, feeder_queue_veh=o.feeder_queue_veh.tolist()) for o in run(plant, 5)]
    s1 = plant.summary()
    second = [dataclasses.replace(o, feeder_queue_veh=o.feeder_queue_veh.tolist()) for o in run(plant, 5)]
    s2 = plant.summary()
    other = plant.summary() if run(plant, 6) else None
    plant.close()
    strip = {"wall_s", "simulated_s_per_wall_s"}
    assert [o.__dict__.keys() for o in first] == [o.__dict__.keys() for o in second]
    for a, b in zip(first, second):
        assert {k: np.asarray(v).tolist() for k, v in a.__dict__.items()} == {
            k: np.asarray(v).tolist() for k, v in b.__dict__.items()
        }
    # json: NaN (no metered cycle) compares equal to itself there.
    assert json.dumps({k: v for k, v in s1.extra.items() if k not in strip}) == json.dumps(
        {k: v for k, v in s2.extra.items() if k not in strip}
    )
    assert (s1.tts_h, s1.teleports, s1.trips_completed) == (s2.tts_h, s2.teleports, s2.trips_completed)
    assert other is not None and other.tts_h != s1.tts_h


@pytest.mark.slow  # the queued scenario, 60,000 exogenous trips on the small grid (35 s here under load)
def test_meters_release_the_commanded_count() -> None:
    rate = 120.0  # veh/h per meter: 3.2 vehicles per 96 s cycle
    plant = MicroPlant(QUEUED)
    obs = run(plant, seed=1, action=np.full(QUEUED.site.n_feeders, rate), max_cycles=15)
    released = plant.meter_released_veh
    plant.close()
    queued = np.array([o.feeder_queue_veh for o in obs[:-1]])  # queue at the start of each cycle
    # Cycles where a meter had a standing queue of more than one cycle's release.
    saturated = queued[2:] > 2 * rate * 96 / 3600
    assert saturated.sum() > 100
    realised_veh_h = released[2:][saturated].mean() * 3600 / 96
    assert realised_veh_h == pytest.approx(rate, rel=0.05)


@pytest.mark.slow  # two episodes of the queued scenario (51 s here under load)
def test_restrictive_metering_holds_vehicles_on_the_feeders() -> None:
    npc = MicroPlant(QUEUED)
    free = run(npc, seed=2, max_cycles=12)
    npc.close()
    metered = MicroPlant(QUEUED)
    held = run(metered, seed=2, action=np.full(QUEUED.site.n_feeders, QUEUED.min_rate_veh_h), max_cycles=12)
    metered.close()
    assert held[-1].feeder_queue_total_veh > 2 * free[-1].feeder_queue_total_veh
    assert held[-1].accumulation_veh < free[-1].accumulation_veh


def test_bad_actions_are_refused_or_clipped() -> None:
    plant = MicroPlant(SMALL)
    plant.reset(1)
    with pytest.raises(ValueError, match="finite"):
        plant.step(np.full(SMALL.site.n_feeders, np.nan))
    with pytest.raises(ValueError, match="one rate per meter"):
        plant.step(np.ones(3))
    plant.step(np.full(SMALL.site.n_feeders, 1e6))
    assert plant.summary().clipped_actions == SMALL.site.n_feeders
    plant.close()
    with pytest.raises(RuntimeError, match="reset"):
        plant.step(None)


def test_one_simulation_per_process() -> None:
    a, b = MicroPlant(SMALL), MicroPlant(SMALL)
    a.reset(1)
    try:
        with pytest.raises(RuntimeError, match="one simulation per process"):
            b.reset(1)
    finally:
        a.close()


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_only_dead_processes_episode_directories_are_swept(tmp_path: Path) -> None:
    dead, alive = _dead_pid(), os.getpid()
    mine = _EPISODE_DIR.format(mode="micro", host=_host())
    names = {
        "dead": f"{mine}{dead}-abc_123",
        "alive": f"{mine}{alive}-abc_123",
        "kept": "perimeter-dual-micro-kept-abc_123",
        "other host": f"perimeter-dual-micro-elsewhere-{dead}-abc_123",
        "dead meso": _EPISODE_DIR.format(mode="meso", host=_host()) + f"{dead}-x",
    }
    for name in names.values():
        (tmp_path / name).mkdir()
        (tmp_path / name / "tripinfo.xml").write_text("<tripinfos/>")
    removed = remove_orphaned_episode_directories(tmp_path)
    assert sorted(p.name for p in removed) == sorted([names["dead"], names["dead meso"]])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([names["alive"], names["kept"], names["other host"]])


def test_a_worker_killed_mid_episode_leaves_no_files_behind(tmp_path: Path) -> None:
    # A process that dies without closing its plant (as a worker killed at its timeout does).
    script = (
        "import os, sys\n"
        "from micro import MicroPlant\n"
        "from perimeter_dual.core import Scenario\n"
        f"plant = MicroPlant(Scenario.from_dict({SMALL.to_dict()!r}))\n"
        "plant.reset(1); plant.step(None)\n"
        "print(plant._dir, flush=True); os._exit(0)\n"
    )
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    left = Path(out.stdout.strip())
    assert left.parent == tmp_path and (left / "episode.sumocfg").exists()
    assert remove_orphaned_episode_directories(tmp_path) == [left]
    assert not left.exists()


def test_meso_mode_runs_the_same_network_and_meters() -> None:
    plant = MicroPlant(SMALL, mode="meso")
    assert plant.fidelity == "meso"
    run(plant, seed=3)
    s = plant.summary()
    plant.close()
    assert s.status == "completed" and s.trips_completed == s.trips_generated
    assert s.tts_h == pytest.approx(s.extra["tts_integral_h"], rel=0.01)


def test_missing_sumo_binary_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import micro.sumo_tools as tools

    monkeypatch.setattr(tools, "_sumo_home", lambda: tools.Path("/nonexistent/sumo"))
    with pytest.raises(tools.SumoNotFoundError, match="netconvert"):
        tools.sumo_binary("netconvert")


@pytest.mark.slow  # the default 5x5-block network: about 70 s
@pytest.mark.timeout(1200)
def test_full_size_episode_congests_and_recovers() -> None:
    """The default network at the documented demand, no control: past critical, capacity drop,
    recovery, every trip completed within the cap, teleports at most 1 % of trips (micro)."""
    scenario = DEFAULT_SCENARIO.replace(demand_scale=RECOVERING_DEMAND_SCALE)
    plant = MicroPlant(scenario, mode="micro")
    obs = run(plant, seed=1)
    s = plant.summary()
    plant.close()
    assert s.status == "completed", s.message
    assert s.trips_completed == s.trips_generated > 0.95 * scenario.total_trips
    assert s.simulated_s <= scenario.episode_cap_s
    assert s.teleports_total <= 0.01 * s.trips_completed, s.teleports
    completion = np.array([o.trips_completed_veh for o in obs[1:]])
    accumulation = np.array([o.accumulation_veh for o in obs[1:]])
    peak = int(np.argmax(completion))
    most = int(np.argmax(accumulation))
    assert most > peak  # accumulation keeps rising after completion has peaked...
    assert accumulation[most] > 1.5 * accumulation[peak]  # ...well past the critical one
    assert completion[peak : most + 1].min() < 0.7 * completion[peak]  # capacity drop
    assert math.isfinite(s.tts_h) and s.tts_h == pytest.approx(s.extra["tts_integral_h"], rel=0.01)


def test_stall_ends_the_episode() -> None:
    # The first cycle has vehicles present and no arrival yet: with stall_cycles=1 it stalls.
    plant = MicroPlant(SMALL, options=MicroOptions(stall_cycles=1))
    obs = run(plant, seed=1)
    s = plant.summary()
    plant.close()
    assert s.status == "stalled" and obs[-1].truncated and not obs[-1].done and "no trip completed" in s.message
    assert 0 < s.trips_generated and s.trips_completed < s.trips_generated
    assert len(obs) < 10


def test_connector_origins_enter_through_their_connectors() -> None:
    plant = MicroPlant(SMALL, options=MicroOptions(inner_origin="connector"))
    run(plant, seed=3)
    s = plant.summary()
    files = plant.episode_files
    assert files is not None
    routes = files.routes.read_text()  # the episode's files live until close()
    plant.close()
    assert plant.episode_files is None and not files.directory.exists()
    assert 'from="o' in routes and s.status == "completed" and s.trips_completed == s.trips_generated


def test_a_sumo_failure_is_reported_and_releases_the_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    import libsumo

    plant = MicroPlant(SMALL)
    plant.reset(1)
    plant.step(None)

    def broken(step: float = 0.0) -> None:
        raise libsumo.TraCIException("simulated SUMO error")

    with monkeypatch.context() as m:
        m.setattr(libsumo, "simulationStep", broken)
        with pytest.raises(RuntimeError, match="simulated SUMO error"):
            plant.step(None)
    s = plant.summary()
    assert s.status == "failed" and "simulated SUMO error" in s.message
    plant.close()
    again = MicroPlant(SMALL)  # the process's simulation was released
    assert again.reset(1).time_s == 0.0
    again.close()
