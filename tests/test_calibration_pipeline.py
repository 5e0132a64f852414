from __future__ import annotations

import json

import pytest

from calibration.calibrate import calibrate
from calibration.loading import LoadingPlan, loading_jobs
from calibration.targets import TARGETS
from macro import MacroPlant, default_region_model
from macro.calibration_file import load_region_model, resolve
from perimeter_dual.controllers import NoControl
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode
from perimeter_dual.experiments.factory import BUILDERS


@pytest.mark.slow  # about 3.5 min: three receiving structures, an ensemble, the validation and a rerun
@pytest.mark.timeout(1800)
def test_calibrating_the_macro_plant_recovers_its_own_mfd(tmp_path):
    """The whole pipeline (runs in workers, cache, fits, choice, file) on a plant whose MFD is known."""
    s = Scenario()
    plan = LoadingPlan(
        scales=(0.7, 1.0, 1.2), seeds=(1, 2, 3), fixed_rates_veh_h=(100.0,), heldout_seeds=(3,), mode="macro"
    )
    result = calibrate(
        s,
        plan,
        builders=BUILDERS,
        out=tmp_path / "cal.json",
        cache_dir=tmp_path / "cache",
        workers=2,
        figures_dir=tmp_path,
        receiving_evaluations=120,
        ensemble_members=2,
        hysteresis="fading",
    )
    truth = default_region_model()
    fit = result["fit"]
    assert fit["critical_accumulation_veh"] == pytest.approx(truth.critical_accumulation_veh, rel=0.10)
    assert fit["capacity_veh_h"] == pytest.approx(truth.mfd.capacity_veh_h, rel=0.05)
    assert result["model"].trip_length_km == pytest.approx(truth.trip_length_km, rel=0.02)
    assert (tmp_path / "calibration_mfd.png").stat().st_size > 0
    # each branch fitted on its own: the fluid plant has no hysteresis, so both find the same peak
    branches = fit["hysteresis"]
    assert branches["loading"]["critical_accumulation_veh"] == pytest.approx(
        branches["unloading"]["critical_accumulation_veh"], rel=0.25
    )
    model = load_region_model(tmp_path / "cal.json", s)
    # the ensemble: bootstrap refits, each a valid model scored on the held-out runs, kept in the file
    assert len(result["ensemble"]) == 2
    for member in result["ensemble"]:
        assert set(member.drawn_seeds) <= {1, 2} and len(member.drawn_seeds) == 2
        assert set(member.heldout_error) == set(fit["heldout_tts_error"]) == {"fixed 100 veh/h", "npc", "pi"}
        assert member.model.critical_accumulation_veh == pytest.approx(truth.critical_accumulation_veh, rel=0.15)
        assert all(abs(e) < 0.15 for e in member.heldout_error.values()), member.heldout_error
        assert member.model.hysteresis == result["model"].hysteresis  # the point model's unloading branch
    # every sim-to-sim target judged on the held-out seed, the mean errors those of heldout_tts_error
    verdicts = {(v["target"], v["kind"]): v for v in fit["heldout_targets"]}
    assert {t for t, _ in verdicts} == {t for t, *_ in TARGETS}
    for kind, error in fit["heldout_tts_error"].items():
        name = {"npc": "NPC", "pi": "PI"}.get(kind, "fixed-rate")
        assert verdicts[(f"{name} mean TTS", kind)]["measured"] == pytest.approx(error)
    assert all(v["met"] is not None for v in verdicts.values())  # the macro runs keep every series
    stored = resolve(tmp_path / "cal.json", s)
    assert stored.ensemble_models() == tuple(m.model for m in result["ensemble"])
    # the calibrated macro plant predicts the original's TTS under no control
    original = run_episode(MacroPlant(s, truth), NoControl(), 3).tts_h
    calibrated = run_episode(MacroPlant(s, model), NoControl(), 3).tts_h
    assert calibrated == pytest.approx(original, rel=0.15)
    # validation across fidelity on the held-out seed (here the "SUMO" side is the original macro plant)
    from calibration.validate import validate, validation_markdown

    validation = validate(
        s,
        tmp_path / "cal.json",
        builders=BUILDERS,
        seeds=[3],
        mode="macro",
        cache_dir=tmp_path / "cache",
        figures_dir=tmp_path,
    )
    assert (tmp_path / "validation_accumulation.png").stat().st_size > 0
    assert all(e < 0.10 for e in validation["mean_abs_relative_error"].values()), validation
    # and its trajectories: the calibrated model follows the original's accumulation, cycle by cycle
    trajectory = validation["trajectory"]
    assert set(trajectory) == {"npc", "pi"}
    for c, gap in trajectory.items():
        assert gap["accumulation_rmse_veh"] < 0.1 * gap["peak_accumulation_veh_reference"], (c, gap)
        assert (tmp_path / f"validation_trajectory_{c}.png").stat().st_size > 0
    assert "peak inner backlog" in validation_markdown(validation)
    # the cache holds every run: a rerun simulates nothing
    doc = json.loads((tmp_path / "cal.json").read_text())
    assert len(doc["fit"]["loading_runs"]) == len(loading_jobs(s, plan)) + len(plan.seeds)  # + the PI runs
    # replaying its own runs, the receiving fit nearly reproduces them
    assert doc["fit"]["receiving"]["loss"] < 0.01
    # the held-out replay loss chose among three structures, the unloading branch one of them
    structures = doc["fit"]["receiving_structures"]
    assert set(structures) == {"shared", "inner-separate", "hysteresis"}
    assert sum(s["chosen"] for s in structures.values()) == 1
    chosen = next(name for name, s in structures.items() if s["chosen"])
    assert (doc["region_model"].get("hysteresis") is not None) == (chosen == "hysteresis")
    again = calibrate(
        s,
        plan,
        builders=BUILDERS,
        ensemble_members=0,
        out=tmp_path / "cal2.json",
        cache_dir=tmp_path / "cache",
        workers=2,
        receiving_evaluations=40,
    )
    assert again["fit"]["critical_accumulation_veh"] == fit["critical_accumulation_veh"]
    assert set(again["fit"]["receiving_structures"]) == {"shared", "inner-separate"}  # as the shipped file was made


