from __future__ import annotations

import csv
import hashlib
import json
import math
import statistics

import pytest

from perimeter_dual.cli import build_parser, main
from perimeter_dual.cli.options import controller_options
from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.compare import PROFILES, STATE_DESIGNS, Profile, compare
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec, build_controller
from perimeter_dual.experiments.tables import controller_label, group_tts, paired_table

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)


def _specs(seeds):
    return [RunSpec("macro", c, s, SMALL.to_dict()) for c in ("npc", "pi") for s in seeds]


def test_interrupted_sweep_resumes_without_rerunning(tmp_path):
    store = ResultStore(tmp_path)
    specs = _specs([1, 2, 3])
    seen = []

    def stop_after_two(spec, record, done, total):
        seen.append(spec)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_specs(specs, store=store, on_done=stop_after_two)
    assert len(store.records()) == 2
    ran = []
    records = run_specs(specs, store=store, on_done=lambda spec, r, d, t: ran.append(spec))
    assert len(ran) == len(specs) - 2  # nothing run twice
    assert len(records) == len(specs) and len(store.records()) == len(specs)
    assert all(math.isfinite(r.tts_h) for r in records)


def test_parallel_workers_agree_with_serial(tmp_path):
    specs = _specs([1, 2])
    serial = run_specs(specs, workers=1)
    parallel = run_specs(specs, workers=2, in_process=False)
    for a, b in zip(serial, parallel):
        assert a.tts_h == b.tts_h
        assert json.dumps(a.series.to_dict()) == json.dumps(b.series.to_dict())  # NaN-aware: NPC has no rate


def test_worker_failure_and_timeout_are_reported_not_hung():
    # the controller builds (NPC reads no calibration), the plant fails inside the worker
    bad = RunSpec("macro", "npc", 1, SMALL.to_dict(), calibration="/nonexistent/cal.json")
    [record] = run_specs([bad], workers=1, in_process=False)
    assert record.status == "failed" and "cannot be read" in record.message
    [slow] = run_specs([RunSpec("macro", "npc", 1, Scenario().to_dict())], in_process=False, timeout_s=0.01)
    assert slow.status == "failed" and "time limit" in slow.message


def test_bad_controller_options_fail_before_any_worker_starts():
    with pytest.raises(ValueError, match="cannot be read"):
        run_specs([RunSpec("micro", "pi", 1, SMALL.to_dict(), calibration="/nonexistent/cal.json")], workers=2)


def test_run_spec_and_factory_validation():
    with pytest.raises(ValueError, match=r"unknown controller 'ppo2'; allowed: npc"):
        RunSpec("macro", "ppo2", 1, SMALL.to_dict())
    with pytest.raises(ValueError, match=r"unknown plant 'aimsun'; allowed: macro, micro, meso"):
        RunSpec("aimsun", "pi", 1, SMALL.to_dict())
    with pytest.raises(ValueError, match="takes no option"):
        build_controller("npc", SMALL, options={"rate_veh_h": 1})


def test_every_record_carries_versions_and_keys():
    [record] = run_specs([RunSpec("macro", "pi", 2, SMALL.to_dict())])
    for key in (
        "plant",
        "controller",
        "seed",
        "tts_h",
        "tts_inside_h",
        "tts_outside_h",
        "trips_generated",
        "trips_completed",
        "teleports",
        "versions",
    ):
        assert key in record.to_json()
    assert record.tts_h == pytest.approx(record.tts_inside_h + record.tts_outside_h)
    assert record.key == RunSpec("macro", "pi", 2, SMALL.to_dict()).key()
    assert {"perimeter-dual", "numpy", "eclipse-sumo", "casadi", "stable-baselines3", "torch"} <= set(record.versions)


