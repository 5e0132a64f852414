"""Results you can trust: keys that say what made a run, a report that keeps configurations apart,
bad run files named, strict JSON."""

from __future__ import annotations

import json
import shutil

import pytest

import macro.calibration_file as calibration_file
import macro.plant
import micro.plant
from perimeter_dual.cli import main
from perimeter_dual.core import Scenario, sample_trips
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.compare import Profile, compare, load_comparison
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)
PROFILE = Profile("test", macro_seeds=(1, 2), sumo_seeds=())


@pytest.fixture
def shipped_copy(tmp_path, monkeypatch):
    """The shipped calibration, as a copy the test may rewrite (the name "shipped" resolves to it)."""
    copy = tmp_path / "shipped.json"
    shutil.copyfile(calibration_file.SHIPPED_CALIBRATION, copy)
    monkeypatch.setattr(calibration_file, "SHIPPED_CALIBRATION", copy)
    return copy


def _rewrite(path):
    """Same model, other bytes (what an edit or a recalibration does to the file)."""
    doc = json.loads(path.read_text())
    doc["fit"]["note"] = "recalibrated"
    path.write_text(json.dumps(doc))


def test_rewriting_the_shipped_calibration_changes_the_key_and_reruns_compare(shipped_copy, tmp_path):
    spec = RunSpec("macro", "pi", 1, SMALL.to_dict(), calibration="shipped")
    before = spec.key()
    assert spec.store_spec()["file_sha256"]["calibration"] != "missing"
    out = tmp_path / "cmp"
    first = compare(
        out, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE, calibration="shipped"
    )
    again = compare(
        out, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE, calibration="shipped"
    )
    assert first["simulated"] == 4 and again["simulated"] == 0
    _rewrite(shipped_copy)
    assert spec.key() != before
    rerun = compare(
        out, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE, calibration="shipped"
    )
    assert rerun["simulated"] == 4
    assert all(r.key in {s.name[:-5] for s in (out / "store" / "runs").iterdir()} for r in rerun["records"])


def test_a_file_moved_or_copied_keeps_its_runs_and_other_bytes_make_new_ones(tmp_path):
    (tmp_path / "a").mkdir()
    calibrations = [tmp_path / "a" / "cal.json", tmp_path / "copy.json"]
    policies = [tmp_path / "a" / "policy.zip", tmp_path / "policy-copy.zip"]
    for path in calibrations:
        shutil.copyfile(calibration_file.SHIPPED_CALIBRATION, path)
    for path in policies:
        path.write_bytes(b"the same policy bytes")

    def key(calibration, policy):
        return RunSpec("macro", "ppo", 1, SMALL.to_dict(), str(calibration), {"policy": str(policy)}).key()

    here, moved = (calibrations[0], policies[0]), (calibrations[1], policies[1])
    before = key(*here)
    assert key(*moved) == before == key(calibrations[1], policies[0]) == key(calibrations[0], policies[1])
    spec = RunSpec("macro", "ppo", 1, SMALL.to_dict(), str(calibrations[0]), {"policy": str(policies[0])})
    assert str(tmp_path) not in json.dumps(spec.store_spec())
    _rewrite(calibrations[1])
    assert key(*moved) != before == key(calibrations[0], policies[1])
    policies[1].write_bytes(b"another policy")
    assert key(calibrations[0], policies[1]) != before
    # a calibration is keyed by content, not by its name: "shipped" is the default here (issue 33, row 11)
    assert RunSpec("macro", "pi", 1, SMALL.to_dict(), "shipped").store_spec()["calibration"] is None


def test_a_bumped_model_version_invalidates_exactly_that_plants_runs(monkeypatch, tmp_path):
    macro_spec = RunSpec("macro", "npc", 1, SMALL.to_dict())
    micro_spec = RunSpec("micro", "npc", 1, SMALL.to_dict())
    keys = macro_spec.key(), micro_spec.key()
    store = ResultStore(tmp_path)
    run_specs([macro_spec], store=store)
    monkeypatch.setattr(macro.plant, "MODEL_VERSION", macro.plant.MODEL_VERSION + 1)
    assert macro_spec.key() != keys[0] and micro_spec.key() == keys[1]
    ran = []
    run_specs([macro_spec], store=store, on_done=lambda *a: ran.append(a))
    assert len(ran) == 1  # not taken from the store
    monkeypatch.setattr(micro.plant, "MODEL_VERSION", micro.plant.MODEL_VERSION + 1)
    assert micro_spec.key() != keys[1]


def test_the_package_version_and_sumo_version_are_in_the_key():
    spec = RunSpec("micro", "pi", 1, SMALL.to_dict()).store_spec()
    assert {"perimeter-dual", "plant_model", "eclipse-sumo", "libsumo"} <= set(spec["versions"])
    assert (
        "torch"
        in RunSpec("macro", "ppo", 1, SMALL.to_dict(), controller_options={"policy": "p.zip"}).store_spec()["versions"]
    )


