"""Issue 33, the second probe: the inputs it found accepted in silence, each now one clear line.

Each refusal names the field and what is allowed, and nothing is written: a refused command
leaves no folder behind.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from macro.calibration_file import SHIPPED_CALIBRATION, read_calibration, resolve
from macro.ntm import default_region_model
from perimeter_dual.cli import EXIT_ERROR, main
from perimeter_dual.core import Scenario
from perimeter_dual.core.registry import build_controller
from perimeter_dual.core.site import GridSite
from perimeter_dual.experiments.executor import run_spec
from perimeter_dual.experiments.factory import RunSpec

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)


def _one_line(capsys, *needles):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("perimeter-dual: error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err


# Row 6: --state-designs that would be trained and run, then shown in no table, or dropped.
@pytest.mark.parametrize(
    ("argv", "why"),
    [
        (["--plants", "macro", "--state-designs", "1d"], "Table I compares designs, so name at least two"),
        (["--plants", "macro", "--controllers", "npc", "ppo", "--state-designs", "6d"], "name at least two"),
        (["--plants", "micro", "--state-designs", "1d", "6d"], "state-design plants ['macro'], and the comparison"),
    ],
)
def test_compare_refuses_state_designs_it_would_not_tabulate(tmp_path, capsys, argv, why):
    out = tmp_path / "cmp"
    assert main(["compare", *argv, "--out", str(out)]) == EXIT_ERROR
    _one_line(capsys, "--state-designs", why)
    assert not out.exists()


def _shipped_calibration() -> dict:
    return json.loads(SHIPPED_CALIBRATION.read_text())


def _write_calibration(tmp_path, doc: dict | str) -> str:
    path = tmp_path / "cal.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return str(path)


# Row 12: a jam accumulation the site's links cannot hold.
@pytest.mark.parametrize("member", [False, True])
def test_a_calibration_whose_jam_lies_past_the_site_storage_is_refused(tmp_path, member):
    doc = _shipped_calibration()
    if member:
        doc = {**doc, "format_version": 3, "ensemble": [{"region_model": dict(doc["region_model"])}]}
        model, field = doc["ensemble"][0]["region_model"], "ensemble[0].region_model"
    else:
        model, field = doc["region_model"], "region_model"
    model["jam_accumulation_veh"] = 6000.0
    storage = Scenario().site.region_storage_veh
    with pytest.raises(ValueError, match=rf"{re.escape(field)}.jam_accumulation_veh is 6000 veh; allowed: at most "):
        resolve(_write_calibration(tmp_path, doc), Scenario())
    model["jam_accumulation_veh"] = storage  # at the storage: held
    resolved = resolve(_write_calibration(tmp_path, doc), Scenario())
    assert (resolved.ensemble[0] if member else resolved.model).jam_accumulation_veh == storage


def test_the_cli_refuses_a_calibration_past_the_site_storage_in_one_line(tmp_path, capsys):
    doc = _shipped_calibration()
    doc["region_model"]["jam_accumulation_veh"] = 1e6
    path = _write_calibration(tmp_path, doc)
    assert main(["evaluate", "--controller", "pi", "--seeds", "1", "--calibration", path]) == EXIT_ERROR
    _one_line(capsys, path, "region_model.jam_accumulation_veh is 1e+06 veh", "region storage 5440 veh")


# Row 13: the placeholder model on another site than the study's grid.
@pytest.mark.parametrize("blocks", [1, 3, 8])
def test_the_placeholder_on_another_site_is_scaled_to_its_storage(blocks):
    site = GridSite(grid_blocks=blocks)
    scenario = Scenario(site=site, demand_scale=0.05)  # a demand the smallest grid can take
    factor = site.region_storage_veh / Scenario().site.region_storage_veh
    resolved = resolve(None, scenario)
    model, study = resolved.model, default_region_model()
    assert resolved.sha256 == "placeholder-site-scaled" and "scaled to this site" in model.provenance
    assert model.jam_accumulation_veh == pytest.approx(study.jam_accumulation_veh * factor)
    assert model.jam_accumulation_veh <= site.region_storage_veh
    assert model.critical_accumulation_veh == pytest.approx(study.critical_accumulation_veh * factor)
    assert model.mfd.capacity_veh_h == pytest.approx(study.mfd.capacity_veh_h * factor)
    spec = RunSpec("macro", "npc", 1, scenario.to_dict())
    assert spec.store_spec()["file_sha256"]["calibration"] == "placeholder-site-scaled"  # keyed apart


def test_the_placeholder_on_the_study_grid_is_unchanged():
    resolved = resolve("placeholder", Scenario())
    assert resolved.sha256 == "placeholder" and resolved.model == default_region_model()


# Row 17: unknown or repeated keys in a calibration file.
def test_a_calibration_with_an_unknown_top_level_field_is_refused(tmp_path):
    path = _write_calibration(tmp_path, {**_shipped_calibration(), "notes": "edited"})
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['notes'\]; allowed: \['format', 'format_version'"):
        read_calibration(path)


@pytest.mark.parametrize("where", ["top", "region_model"])
def test_a_calibration_with_a_key_twice_is_refused(tmp_path, where):
    text = json.dumps(_shipped_calibration())
    if where == "top":
        text = text[:-1] + ', "region_model": {}}'  # json.loads alone keeps the last one
    else:
        text = text.replace('"region_model": {', '"region_model": {"trip_length_km": 9.0, ', 1)
    path = _write_calibration(tmp_path, text)
    key = "region_model" if where == "top" else "trip_length_km"
    with pytest.raises(ValueError, match=rf"the key '{key}' appears twice in one object; allowed: each key once"):
        resolve(path, Scenario())


# Row 15: a demand that no network of the site can hold.
def test_a_demand_past_what_the_site_can_take_is_refused_with_the_bound():
    with pytest.raises(ValueError, match=r"Scenario.demand_scale must be at most 9.2 on this site .* got 10000.0$"):
        Scenario(demand_scale=1e4)
    assert Scenario(demand_scale=9.0).total_trips == 153000.0  # 10 storages per 15 min: held
    small = GridSite(grid_blocks=2, n_inner_od_points=10)
    with pytest.raises(ValueError, match=r"at most 1.84 .* region's storage of 1088 veh at jam"):
        Scenario(site=small, demand_scale=2.0)
    long = {"n_demand_intervals": 600, "peakedness": 1.0, "demand_duration_s": 6e5, "episode_cap_s": 6e5}
    with pytest.raises(ValueError, match=r"at most 117.6 \(3.4e\+06 expected trips; allowed: at most 2e\+06 per"):
        Scenario(demand_scale=200.0, **long)


def test_the_cli_refuses_a_demand_past_the_site_in_one_line(capsys):
    assert main(["evaluate", "--controller", "npc", "--seeds", "1", "--demand-scale", "10000"]) == EXIT_ERROR
    _one_line(capsys, "demand_scale must be at most 9.2", "storage of 5440 veh")


# Row 18: a calibration given to what reads none.
def test_a_controller_that_reads_no_calibration_refuses_one():
    for name in ("npc", "fixed", "ppo"):
        with pytest.raises(ValueError, match=rf"controller '{name}' reads no calibration .*; got 'shipped': pass None"):
            build_controller(name, Scenario(), calibration="shipped")
    assert build_controller("pi", Scenario(), calibration="shipped").name == "pi"


def test_a_run_whose_plant_and_controller_read_no_calibration_records_none():
    scenario = Scenario().to_dict()
    assert RunSpec("micro", "npc", 1, scenario, "shipped").calibration is None  # SUMO and npc: nothing reads it
    assert RunSpec("micro", "pi", 1, scenario, "shipped").calibration == "shipped"  # PI's set-point
    assert RunSpec("macro", "npc", 1, scenario, "placeholder").calibration == "placeholder"  # the plant's model
    record = run_spec(RunSpec("macro", "npc", 1, SMALL.to_dict(), "placeholder"), with_series=False)
    assert record.calibration == "placeholder" and record.is_complete


@pytest.mark.parametrize(
    ("argv", "why"),
    [
        (["evaluate", "--plant", "micro", "--controller", "npc", "fixed", "--seeds", "1"], "controller(s) npc, fixed"),
        (["train", "--plant", "micro", "--episodes", "1", "--no-progress"], "plant micro takes none, nor does"),
    ],
)
def test_the_cli_refuses_a_calibration_no_run_reads(tmp_path, capsys, argv, why):
    out = ["--out", str(tmp_path / "run")] if argv[0] == "train" else []
    assert main([*argv, *out, "--calibration", "shipped"]) == EXIT_ERROR
    _one_line(capsys, "--calibration shipped: no run here reads it", why)
    assert not (tmp_path / "run").exists()


# A refused training writes nothing: no folder, no lock, no config.
@pytest.mark.parametrize(
    ("flags", "why"),
    [
        (["--stop-after", "0"], "--stop-after must be an integer >= 1"),  # refused by the config
        (["--calibration", "no-such-calibration.json"], "no-such-calibration.json: cannot be read"),  # by the setup
    ],
)
def test_a_refused_training_leaves_no_folder(tmp_path, capsys, flags, why):
    out = tmp_path / "runs" / "ppo"
    assert main(["train", *flags, "--no-progress", "--out", str(out)]) == EXIT_ERROR
    _one_line(capsys, why)
    assert list(tmp_path.iterdir()) == []


def test_a_training_refused_in_its_setup_leaves_a_given_folder_as_it_was(tmp_path):
    from perimeter_dual.rl.config import TrainConfig
    from perimeter_dual.rl.trainer import Trainer

    (tmp_path / "notes.txt").write_text("mine\n")
    with pytest.raises(ValueError, match="cannot be read"):
        Trainer(TrainConfig(out_dir=tmp_path, calibration=tmp_path / "missing.json")).train()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


# Row 19: a run's controller options checked where the run is described, not where it starts.
@pytest.mark.parametrize(
    ("controller", "options", "why"),
    [
        ("fixed", {"rate_veh_h": 1e4}, "controller 'fixed': option rate_veh_h must be in [50.0, 300.0]; got 10000.0"),
        (
            "mpc",
            {"horizon": 3},
            "'mpc' takes no option(s) ['horizon']; allowed: accumulation_correction",
        ),
        ("mpc", {"horizon_cycles": 10_000}, "option horizon_cycles must be <= 188, the episode's control cycles"),
        ("pi", {"setpoint_fraction": -1}, "controller 'pi': option setpoint_fraction must be a finite number > 0.0"),
        ("pi-balanced", {"setpoint_veh": 1e6}, "option setpoint_veh must be in (0.0, 5440.0]"),
        ("mpc-gates", {"spillback_weight": -1}, "option spillback_weight must be a finite number >= 0.0"),
        ("npc", {"gain": 1}, "'npc' takes no option(s) ['gain']; allowed: none"),
        ("ppo", {}, "controller 'ppo' needs a policy file: option policy (--policy FILE)"),
        ("ppo", {"policy": "p.zip", "state": "1d"}, "'ppo' takes no option(s) ['state']; allowed: policy"),
    ],
)
def test_a_run_spec_refuses_bad_controller_options_when_it_is_made(controller, options, why):
    with pytest.raises(ValueError) as info:
        RunSpec("macro", controller, 1, Scenario().to_dict(), None, options)
    assert why in str(info.value), info.value


def test_a_run_spec_checks_options_without_importing_a_solver_or_a_policy():
    code = (
        "import sys; from perimeter_dual.core import Scenario; from perimeter_dual.experiments.factory import RunSpec; "
        "RunSpec('macro', 'mpc', 1, Scenario().to_dict(), None, {'horizon_cycles': 10}); "
        "RunSpec('micro', 'ppo', 1, Scenario().to_dict(), None, {'policy': 'moved.zip'}); "
        "print(sorted(m for m in ('casadi', 'torch', 'libsumo') if m in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "[]\n"


# Row 16, the run folder's side: a train_config.json edited so that another training may resume.
@pytest.mark.parametrize(
    ("edit", "why"),
    [
        (lambda doc: doc.update(gamma=0.5), "train_config.json is not the config written (config_sha256 differs"),
        (lambda doc: doc.pop("config_sha256"), "train_config.json is not the config written (it has no config_sha256"),
    ],
)
def test_a_run_folder_whose_config_was_edited_is_not_resumed(tmp_path, edit, why):
    from perimeter_dual.rl.checkpoint import CONFIG_FILE, check_folder_config

    record = {"gamma": 0.9, "seed": 1, "episodes": 10}
    check_folder_config(tmp_path, record, resuming=False)
    check_folder_config(tmp_path, {**record, "episodes": 20}, resuming=True)  # as written: a larger budget goes on
    path = tmp_path / CONFIG_FILE
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=re.escape(why)):
        check_folder_config(tmp_path, {**record, "gamma": 0.5}, resuming=True)


def test_a_comparison_without_table_i_records_no_state_designs(tmp_path):
    """Row 6: the manifest names the designs that ran, not every design there is."""
    from perimeter_dual.experiments.compare import Profile, compare

    profile = Profile("test", macro_seeds=(1,), sumo_seeds=())
    compare(tmp_path, scenario=SMALL, plants=["macro"], controllers=["npc"], profile=profile)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["state_designs"] == [] and manifest["profile_seeds"] == {"macro": [1]}