def test_compare_writes_tables_and_figures(tmp_path):
    profile = PROFILES["quick"].__class__("test", macro_seeds=(1, 2), sumo_seeds=())
    result = compare(tmp_path, scenario=SMALL, plants=["macro"], controllers=["npc", "pi", "fixed"], profile=profile)
    for name in (
        "tables/tts_macro.md",
        "tables/tts_macro.csv",
        "tables/inside_outside_macro.md",
        "tables/paired_pi_macro.md",
        "tables/fidelity.md",
        "figures/time_series_macro.png",
        "figures/mfd_macro.png",
        "figures/tts_per_seed.png",
        "summary.md",
        "results.json",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "| pi |" in result["summary"]
    assert main(["report", str(tmp_path)]) == 0


def test_paired_table_against_pi():
    """Differences by seed, their mean, the t interval and the win count (numbers worked by hand)."""

    def record(controller, seed, tts, status="completed"):
        return EpisodeRecord.from_json(
            {"plant": "micro", "controller": controller, "seed": seed, "tts_h": tts, "status": status}
        )

    records = [record("pi", s, v) for s, v in ((1, 100.0), (2, 110.0), (3, 120.0))]
    records += [record("mpc", s, v) for s, v in ((1, 90.0), (2, 112.0), (3, 115.0), (4, 50.0))]  # seed 4: no PI
    records += [record("npc", 1, 300.0), record("fixed", 1, 1.0, "failed")]
    header, rows = paired_table(records, "micro", ["npc", "pi", "mpc", "fixed"])
    assert header[0] == "controller" and len(header) == 6
    # mpc - pi = -10, +2, -5: mean -4.33 h (-3.9 % of 110), s = 6.03, t(0.975, 2) = 4.303 -> +-15.0
    assert rows == [
        ["npc", "1", "+200", "+200.0", "-", "0 / 1"],
        ["mpc", "3", "-4", "-3.9", "[-19, +11]", "2 / 1"],
    ]


def test_compare_table_i_state_designs(tmp_path):
    """Table I: a policy per state design (tiny budget), distinct stored runs, a rerun runs nothing."""
    profile = Profile("test", macro_seeds=(1, 2), sumo_seeds=(), ppo_episodes=25, state_designs=("1d", "6d"))
    kwargs = {"scenario": SMALL, "plants": ["macro"], "controllers": ["npc", "ppo"], "profile": profile}
    first = compare(tmp_path, **kwargs)
    assert first["trained"] == ["1d", "6d"]
    assert first["policies"] == {
        "1d": str(tmp_path / "ppo-1d" / "policy.zip"),
        "6d": str(tmp_path / "ppo" / "policy.zip"),
    }
    # npc, 1D and 6D on two seeds: Table II's "ppo" runs are the 6D design's, stored once
    stored = [EpisodeRecord.from_json(doc) for doc in ResultStore(tmp_path / "store").records()]
    assert first["simulated"] == len(stored) == 6
    assert sorted((controller_label(r), r.state_design, r.seed) for r in stored) == [
        ("npc", None, 1),
        ("npc", None, 2),
        ("ppo", "6d", 1),
        ("ppo", "6d", 2),
        ("ppo-1d", "1d", 1),
        ("ppo-1d", "1d", 2),
    ]
    assert {r.controller_options["policy"] for r in stored if r.controller == "ppo"} == set(first["policies"].values())
    with open(tmp_path / "tables" / "state_designs_macro.csv", newline="") as fh:
        header, *rows = list(csv.reader(fh))
    assert header == ["state design", "1", "2", "mean TTS [h]", "std [h]", "vs NPC [%]"]
    assert [row[0] for row in rows] == ["1d", "6d"]
    by = group_tts(stored)
    for row, label in zip(rows, ("ppo-1d", "ppo")):
        tts = by[("macro", label)]
        assert row[1:4] == [f"{tts[1]:.0f}", f"{tts[2]:.0f}", f"{statistics.mean(tts.values()):.0f}"]
        assert row[4] == f"{statistics.stdev(tts.values()):.0f}"
        npc = statistics.mean(by[("macro", "npc")].values())
        assert row[5] == f"{100 * (1 - statistics.mean(tts.values()) / npc):.1f}"
    assert "Table I: PPO state designs" in first["summary"] and "| 1d |" in first["summary"]
    assert "| ppo |" in (tmp_path / "tables" / "tts_macro.md").read_text()  # Table II: the 6D policy only
    assert "ppo-1d" not in (tmp_path / "tables" / "tts_macro.md").read_text()

    table = (tmp_path / "tables" / "state_designs_macro.md").read_text()
    second = compare(tmp_path, **kwargs)
    assert second["simulated"] == 0 and second["trained"] == []
    assert (tmp_path / "tables" / "state_designs_macro.md").read_text() == table
    # `perimeter-dual report` regenerates Table I from the store (older records: the state from controller_info)
    (tmp_path / "tables" / "state_designs_macro.md").unlink()
    assert main(["report", str(tmp_path)]) == 0
    assert (tmp_path / "tables" / "state_designs_macro.md").read_text() == table
    old = {k: v for k, v in stored[-1].to_json().items() if k != "state_design"}
    assert controller_label(EpisodeRecord.from_json(old)) == controller_label(stored[-1])

    # a finished policy of another budget is not reused silently; a 1D policy is not Table II's "ppo"
    with pytest.raises(ValueError, match="episodes_budget=25"):
        compare(
            tmp_path, **{**kwargs, "profile": Profile("test", (1, 2), (), ppo_episodes=50, state_designs=("1d", "6d"))}
        )
    with pytest.raises(ValueError, match="has state design '1d'"):
        compare(
            tmp_path / "other",
            **{**kwargs, "profile": Profile("test", (1,), ())},
            controller_options={"ppo": {"policy": first["policies"]["1d"]}},
        )


def test_state_design_fields_are_checked():
    from perimeter_dual.rl.spaces import STATE_DESIGNS as RL_STATE_DESIGNS

    assert STATE_DESIGNS == RL_STATE_DESIGNS
    assert PROFILES["quick"].state_designs == ("1d", "6d") and PROFILES["quick"].state_design_plants == ("macro",)
    assert PROFILES["full"].state_designs == ("1d", "2d", "6d")
    with pytest.raises(ValueError, match=r"Profile.state_designs: unknown state design '3d'"):
        Profile("x", (1,), (), state_designs=("1d", "3d"))
    with pytest.raises(ValueError, match=r"Profile.state_designs must be a sequence"):
        Profile("x", (1,), (), state_designs="6d")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"Profile.state_design_plants: unknown plant 'aimsun'"):
        Profile("x", (1,), (), state_design_plants=("aimsun",))
    with pytest.raises(ValueError, match=r"Profile.ppo_episodes must be an integer >= 1"):
        Profile("x", (1,), (), ppo_episodes=0)
    with pytest.raises(ValueError, match=r"^state_designs: unknown state design '4d'"):
        compare(
            "unused",
            scenario=SMALL,
            plants=["macro"],
            controllers=["npc"],
            profile=Profile("x", (1,), ()),
            state_designs=["4d"],
        )


