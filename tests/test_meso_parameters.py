"""SUMO meso as the middle rung: its parameters reach SUMO, are validated, key every meso run,
and the shipped meso calibration is a valid file the plant runs by default."""

from __future__ import annotations

import json
import re

import pytest

import micro.meso as meso_module
from calibration.meso import MesoFitPlan, meso_parameters
from micro import MesoParameters, MicroOptions, MicroPlant, shipped_meso_parameters, write_episode_files
from micro.meso import SHIPPED_MESO_FILE, SUMO_DEFAULTS, read_meso_file
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode
from perimeter_dual.core.site import GridSite
from perimeter_dual.experiments.factory import RunSpec, build_controller

SMALL = Scenario(
    name="micro-test", site=GridSite(grid_blocks=2, n_inner_od_points=10), demand_scale=0.05, episode_cap_s=3 * 3600.0
)


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"tauff_s": -1.0}, "tauff_s must be > 0"),
        ({"taujj_s": float("nan")}, "taujj_s must be a finite number"),
        ({"jam_threshold": 1.5}, "jam_threshold must be -1 or in (0, 1)"),
        ({"minor_penalty_s": -2.0}, "minor_penalty_s must be >= 0"),
        ({"edge_length_m": True}, "edge_length_m must be a finite number"),
        ({"lane_queue": 1}, "lane_queue must be true or false; got 1"),
        ({"recheck_s": -1.0}, "recheck_s must be >= 0; got -1.0"),
    ],
)
def test_bad_meso_parameters_name_the_field(changes, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        MesoParameters(**changes)
    with pytest.raises(ValueError, match=r"plant_options\.meso: "):
        RunSpec("meso", "npc", 1, SMALL.to_dict(), plant_options={"meso": {**SUMO_DEFAULTS.to_dict(), **changes}})


def test_from_dict_refuses_unknown_fields_and_the_factors_scale_the_right_headways():
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['tau'\]"):
        MesoParameters.from_dict({"tau": 1.0})
    p = meso_parameters(1.1, 1.3)
    assert p.tauff_s == pytest.approx(1.13 * 1.1) and p.taufj_s == pytest.approx(1.13 * 1.1)
    assert p.taujf_s == pytest.approx(1.73 * 1.3) and p.taujj_s == pytest.approx(1.4 * 1.3)
    assert p.fingerprint() == MesoParameters.from_dict(p.to_dict()).fingerprint() != SUMO_DEFAULTS.fingerprint()
    assert p.jam_threshold == -1.0 and meso_parameters(1.1, 1.3, 0.4).jam_threshold == 0.4
    with pytest.raises(ValueError, match="overlap"):
        MesoFitPlan(fit_seeds=(1, 2), heldout_seeds=(2, 3))
    with pytest.raises(ValueError, match=r"MesoFitPlan\.jam_thresholds must be -1 or in \(0, 1\); got \(1\.5,\)"):
        MesoFitPlan(jam_thresholds=(1.5,))
    with pytest.raises(ValueError, match=r"MesoFitPlan\.rechecks_s must be finite numbers >= 0; got \(-1\.0,\)"):
        MesoFitPlan(rechecks_s=(-1.0,))
    assert meso_parameters(1.1, 1.3, 0.4, 2.0).recheck_s == 2.0 and meso_parameters(1.1, 1.3).recheck_s == 0.0
    with pytest.raises(ValueError, match="loading and check_loading seeds overlap"):
        MesoFitPlan(check_loading=MesoFitPlan().loading)


@pytest.mark.micro
def test_the_meso_plant_hands_its_parameters_to_sumo_and_micro_ignores_them(tmp_path):
    p = meso_parameters(1.2, 1.4)
    options = MicroOptions(meso=p)
    meso_args = write_episode_files(SMALL, 1, mode="meso", options=options, directory=tmp_path / "m").sumo_args
    micro_args = write_episode_files(SMALL, 1, mode="micro", options=options, directory=tmp_path / "u").sumo_args
    assert meso_args[meso_args.index("--meso-taujj") + 1] == f"{p.taujj_s:g}"
    assert "--meso-taujj" not in micro_args
    default_args = write_episode_files(SMALL, 1, mode="meso", directory=tmp_path / "d").sumo_args
    assert default_args[default_args.index("--meso-tauff") + 1] == f"{shipped_meso_parameters().tauff_s:g}"


@pytest.mark.micro
def test_lane_queues_reach_sumo_only_where_set_and_key_only_those_runs(tmp_path):
    lanes = MesoParameters(lane_queue=True)
    args = write_episode_files(SMALL, 1, mode="meso", options=MicroOptions(meso=lanes), directory=tmp_path / "l")
    assert args.sumo_args[args.sumo_args.index("--meso-lane-queue") + 1] == "true"
    default_args = write_episode_files(SMALL, 1, mode="meso", directory=tmp_path / "d").sumo_args
    assert "--meso-lane-queue" not in default_args
    assert "lane_queue" not in SUMO_DEFAULTS.to_dict() and lanes.to_dict()["lane_queue"] is True
    assert MesoParameters.from_dict(lanes.to_dict()) == lanes
    assert lanes.fingerprint() != SUMO_DEFAULTS.fingerprint()
    assert lanes.scaled_headways(1.2, 1.0).lane_queue


@pytest.mark.micro
def test_a_recheck_reaches_sumo_only_where_set_and_keys_only_those_runs(tmp_path):
    recheck = MesoParameters(recheck_s=2.0)
    args = write_episode_files(SMALL, 1, mode="meso", options=MicroOptions(meso=recheck), directory=tmp_path / "r")
    assert args.sumo_args[args.sumo_args.index("--meso-recheck") + 1] == "2"
    default_args = write_episode_files(SMALL, 1, mode="meso", directory=tmp_path / "d").sumo_args
    assert "--meso-recheck" not in default_args
    assert "recheck_s" not in SUMO_DEFAULTS.to_dict() and recheck.to_dict()["recheck_s"] == 2.0
    assert MesoParameters.from_dict(recheck.to_dict()) == recheck
    assert len({recheck.fingerprint(), SUMO_DEFAULTS.fingerprint(), MesoParameters(recheck_s=1).fingerprint()}) == 3
    assert recheck.scaled_headways(1.2, 1.0).recheck_s == 2.0


@pytest.mark.micro
def test_a_meso_teleport_time_reaches_sumo_only_in_meso_and_keys_only_those_runs(tmp_path):
    quick = MesoParameters(time_to_teleport_s=90.0)
    options = MicroOptions(meso=quick, time_to_teleport_s=300.0)
    args = write_episode_files(SMALL, 1, mode="meso", options=options, directory=tmp_path / "t").sumo_args
    assert args[args.index("--time-to-teleport") + 1] == "90"
    micro_args = write_episode_files(SMALL, 1, mode="micro", options=options, directory=tmp_path / "u").sumo_args
    assert micro_args[micro_args.index("--time-to-teleport") + 1] == "300"
    plain = MicroOptions(meso=SUMO_DEFAULTS)
    plain_args = write_episode_files(SMALL, 1, mode="meso", options=plain, directory=tmp_path / "p").sumo_args
    assert plain_args[plain_args.index("--time-to-teleport") + 1] == "300"
    assert "time_to_teleport_s" not in SUMO_DEFAULTS.to_dict() and quick.to_dict()["time_to_teleport_s"] == 90.0
    assert MesoParameters.from_dict(quick.to_dict()) == quick and quick.fingerprint() != SUMO_DEFAULTS.fingerprint()
    assert quick.scaled_headways(1.2, 1.0).time_to_teleport_s == 90.0
    for bad in (0.0, -5.0, float("nan"), "60"):
        with pytest.raises(ValueError, match="time_to_teleport_s must be"):
            MesoParameters(time_to_teleport_s=bad)


@pytest.mark.micro
def test_slower_meso_headways_make_a_slower_meso_episode():
    pi = build_controller("pi", SMALL)
    tts = {}
    for factor in (1.0, 1.5):
        plant = MicroPlant(SMALL, mode="meso", options=MicroOptions(meso=SUMO_DEFAULTS.scaled_headways(factor, factor)))
        tts[factor] = run_episode(plant, pi, 1).summary.tts_h
    assert tts[1.5] > tts[1.0] > 0


def test_meso_runs_are_keyed_by_their_parameters_and_default_runs_keep_their_keys():
    scenario = SMALL.to_dict()
    default = RunSpec("meso", "npc", 1, scenario)
    assert "plant_options" not in default.to_dict()  # the keys of runs stored before stay
    custom = RunSpec("meso", "npc", 1, scenario, plant_options={"meso": meso_parameters(1.1, 1.3).to_dict()})
    other = RunSpec("meso", "npc", 1, scenario, plant_options={"meso": meso_parameters(1.1, 1.2).to_dict()})
    assert len({default.key(), custom.key(), other.key()}) == 3
    assert default.store_spec()["versions"]["meso_shipped"] == shipped_meso_parameters().fingerprint()
    assert "meso_shipped" not in RunSpec("micro", "npc", 1, scenario).store_spec()["versions"]
    with pytest.raises(ValueError, match="only 'meso' \\(on plant 'meso'\\)"):
        RunSpec("micro", "npc", 1, scenario, plant_options={"meso": SUMO_DEFAULTS.to_dict()})


def test_the_shipped_meso_file_is_the_plants_default_and_a_recalibration_rekeys_meso(tmp_path, monkeypatch):
    parameters, doc = read_meso_file(SHIPPED_MESO_FILE)
    assert parameters == shipped_meso_parameters() != SUMO_DEFAULTS
    assert set(doc["verdicts"]) == {"heldout_tts_npc", "heldout_tts_pi", "critical_accumulation"}
    assert {"eclipse-sumo", "perimeter-dual"} <= set(doc["versions"])
    before = RunSpec("meso", "pi", 1, SMALL.to_dict()).key()
    copy = tmp_path / "meso.json"
    copy.write_text(json.dumps({**doc, "parameters": meso_parameters(1.0, 1.0).to_dict()}))
    monkeypatch.setattr(meso_module, "SHIPPED_MESO_FILE", copy)
    shipped_meso_parameters.cache_clear()
    try:
        assert RunSpec("meso", "pi", 1, SMALL.to_dict()).key() != before
    finally:
        shipped_meso_parameters.cache_clear()


def test_a_meso_plans_loading_jobs_carry_the_parameters_tried_without_reading_the_shipped_file(tmp_path, monkeypatch):
    from calibration.loading import loading_jobs

    plan = MesoFitPlan().loading
    bad = tmp_path / "old.json"
    bad.write_text('{"format": "perimeter-dual-meso", "format_version": 1}')
    monkeypatch.setattr(meso_module, "SHIPPED_MESO_FILE", bad)
    shipped_meso_parameters.cache_clear()
    try:
        tried = meso_parameters(1.1, 1.3, 0.4)
        jobs = loading_jobs(SMALL, plan, tried)
        assert jobs and all(job["meso"] == tried.to_dict() for job in jobs)
        with pytest.raises(ValueError, match="format_version must be 2"):
            loading_jobs(SMALL, plan)  # without parameters a meso plan reads the shipped file
    finally:
        shipped_meso_parameters.cache_clear()


def test_a_calibration_episode_without_control_is_the_loading_run_at_scale_one_one_job():
    from calibration.loading import LoadingPlan, loading_job, loading_jobs
    from calibration.meso import episode_jobs

    tried = meso_parameters(1.1, 1.3, 0.4, 2.0)
    plan = LoadingPlan(scales=(1.0,), seeds=(1, 2), heldout_seeds=(2,), mode="meso")
    loading = loading_jobs(SMALL, plan, tried)
    npc, pi = episode_jobs(SMALL, "meso", (1,), 900.04, tried)
    assert npc == next(j for j in loading if j["seed"] == 1 and j["controller"] == "npc")
    assert "pi_setpoint_veh" not in npc and pi["pi_setpoint_veh"] == 900.0 and pi["meso"] == tried.to_dict()
    with pytest.raises(ValueError, match="controller 'pi' needs pi_setpoint_veh"):
        loading_job(SMALL, "meso", 1, "pi", meso=tried)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("not json", "not a readable meso calibration file"),
        ('{"format": "perimeter-dual-calibration"}', "format must be 'perimeter-dual-meso'"),
        ('{"format": "perimeter-dual-meso", "format_version": 1}', "format_version must be 2; got 1 (recalibrate"),
        ('{"format": "perimeter-dual-meso", "format_version": 2, "parameters": {"tauff_s": 0}}', "tauff_s must be > 0"),
    ],
)
def test_a_meso_file_that_is_not_one_is_named(tmp_path, content, needle):
    path = tmp_path / "meso.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=str(path)) as info:
        read_meso_file(path)
    assert needle in str(info.value)