def test_equal_scenarios_share_a_fingerprint_and_draw_the_same_trips():
    assert Scenario(peakedness=2) == Scenario() and Scenario(peakedness=2).fingerprint() == Scenario().fingerprint()
    assert sample_trips(Scenario(peakedness=2), 1).depart_s.tolist() == sample_trips(Scenario(), 1).depart_s.tolist()
    # a sweep point (0.8 x 0.9) is the scenario a user types
    as_typed = {**Scenario().to_dict(), "peakedness": 2}
    assert RunSpec("macro", "pi", 1, as_typed).key() == RunSpec("macro", "pi", 1, Scenario().to_dict()).key()
    swept = Scenario().replace(demand_scale=Scenario().demand_scale * 0.9)
    assert swept.demand_scale == 0.72 and swept.fingerprint() == Scenario(demand_scale=0.72).fingerprint()


def test_report_keeps_two_configurations_apart(tmp_path, capsys):
    out = tmp_path / "mix"
    argv = ["compare", "--plants", "macro", "--controllers", "npc", "pi", "--state-designs", "--out", str(out)]
    assert main(argv) == 0
    assert main([*argv, "--demand-scale", "1.1"]) == 0
    capsys.readouterr()
    assert main(["report", str(out)]) == 0
    summary = capsys.readouterr().out
    stored = load_comparison(out)
    assert {r.scenario["demand_scale"] for r in stored.records} == {1.1}
    assert len(stored.records) == 20 and "20 run(s) of other configurations" in summary


def test_report_announces_runs_whose_calibration_changed_in_place(tmp_path, capsys):
    cal = tmp_path / "cal.json"
    shutil.copyfile(calibration_file.SHIPPED_CALIBRATION, cal)
    out = tmp_path / "cmp"
    compare(out, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE, calibration=str(cal))
    _rewrite(cal)
    capsys.readouterr()
    assert main(["report", str(out)]) == 1
    captured = capsys.readouterr()
    assert "4 stale run(s) left out" in captured.out and "file_sha256.calibration" in captured.err
    assert load_comparison(out).records == []


@pytest.mark.parametrize(
    ("content", "why"),
    [
        (b"", "not valid JSON"),
        (b'{"spec": {', "not valid JSON"),
        (b"null", "holds NoneType"),
        (b"[1]", "holds list"),
        (b"\xff\xfe", "not UTF-8"),
    ],
)
def test_a_bad_run_file_is_named_and_run_again(tmp_path, capsys, content, why):
    spec = RunSpec("macro", "npc", 1, SMALL.to_dict())
    store = ResultStore(tmp_path)
    [good] = run_specs([spec], store=store)
    path = store.path_for(spec.store_spec())
    path.write_bytes(content)
    capsys.readouterr()
    [again] = run_specs([spec], store=store)
    err = capsys.readouterr().err
    assert path.name in err and why in err and "runs again" in err
    assert again.tts_h == good.tts_h and store.get(spec.store_spec()) is not None  # replaced


def test_report_names_a_run_file_gone_bad(tmp_path, capsys):
    out = tmp_path / "cmp"
    result = compare(out, scenario=SMALL, plants=["macro"], controllers=["npc", "pi"], profile=PROFILE)
    key = result["records"][0].key
    (out / "store" / "runs" / f"{key}.json").write_bytes(b"")
    capsys.readouterr()
    assert main(["report", str(out)]) == 1
    captured = capsys.readouterr()
    assert f"{key}.json" in captured.err and "1 run(s) missing or unreadable" in captured.out
    assert len(load_comparison(out).records) == 3


def test_report_without_a_manifest_is_one_clear_line(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "manifest.json" in err


def test_json_lines_are_strict_json_with_their_key(capsys):
    assert main(["evaluate", "--plant", "macro", "--controller", "npc", "--seeds", "1", "--json", "--series"]) == 0
    line = capsys.readouterr().out.strip()

    def refuse(token):
        raise AssertionError(f"non-JSON token {token}")

    record = json.loads(line, parse_constant=refuse)
    assert record["series"]["metering_rate_veh_h"][0] is None  # NPC: no rate (NaN) -> null
    scenario = Scenario()
    assert record["key"] == RunSpec("macro", "npc", 1, scenario.to_dict()).key()  # the default calibration


def test_report_announces_runs_whose_policy_was_replaced_in_place(tmp_path, capsys):
    """The probe's case: a policy file overwritten by another training; report must not mix them."""
    from perimeter_dual.rl import DEFAULT_RECIPE, train

    tiny = DEFAULT_RECIPE.replace(episodes=4, episodes_per_batch=4, net_arch=(8, 8), n_epochs=1, minibatch_size=32)
    common = {"scenario": SMALL, "recipe": tiny, "n_envs": 4, "rollout_cycles_per_env": 8}
    common.update(progress_bar=False, tensorboard=False, calibration="placeholder")
    first = train(out_dir=tmp_path / "first", seed=1, **common).policy_path
    second = train(out_dir=tmp_path / "second", seed=2, **common).policy_path
    policy = tmp_path / "policy.zip"
    shutil.copyfile(first, policy)
    out = tmp_path / "cmp"
    options = {"ppo": {"policy": str(policy)}}
    compare(
        out, scenario=SMALL, plants=["macro"], controllers=["pi", "ppo"], profile=PROFILE, controller_options=options
    )
    shutil.copyfile(second, policy)  # replaced in place
    capsys.readouterr()
    assert main(["report", str(out)]) == 1
    captured = capsys.readouterr()
    assert "2 stale run(s) left out" in captured.out and "file_sha256.policy" in captured.err
    assert {r.controller for r in load_comparison(out).records} == {"pi"}