def test_cli_evaluate_json(capsys):
    code = main(["evaluate", "--plant", "macro", "--controller", "npc", "pi", "--seeds", "1", "--json"])
    assert code == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [x["controller"] for x in lines] == ["npc", "pi"]
    assert lines[0]["teleports"] == 0 and lines[0]["plant"] == "macro"
    assert lines[1]["tts_h"] < lines[0]["tts_h"]
    # PI's set-point as a fraction of the critical accumulation: a lower one holds fewer vehicles
    assert main(["evaluate", "--controller", "pi", "--setpoint-fraction", "0.8", "--seeds", "1", "--json"]) == 0
    lower = json.loads(capsys.readouterr().out)
    assert lower["max_accumulation_veh"] < lines[1]["max_accumulation_veh"]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["evaluate", "--controller", "bogus"], "invalid choice"),
        (["evaluate", "--peakedness", "0"], "--peakedness must be a finite number > 0"),
        (["evaluate", "--demand-scale", "-2"], "--demand-scale must be a finite number > 0"),
        (["evaluate", "--seeds", "x"], "seed must be a non-negative integer"),
        (["evaluate", "--workers", "0"], "--workers must be an integer >= 1"),
        (["evaluate", "--setpoint-fraction", "0"], "--setpoint-fraction must be a finite number > 0"),
        (["compare", "--state-designs", "3d"], "--state-designs: invalid choice: '3d'"),
        (["calibrate-meso", "--out", "m.json", "--jam-threshold", "1"], "--jam-threshold must be -1 (SUMO's speed"),
        (["calibrate-meso", "--out", "m.json", "--jam-threshold", "x"], "--jam-threshold must be a number; got 'x'"),
        (["calibrate-meso", "--out", "m.json", "--recheck", "-1"], "--recheck must be a finite number >= 0; got '-1'"),
        (["evaluate", "--accumulation-correction", "2"], "--accumulation-correction must be a number in [0, 1]"),
        (["evaluate", "--accumulation-correction", "x"], "--accumulation-correction must be a number in [0, 1]"),
    ],
)
def test_cli_bad_arguments_name_the_option(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err


def test_cli_ppo_needs_an_existing_policy(capsys, tmp_path):
    assert main(["evaluate", "--controller", "ppo", "--seeds", "1"]) == 2
    assert "needs a policy file" in capsys.readouterr().err
    assert main(["evaluate", "--controller", "ppo", "--policy", str(tmp_path / "none.zip")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_cli_trains_and_fine_tunes_keeping_the_best_policy(capsys, tmp_path):
    source = tmp_path / "macro"
    assert (
        main(["train", "--plant", "macro", "--state", "2d", "--episodes", "25", "--out", str(source), "--no-progress"])
        == 0
    )
    assert (source / "policy.zip").is_file()
    tuned = tmp_path / "tuned"
    argv = ["train", "--plant", "macro", "--state", "2d", "--init", str(source / "policy.zip"), "--episodes", "8"]
    assert main([*argv, "--eval-seeds", "1", "2", "--out", str(tuned), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "best on seeds [1, 2]" in out and (tuned / "best.zip").is_file() and (tuned / "best.json").is_file()
    assert main([*argv[:3], "--state", "6d", *argv[5:], "--out", str(tmp_path / "bad"), "--no-progress"]) == 2
    assert "has state '2d'" in capsys.readouterr().err


def test_cli_value_errors_are_clean(capsys):
    assert main(["evaluate", "--controller", "fixed", "--rate", "500", "--seeds", "1"]) == 2
    err = capsys.readouterr().err
    assert "rate_veh_h must be in [50.0, 300.0]" in err and "Traceback" not in err
    assert main(["evaluate", "--grid-blocks", "0"]) == 2
    assert "grid_blocks" in capsys.readouterr().err


@pytest.mark.ray
def test_ray_executor_gives_the_same_results_as_local(tmp_path):
    specs = _specs([1, 2])
    local = run_specs(specs, workers=1)
    on_ray = run_specs(specs, workers=2, executor="ray", store=ResultStore(tmp_path))
    assert [r.tts_h for r in on_ray] == [r.tts_h for r in local]
    assert len(ResultStore(tmp_path).records()) == len(specs)


def test_sweep_writes_generalisation_table_and_figure(tmp_path):
    from perimeter_dual.experiments.sweeps import sweep

    result = sweep(
        tmp_path,
        scenario=Scenario(),
        plant="macro",
        parameter="demand_scale",
        values=[0.8, 1.2],
        controllers=["npc", "pi"],
        seeds=[1, 2],
    )
    points = result["points"]
    assert [x for x, _ in points["npc"]] == [0.8, 1.2]
    # more demand, more TTS; perimeter control matters more in heavier congestion (the study's finding)
    npc, pi = dict(points["npc"]), dict(points["pi"])
    assert npc[1.2] > npc[0.8] and pi[1.2] > pi[0.8]
    assert npc[1.2] - pi[1.2] > npc[0.8] - pi[0.8]
    assert (tmp_path / "sweep_demand_scale_macro.png").stat().st_size > 0
    with pytest.raises(ValueError, match="parameter must be one of"):
        sweep(
            tmp_path, scenario=Scenario(), plant="macro", parameter="lanes", values=None, controllers=["pi"], seeds=[1]
        )


def test_a_policy_or_calibration_rewritten_in_place_is_a_new_run(tmp_path):
    policy, calibration = tmp_path / "policy.zip", tmp_path / "cal.json"
    policy.write_bytes(b"first")
    calibration.write_text("{}")
    spec = RunSpec("macro", "ppo", 1, SMALL.to_dict(), str(calibration), {"policy": str(policy)})
    first = spec.store_spec()
    assert spec.store_spec() == first  # same files, same key
    policy.write_bytes(b"second")
    assert spec.store_spec() != first
    changed = spec.store_spec()
    calibration.write_text('{"other": 1}')
    assert spec.store_spec() != changed
    # without a calibration named, the default one (the shipped file, for this network) is hashed
    from macro.calibration_file import SHIPPED_CALIBRATION

    shipped = hashlib.sha256(SHIPPED_CALIBRATION.read_bytes()).hexdigest()
    assert RunSpec("macro", "pi", 1, SMALL.to_dict()).store_spec()["file_sha256"] == {"calibration": shipped}


def test_cli_mpc_options_reach_both_mpcs() -> None:
    argv = ["evaluate", "--controller", "mpc", "mpc-gates", "--horizon", "8", "--accumulation-correction", "0.5"]
    args = build_parser().parse_args(argv)
    options = controller_options(args)
    assert options["mpc"] == options["mpc-gates"] == {"horizon_cycles": 8, "accumulation_correction": 0.5}
    mpc = build_controller("mpc-gates", DEFAULT_SCENARIO, options=options["mpc-gates"], calibration="placeholder")
    assert (mpc.options.horizon_cycles, mpc.options.accumulation_correction) == (8, 0.5)


def test_runs_that_acted_alike_are_equal_not_higher():
    from perimeter_dual.core.paired import paired_difference

    b = {s: 584.2 + s for s in range(1, 11)}
    noise = {s: v + 1e-10 for s, v in b.items()}  # floating-point noise between identical runs
    same = paired_difference(noise, b)
    assert same.verdict == "equal" and same.lower == same.higher == 0 and same.mean_h == 0.0
    moved = paired_difference({s: v + (0.5 if s % 2 else 1.5) for s, v in b.items()}, b)
    assert moved.verdict == "higher" and moved.higher == 10