@pytest.mark.micro
@pytest.mark.slow  # about 50 SUMO meso episodes
@pytest.mark.timeout(1200)
def test_the_meso_calibration_runs_end_to_end_on_real_plants_and_resumes_from_its_cache(tmp_path, capsys):
    from calibration.loading import LoadingPlan
    from calibration.meso import calibrate_meso, meso_markdown, write_meso_file
    from perimeter_dual.core.versions import versions
    from perimeter_dual.experiments.factory import BUILDERS

    plan = MesoFitPlan(
        fit_seeds=(1,),
        heldout_seeds=(2,),
        free_factors=(1.0,),
        jam_factors=(1.3,),
        jam_thresholds=(-1.0, 0.4),
        rechecks_s=(0.0, 2.0),
        loading=LoadingPlan(scales=(1.0, 2.0), seeds=(1, 2), heldout_seeds=(2,), mode="meso"),
        check_loading=LoadingPlan(scales=(1.0, 2.0), seeds=(3, 4), heldout_seeds=(4,), mode="meso"),
    )
    kwargs = {"builders": BUILDERS, "micro_critical_accumulation_veh": 40.0, "cache_dir": tmp_path / "runs"}
    result = calibrate_meso(SMALL, plan, **kwargs)
    grid = result["grid"]
    points = [(g["free"], g["jam"], g["jam_threshold"], g["recheck_s"]) for g in grid]
    assert points == [(1.0, 1.3, -1.0, 0.0), (1.0, 1.3, -1.0, 2.0), (1.0, 1.3, 0.4, 0.0), (1.0, 1.3, 0.4, 2.0)]
    # the jam threshold changes meso's dynamics, and each point's loss sums its three squared errors
    assert grid[0]["fit_errors"] != grid[2]["fit_errors"]
    assert all(g["loss"] == pytest.approx(sum(e * e for e in g["fit_errors"].values())) for g in grid)
    best = min(grid, key=lambda g: g["loss"])
    factors = ("free", "jam", "jam_threshold", "recheck_s")
    assert result["factors"] == {name: best[name] for name in factors}
    assert set(result["heldout_tts_error"]) == {"npc", "pi"} and result["mfd"]["critical_accumulation_veh"] > 0
    assert result["verdicts"]["critical_accumulation"] == (abs(result["mfd"]["error"]) <= 0.10)
    parameters, doc = read_meso_file(write_meso_file(tmp_path / "meso.json", result, versions()))
    assert parameters == meso_parameters(*(best[name] for name in factors))
    assert doc["grid"] == result["grid"]
    assert "| critical accumulation [veh] |" in meso_markdown(result)
    capsys.readouterr()
    assert calibrate_meso(SMALL, plan, **kwargs) == result  # every episode from the cache
    planned = [line for line in capsys.readouterr().err.splitlines() if line.startswith("loading runs:")]
    assert planned and all(line.endswith(" 0 to simulate") for line in planned), planned


def test_the_committed_meso_tables_are_the_shipped_files():
    from pathlib import Path

    from calibration.meso import meso_markdown

    committed = Path(__file__).resolve().parents[1] / "docs" / "results" / "meso" / "meso_calibration.md"
    assert committed.read_text() == meso_markdown(read_meso_file(SHIPPED_MESO_FILE)[1]), (
        "regenerate docs/results/meso/meso_calibration.md with the command in docs/results/README.md"
    )


def test_the_held_out_error_interval_is_the_seed_paired_difference_over_micros_mean():
    import math

    from calibration.meso import error_interval

    micro = {"1": 100.0, "2": 100.0, "3": 100.0, "4": 500.0}  # seed 4: meso did not run it
    low, high = error_interval({"1": 110.0, "2": 90.0, "3": 130.0}, micro)
    half = 4.302652729911275 * 20.0 / math.sqrt(3.0)  # t(0.975, 2 dof) x sd of (+10, -10, +30) / sqrt(3)
    assert (low, high) == pytest.approx(((10.0 - half) / 100.0, (10.0 + half) / 100.0))
    assert all(math.isnan(b) for b in error_interval({"1": 110.0}, micro))
