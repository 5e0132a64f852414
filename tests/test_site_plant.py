"""The micro plant on an imported site (issue 34): the Plant protocol's contract holds on it, every
controller that needs no site calibration runs on it from the CLI, and the ones that need one say
so in one line. The slow lane runs one full-size episode of ingolstadt21's central region."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from micro.builders import build_micro_plant
from micro.site_plant import SiteMicroPlant
from perimeter_dual.cli import main
from perimeter_dual.core.checker import check_plant
from perimeter_dual.core.imported_site import load_site
from perimeter_dual.core.scenario import Scenario
from tests.test_site_import import small_site

pytestmark = pytest.mark.micro


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("plant")
    return small_site(folder)[3]


def test_the_plant_keeps_the_plant_contract(site) -> None:
    plant = build_micro_plant(Scenario(name="imported", site=site))
    assert isinstance(plant, SiteMicroPlant)
    check_plant(plant)


def test_its_meters_hold_back_what_they_are_told(site) -> None:
    """Over the first 40 cycles at the lowest rate, the meters release less than no control lets
    through, and the vehicles they hold wait outside: the queues and the outside time grow."""
    scenario = Scenario(name="imported", site=site, demand_scale=5.0)
    summaries, queues = {}, {}
    for label, rate in (("npc", None), ("min", np.full(site.n_feeders, scenario.min_rate_veh_h))):
        plant = SiteMicroPlant(scenario)
        obs, peak = plant.reset(1), 0.0
        for _ in range(40):
            obs = plant.step(rate)
            peak = max(peak, obs.feeder_queue_total_veh)
        plant.close()  # truncated: SUMO's own accounting of the 40 cycles
        summaries[label], queues[label] = plant.summary(), peak
    assert summaries["min"].status == summaries["npc"].status == "truncated"
    assert queues["min"] > queues["npc"] + 5
    assert summaries["min"].tts_outside_h > summaries["npc"].tts_outside_h
    released = summaries["min"].extra["meter_released_veh"]
    assert 0 < released <= summaries["min"].extra["meter_commanded_veh"]


def test_evaluate_runs_on_a_site_and_refuses_what_needs_its_calibration(site, capsys) -> None:
    base = ["evaluate", "--site", str(site.directory), "--seeds", "1", "--plant", "micro"]
    assert main([*base, "--controller", "npc", "pi", "--setpoint-veh", "20", "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [r["controller"] for r in lines] == ["npc", "pi"]
    assert all(r["status"] == "completed" for r in lines)
    assert lines[0]["scenario"]["site"]["fingerprint"] == site.fingerprint()
    for argv, needle in (
        ([*base, "--controller", "pi"], "needs its own calibration file"),
        ([*base[:5], "--plant", "macro", "--controller", "npc"], "needs its own calibration file"),
        ([*base[:5], "--plant", "meso", "--controller", "npc"], "does not run on the imported site"),
        ([*base, "--controller", "npc", "--peakedness", "3"], "shapes the grid site's generated demand"),
        (["calibrate-meso", "--out", "x.json", "--site", str(site.directory)], "calibrate-meso takes no site"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (argv, err)


@pytest.mark.slow
def test_a_full_size_episode_of_ingolstadt21(tmp_path: Path) -> None:
    out = tmp_path / "site"
    box = ["--bbox", "212300", "451600", "213500", "452800"]
    assert main(["network", "import", "resco:ingolstadt21", *box, "--out", str(out)]) == 0
    scenario = Scenario(name="ingolstadt21", site=load_site(out))
    with SiteMicroPlant(scenario) as plant:
        obs, peak = plant.reset(1), 0.0
        while not obs.over:
            obs = plant.step(None)
            peak = max(peak, obs.accumulation_veh)
        summary = plant.summary()
    assert summary.status == "completed" and summary.trips_completed == scenario.site.demand_vehicles >= 4280
    assert summary.tts_h == pytest.approx(summary.extra["tts_integral_h"], rel=0.02)
    assert 100 < peak < scenario.site.region_storage_veh
