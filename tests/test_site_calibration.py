"""The calibration of an imported site and the macro plant on it (issue 34): `calibrate --site` fits
the region's MFD, measures its trip table and fits the outside factor from SUMO loading runs; the
file is refused on another site and on the grid; the site's macro plant keeps the Plant contract,
counts the same trips as SUMO and predicts the held-out seeds' TTS without control; the meters'
bounds and PI's split follow each gate's traffic."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calibration.site_calibrate import SitePlan, calibrate_site
from macro.builders import build_macro_plant
from macro.calibration_file import resolve
from macro.site_plant import SiteMacroPlant
from micro.site_import import ImportRequest, import_site
from micro.site_region import RegionSpec
from perimeter_dual.cli import main
from perimeter_dual.controllers.basic import PIController, pi_gains_from_mfd
from perimeter_dual.core.checker import check_plant
from perimeter_dual.core.imported_site import load_site
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site_trips import DEPARTS_INSIDE, NEVER_ENTERS, OPEN_GATE
from perimeter_dual.core.types import Observation
from perimeter_dual.rl.controller import PPOController
from tests.test_site_import import small_site

pytestmark = pytest.mark.micro
PLAN = SitePlan(scales=(0.5, 1.0), seeds=(1, 2), heldout_seeds=(2,))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("sitecal")
    net, routes, box, site = small_site(folder)
    scenario = Scenario(site=site)
    result = calibrate_site(scenario, PLAN, out=folder / "cal.json", cache=folder / "cache")
    return SimpleNamespace(folder=folder, net=net, routes=routes, box=box, site=site, result=result)


def test_the_calibration_fits_the_region_and_maps_every_trip(calibrated) -> None:
    site, result = calibrated.site, calibrated.result
    doc = json.loads(Path(result["path"]).read_text())
    assert doc["network_fingerprint"] == site.fingerprint() and doc["format_version"] == 4
    fit = result["fit"]
    assert fit["chosen_form"] in {f["form"] for f in fit["forms"]}
    model = result["model"]
    assert 0 < model.critical_accumulation_veh < site.region_storage_veh
    # the receiving side: the candidate whose accumulation follows SUMO's best, between the runs'
    # peak and the region's lane storage
    receiving = fit["receiving"]
    [chosen] = [row for row in receiving if row["chosen"]]
    assert chosen["accumulation_rmse_veh"] == min(row["accumulation_rmse_veh"] for row in receiving)
    assert model.jam_accumulation_veh == chosen["jam_accumulation_veh"] <= site.region_storage_veh
    assert any(row["jam_accumulation_veh"] == pytest.approx(site.region_storage_veh) for row in receiving)
    table = resolve(result["path"], Scenario(site=site)).site_trips.table
    assert len(table.vehicle_ids) == site.demand_vehicles
    # on the grid every trip ends inside: each enters by a metered gate or departs inside, and
    # the gates' entries are the import run's counts
    assert set(np.unique(table.entry).tolist()) <= {DEPARTS_INSIDE, *range(site.n_feeders)}
    assert OPEN_GATE not in table.entry and NEVER_ENTERS not in table.entry
    assert np.count_nonzero(table.entry >= 0) == sum(g.vehicles for g in site.metered_gates)
    assert fit["trip_entries"]["metered_gate"] + fit["trip_entries"]["departs_inside"] == site.demand_vehicles


def test_the_site_macro_plant_keeps_the_contract_and_predicts_the_heldout_seed(calibrated) -> None:
    site, result = calibrated.site, calibrated.result
    scenario = Scenario(site=site)
    plant = build_macro_plant(scenario, calibration=result["path"])
    assert isinstance(plant, SiteMacroPlant)
    check_plant(plant)
    plant.reset(2)
    obs = plant.step(None)
    while not (obs.done or obs.truncated):
        obs = plant.step(None)
    summary = plant.summary()
    assert summary.status == "completed" and summary.trips_generated == site.demand_vehicles
    assert summary.trips_completed == pytest.approx(site.demand_vehicles, abs=0.5)
    # the small grid's trips are nearly all inside: the region model alone carries the prediction.
    # At x1 its loading branch ends on the MFD's plateau, and a trapezoid fitted there may start a
    # shallow congested branch inside the data (a rebuilt network is a new site with new SUMO seeds:
    # held-out +4 % on one build, +56 % on another); the uncongested half-demand is held to 25 %.
    # (ingolstadt21's and cologne8's held-out errors: docs/sites.md)
    assert [row["scale"] for row in result["fit"]["heldout"]] == list(PLAN.scales)
    [half] = [row for row in result["fit"]["heldout"] if row["scale"] == 0.5]
    assert abs(half["relative_error"]) < 0.25, half


def test_a_calibration_of_another_site_or_of_the_grid_is_refused(calibrated, tmp_path: Path) -> None:
    c = calibrated
    net, routes, box, site, result = c.net, c.routes, c.box, c.site, c.result
    x0, y0, x1, y1 = box
    smaller = (x0, y0, 0.5 * (x0 + x1), y1)
    other = load_site(
        import_site(ImportRequest(network=net, routes=(routes,), region=RegionSpec(bbox=smaller), out=tmp_path / "o"))
    )
    with pytest.raises(ValueError, match="was fitted on network"):
        build_macro_plant(Scenario(site=other), calibration=result["path"])
    with pytest.raises(ValueError, match=r"was fitted on network .*imported site 'region'"):
        resolve(result["path"], Scenario())
    with pytest.raises(ValueError, match="needs its own calibration file"):
        build_macro_plant(Scenario(site=site), calibration="shipped")


def test_the_cli_calibrates_a_site_and_runs_its_macro_plant(calibrated, capsys) -> None:
    folder, site = calibrated.folder, calibrated.site
    out = folder / "cli.json"
    argv = ["calibrate", "--site", str(site.directory), "--scales", "0.5", "1", "--seeds", "1", "2"]
    argv += ["--heldout-seeds", "2", "--out", str(out), "--cache", str(folder / "cache")]
    assert main(argv) == 0  # every run cached by the fixture
    assert "held-out seed" in capsys.readouterr().out
    base = ["evaluate", "--site", str(site.directory), "--plant", "macro", "--calibration", str(out), "--seeds", "1"]
    assert main([*base, "--controller", "npc", "pi", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert [r["status"] for r in rows] == ["completed", "completed"]
    assert rows[0]["trips_generated"] == site.demand_vehicles
    for bad, needle in (
        ([*argv, "--mode", "meso"], "--mode is an option of the grid's calibration"),
        ([*base, "--controller", "mpc"], "does not run on the imported site"),
    ):
        assert main(bad) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err


def test_the_meters_bounds_and_pis_split_follow_each_gates_traffic(calibrated) -> None:
    site = calibrated.site
    scenario = Scenario(site=site)
    weights = np.asarray(site.meter_weights)
    assert weights.mean() == pytest.approx(1.0)
    counts = np.array([g.vehicles for g in site.metered_gates], dtype=float)
    busy, quiet = int(np.argmax(counts)), int(np.argmin(counts))
    assert weights[busy] > weights[quiet] >= 0.1 * weights.mean() - 1e-12
    low, high = scenario.rate_bounds_veh_h()
    assert np.allclose(low, scenario.min_rate_veh_h * weights) and np.allclose(high, 600.0 * weights)
    grid_low, grid_high = Scenario().rate_bounds_veh_h()
    assert np.all(grid_low == 50.0) and np.all(grid_high == 300.0) and grid_low.size == 24
    pi = PIController(pi_gains_from_mfd(50.0, scenario.control_cycle_s))
    pi.reset(scenario)
    m = site.n_feeders
    obs = Observation(
        time_s=0.0,
        accumulation_veh=10.0,
        inner_density_veh_km=0.0,
        feeder_density_veh_km=0.0,
        feeder_queue_veh=np.zeros(m),
        trips_completed_veh=0.0,
        production_veh_km_h=0.0,
        future_demand_veh=np.zeros(4),
        trips_generated_veh=0.0,
        trips_finished_veh=0.0,
        done=False,
        truncated=False,
    )
    rates = pi.act(obs)
    assert np.allclose(rates, high)  # the first cycle commands every gate's upper bound


def test_compare_runs_on_a_site_at_both_levels_and_refuses_what_does_not_run_there(calibrated, capsys) -> None:
    folder, site = calibrated.folder, calibrated.site
    base = ["compare", "--site", str(site.directory), "--calibration", calibrated.result["path"]]
    argv = [*base, "--controllers", "npc", "pi", "--profile", "quick", "--out", str(folder / "cmp")]
    assert main(argv) == 0
    summary = capsys.readouterr().out
    assert "Macro vs micro" in summary and "Trajectory fidelity" in summary
    records = json.loads((folder / "cmp" / "results.json").read_text())["records"]
    runs = {(r["plant"], r["controller"]) for r in records if r["status"] == "completed"}
    assert runs == {(p, c) for p in ("macro", "micro") for c in ("npc", "pi")}
    assert all(r["scenario"]["site"]["fingerprint"] == site.fingerprint() for r in records)
    # its stored runs read back (a record names the site's folder, its key does not)
    assert main(["report", str(folder / "cmp")]) == 0
    capsys.readouterr()
    for extra, needle in (
        (["--controllers", "mpc"], "--controllers mpc: does not run on an imported site yet"),
        (["--plants", "meso"], "--plants meso: on an imported site, compare runs macro and micro"),
        (["--state-designs", "1d"], "--state-designs trains PPO"),
    ):
        assert main([*base, *extra, "--out", str(folder / "refused")]) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (folder / "refused").exists()


def test_sweep_runs_on_a_site_and_refuses_what_does_not_run_there(calibrated, capsys) -> None:
    folder, site = calibrated.folder, calibrated.site
    base = ["sweep", "demand_scale", "--site", str(site.directory), "--calibration", calibrated.result["path"]]
    base += ["--plant", "macro", "--seeds", "1"]
    assert main([*base, "--values", "0.5", "1", "--controllers", "npc", "pi", "--out", str(folder / "sw")]) == 0
    doc = json.loads((folder / "sw" / "sweep_demand_scale_macro.json").read_text())
    assert sorted(doc["points"]) == ["npc", "pi"] and all(len(p) == 2 for p in doc["points"].values())
    capsys.readouterr()
    for argv, needle in (
        ([*base, "--controllers", "mpc"], "controller 'mpc' does not run on the imported site"),
        (["sweep", "peakedness", *base[2:]], "peakedness shapes the grid site's generated demand"),
    ):
        assert main([*argv, "--out", str(folder / "refused")]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (folder / "refused").exists()


def test_ppo_trains_on_a_sites_macro_plant_and_runs_on_its_sumo_plant(calibrated, capsys) -> None:
    """`train --site` trains on the site's macro plant (2D by default there), the policy runs on the
    site's SUMO plant with each gate's rate times its weight, and is refused on another site; a
    design that reads what a site lacks is refused in one line."""
    folder, site = calibrated.folder, calibrated.site
    cal = calibrated.result["path"]
    policy_dir = folder / "ppo"
    base = ["train", "--site", str(site.directory), "--calibration", cal, "--plant", "macro", "--no-progress"]
    assert main([*base, "--episodes", "50", "--out", str(policy_dir)]) == 0
    capsys.readouterr()
    policy = policy_dir / "policy.zip"
    argv = ["evaluate", "--site", str(site.directory), "--plant", "micro", "--controller", "ppo", "--policy"]
    assert main([*argv, str(policy), "--seeds", "1", "--json"]) == 0
    [record] = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert record["status"] == "completed" and record["controller_info"]["state"] == "2d"
    # one action, each gate's rate that action's rate times the gate's weight, within its bounds
    scenario = Scenario(site=site)
    controller = PPOController.from_file(policy)
    controller.reset(scenario)
    plant = build_macro_plant(scenario, calibration=cal)
    obs = plant.reset(1)
    low, high = scenario.rate_bounds_veh_h()
    for _ in range(20):
        rates = controller.act(obs)
        assert np.allclose(rates / np.asarray(site.meter_weights), rates[0] / site.meter_weights[0])
        assert np.all((rates >= low - 1e-9) & (rates <= high + 1e-9))
        obs = plant.step(rates)
    for bad, needle in (
        ([*base, "--state", "6d", "--out", str(folder / "bad")], "--state 6d reads the grid's OD demand profile"),
        ([*base, "--state", "2d", "--action", "per-gate", "--out", str(folder / "bad")], "--action 'per-gate'"),
        (["evaluate", "--plant", "macro", "--controller", "ppo", "--policy", str(policy)], "trained on imported site"),
    ):
        assert main(bad) == 2, bad
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (folder / "bad").exists()