def test_loading_plan_validation():
    with pytest.raises(ValueError, match="heldout_seeds"):
        LoadingPlan(seeds=(1, 2), heldout_seeds=(1, 2))
    with pytest.raises(ValueError, match="mode"):
        LoadingPlan(mode="aimsun")
    with pytest.raises(ValueError, match="scales"):
        LoadingPlan(scales=(0.0,))


@pytest.mark.slow  # 41 s here: the shared structure's 32-point starting grid alone is 32 replays
def test_cli_calibrate_writes_the_file_and_prints_the_fit(tmp_path, capsys):
    """The command's success path (macro self-check plan): the file, the figure and the fit table."""
    from perimeter_dual.cli import main

    out = tmp_path / "cal.json"
    argv = ["calibrate", "--mode", "macro", "--scales", "0.8", "--seeds", "1", "2", "--heldout-seeds", "2"]
    assert (
        main([*argv, "--out", str(out), "--no-validate", "--ensemble-members", "1", "--receiving-evaluations", "12"])
        == 0
    )
    printed = capsys.readouterr().out
    assert out.is_file() and (tmp_path / "calibration_mfd.png").is_file()
    assert "(chosen)" in printed and "| form | R2 |" in printed
    assert "| point model | all fitting seeds |" in printed and "| member 0 | 1 |" in printed
    assert "receiving structure by held-out replay loss: shared" in printed
    assert "| PI peak inner backlog | pi |" in printed and "| NPC worst run TTS | npc |" in printed
    assert load_region_model(out, Scenario()).critical_accumulation_veh > 0


def test_calibration_builds_through_the_builders_it_is_given():
    """Calibration builds no plant or controller itself: the composition root hands its builders down."""
    import dataclasses

    from calibration.receiving import simulate_loading_tts

    built = []

    def batch_plant(scenario, calibration):
        built.append(calibration)
        return BUILDERS.batch_macro_plant(scenario, calibration)

    builders = dataclasses.replace(BUILDERS, batch_macro_plant=batch_plant)
    s = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0)
    job = next(
        j
        for j in loading_jobs(s, LoadingPlan(seeds=(1, 2), heldout_seeds=(2,), mode="macro"))
        if j["controller"] == "fixed"
    )
    model = default_region_model()
    inside, outside = simulate_loading_tts(model, job, [1, 2], builders)
    assert built == [model]
    assert inside.shape == outside.shape == (2,)
    pi = builders.loading_controller({**job, "controller": "pi", "pi_setpoint_veh": 900.0})
    assert pi.gains.setpoint_veh == 900.0


def test_a_calibration_without_an_ensemble_says_how_to_get_one(tmp_path):
    """A format-1 file (made before ensembles) is read as one without; training across it is refused clearly."""
    shipped = resolve("shipped", Scenario())
    doc = json.loads(shipped.path.read_text())
    doc["format_version"] = 1
    doc.pop("ensemble", None)
    old = tmp_path / "old.json"
    old.write_text(json.dumps(doc))
    migrated = resolve(old, Scenario())
    assert migrated.model == shipped.model and migrated.ensemble == ()
    with pytest.raises(ValueError, match=r"holds no ensemble.*rerun `perimeter-dual calibrate`"):
        migrated.ensemble_models()
    doc["format_version"] = 2
    doc["ensemble"] = [{"drawn_seeds": [1]}]
    old.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="'ensemble' must be a list of"):
        resolve(old, Scenario())
