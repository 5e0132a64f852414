"""Issue 33, the fourth probe: what was still accepted in silence, or said unclearly.

Each refusal is one line naming the field or file and what is allowed.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from micro.site_region import _first_crossing
from perimeter_dual.cli import EXIT_ERROR, EXIT_INCOMPLETE, EXIT_OK, main


def _one_line(capsys, *needles: str) -> str:
    """The one error line of a refused command (progress lines before it aside)."""
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("perimeter-dual:")]
    assert len(errors) == 1 and errors[0].startswith("perimeter-dual: error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in errors[0], err
    return errors[0]


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory):
    """The small grid's network, one replication's trips and a box around its region."""
    pytest.importorskip("libsumo")
    from tests.test_site_import import SMALL, _grid_files

    return _grid_files(SMALL, tmp_path_factory.mktemp("probe4"))


# Item 1: a self-intersecting polygon was read by the even-odd rule.
@pytest.mark.parametrize(
    ("ring", "crossing"),
    [
        ([(0, 0), (1, 1), (1, 0), (0, 1), (0, 0)], (0, 2)),  # a bow tie
        ([(0, 0), (2, 0), (1, 0), (1, 1)], (0, 1)),  # an edge folding back along the one before
        ([(0, 0), (2, 0), (2, 2), (1, 0), (0, 2), (0, 0)], (0, 2)),  # a point on another edge
        ([(0, 0), (1, 0), (1, 1), (0, 1), (0, 0)], None),  # a square, closed
        ([(0, 0), (1, 0), (1, 0), (1, 1), (0, 1)], None),  # a point repeated, the ring left open
    ],
)
def test_a_ring_that_crosses_itself_is_found(ring, crossing) -> None:
    found = _first_crossing([(float(x), float(y)) for x, y in ring])
    assert (found and (found[0][0], found[1][0])) == crossing or (found is None and crossing is None)


@pytest.mark.micro
def test_network_import_refuses_a_polygon_that_crosses_itself(grid, tmp_path: Path, capsys) -> None:
    net, routes, (x0, y0, x1, y1) = grid
    polygon = tmp_path / "bow.geojson"
    bow_tie = [[x0, y0], [x1, y1], [x1, y0], [x0, y1], [x0, y0]]
    polygon.write_text(json.dumps({"type": "Polygon", "coordinates": [bow_tie]}))
    out = tmp_path / "site"
    argv = ["network", "import", str(net), "--routes", str(routes), "--polygon", str(polygon), "--out", str(out)]
    assert main(argv) == EXIT_ERROR
    _one_line(capsys, "--polygon", "crosses itself", f"edge 0 ([{x0:g}, {y0:g}] to [{x1:g}, {y1:g}])", "edge 2")
    assert not out.exists()


# Item 2: a .sumocfg's <scale> was dropped in silence (the import reads its routes as they are).
@pytest.mark.micro
@pytest.mark.parametrize(
    ("setting", "needle"),
    [
        ('<scale value="2"/>', "<scale value='2'> is not read by network import"),
        ('<scale value="lots"/>', "give the scale to the runs as --demand-scale"),
        ('<begin value="noon"/>', "<begin value='noon'>; allowed: a finite number of seconds"),
        ('<end value="inf"/>', "<end value='inf'>; allowed: a finite number of seconds"),
    ],
)
def test_network_import_refuses_a_sumocfg_setting_it_would_not_honour(grid, tmp_path, capsys, setting, needle):
    net, routes, box = grid
    cfg = tmp_path / "run.sumocfg"
    cfg.write_text(
        f'<configuration><input><net-file value="{net}"/><route-files value="{routes}"/></input>'
        f"<time>{setting}</time></configuration>\n"
    )
    out = tmp_path / "site"
    argv = ["network", "import", "--sumocfg", str(cfg), "--bbox", *map(str, box), "--out", str(out)]
    assert main(argv) == EXIT_ERROR
    _one_line(capsys, f"--sumocfg {cfg}", needle)
    assert not out.exists()


@pytest.mark.micro
def test_a_sumocfg_whose_scale_is_one_imports(grid, tmp_path) -> None:
    from micro.site_demand import read_sumocfg

    net, routes, _ = grid
    cfg = tmp_path / "run.sumocfg"
    cfg.write_text(
        f'<configuration><net-file value="{net}"/><route-files value="{routes}"/><scale value="1.0"/></configuration>'
    )
    assert read_sumocfg(cfg).routes == (routes.resolve(),)


# Item 3: a sweep whose points did not complete printed "nan (0 of 1 complete)" and exited 0. The
# 3x3-block grid under the 5x5 grid's demand jams: its episodes end at the cap (truncated), a
# result, not a bad input, so the sweep says so and exits as evaluate does (3: truncated or stalled).
def test_a_sweep_with_incomplete_points_says_so_and_exits_non_zero(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    argv = ["sweep", "peakedness", "--grid-blocks", "3", "--values", "1", "--seeds", "1", "--controllers", "npc"]
    assert main([*argv, "--plant", "macro", "--out", str(out)]) == EXIT_INCOMPLETE
    captured = capsys.readouterr()
    assert "| 1 | none (0 of 1 complete) |" in captured.out and "nan" not in captured.out
    notes = [line for line in captured.err.splitlines() if line.startswith("perimeter-dual:")]
    assert notes == [
        "perimeter-dual: 1 of 1 episodes did not complete (1 truncated; their TTS enters no mean); "
        "complete per point: npc at peakedness 1: 0 of 1"
    ]
    assert "npc at peakedness 1: 0 of 1" in (out / "sweep_peakedness_macro.md").read_text()
    # the same sweep at a demand the small grid carries: every episode completes, exit 0, no note
    assert main([*argv, "--demand-scale", "0.3", "--out", str(tmp_path / "light")]) == EXIT_OK
    assert "did not complete" not in capsys.readouterr().err


# Item 4: a manifest listing a run twice fed it twice to every table (the fairness table too).
@pytest.mark.parametrize(
    ("edit", "why"),
    [
        (lambda runs: runs.append(dict(runs[1])), "runs[4] has the key of runs[1] (macro/npc/seed 2)"),
        (lambda runs: runs.append({**runs[2], "key": "0" * 64}), "runs[4] has the spec of runs[2] (macro/pi/seed 1)"),
    ],
)
def test_report_refuses_a_manifest_that_lists_a_run_twice(tmp_path, capsys, edit, why) -> None:
    from perimeter_dual.core import Scenario
    from perimeter_dual.experiments.compare import Profile, compare

    out = tmp_path / "cmp"
    small = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)
    profile = Profile("test", macro_seeds=(1, 2), sumo_seeds=())
    compare(out, scenario=small, plants=["macro"], controllers=["npc", "pi"], profile=profile)
    assert main(["report", str(out)]) == EXIT_OK
    manifest = json.loads((out / "manifest.json").read_text())
    assert [(r["spec"]["controller"], r["spec"]["seed"]) for r in manifest["runs"]] == [
        ("npc", 1),
        ("npc", 2),
        ("pi", 1),
        ("pi", 2),
    ]
    edit(manifest["runs"])
    (out / "manifest.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    assert main(["report", str(out)]) == EXIT_ERROR
    _one_line(capsys, f"{out / 'manifest.json'}: ", why, "allowed: each run listed once")


# Item 5: a resume with a budget below what the folder had trained rewrote train_config.json to
# the smaller budget beside a policy trained for longer.
def test_a_resume_with_a_budget_below_the_trained_episodes_is_refused_and_writes_nothing(tmp_path) -> None:
    pytest.importorskip("stable_baselines3")
    from perimeter_dual.cli.train import _train_flags
    from perimeter_dual.rl.checkpoint import CONFIG_FILE, POLICY_FILE
    from perimeter_dual.rl.config import TrainConfigError
    from tests.test_train_resume import _train

    out = tmp_path / "run"
    done = _train(out, 8)
    assert done.complete and done.episodes == 8
    before = {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}
    with pytest.raises(TrainConfigError, match=r"^episodes 4 is below what .* has already trained \(8 episodes, ") as e:
        _train(out, 4)
    assert "for a budget of 8); allowed: episodes >= 8 to go on with it (another out_dir trains anew)" in str(e.value)
    assert e.value.render(_train_flags()).startswith("--episodes 4 is below")
    assert "another --out trains anew" in e.value.render(_train_flags())
    after = {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}
    assert after == before and json.loads(before[CONFIG_FILE])["episodes"] == 8 and POLICY_FILE in before
    assert _train(out, 8).episodes == 8  # the budget it trained: still resumes (nothing to learn)
    # a run stopped before its budget goes on with a smaller one that is not below what it trained
    stopped = _train(tmp_path / "pieces", 12, stop_after_episodes=4)
    assert not stopped.complete and stopped.episodes == 4
    with pytest.raises(TrainConfigError, match=r"episodes 3 is below .*\(4 episodes, for a budget of 12\)"):
        _train(tmp_path / "pieces", 3)
    assert _train(tmp_path / "pieces", 8).episodes == 8


# Item 6: errors that did not say what was wrong.
def test_bbox_reads_negative_numbers_in_any_float_form(capsys) -> None:
    from perimeter_dual.cli import build_parser

    base = ["network", "import", "n.net.xml", "--out", "o"]
    args = build_parser().parse_args([*base, "--bbox", "-1e3", "-2.5E2", "-.5", "1", "--begin", "-1e2"])
    assert args.bbox == [-1000.0, -250.0, -0.5, 1.0] and args.begin == -100.0
    for argv, needle in (
        (["--bbox", "-1e999", "0", "1", "1"], "argument --bbox: --bbox takes finite numbers; got '-1e999'"),
        (["--bbox", "-inf", "0", "1", "1"], "--bbox takes finite numbers; got '-inf'"),
        (
            ["--bbox", "0", "0", "1", "1", "--end", "nan"],
            "argument --end: --end takes a finite number of seconds; got 'nan'",
        ),
    ):
        with pytest.raises(SystemExit):
            build_parser().parse_args([*base, *argv])
        assert capsys.readouterr().err.splitlines()[-1].endswith(needle)


@pytest.mark.micro
def test_a_gzipped_file_is_said_to_be_gzipped(grid, tmp_path: Path, capsys) -> None:
    import gzip

    net, routes, box = grid
    packed = tmp_path / "trips.rou.xml.gz"
    packed.write_bytes(gzip.compress(routes.read_bytes()))
    net_gz = tmp_path / "grid.net.xml.gz"
    net_gz.write_bytes(gzip.compress(net.read_bytes()))
    base = ["--bbox", *map(str, box), "--out", str(tmp_path / "site")]
    assert main(["network", "import", str(net), "--routes", str(packed), *base]) == EXIT_ERROR
    _one_line(capsys, f"--routes {packed} is gzipped: decompress it first (gunzip -k trips.rou.xml.gz)")
    assert main(["network", "import", str(net_gz), "--routes", str(routes), *base]) == EXIT_ERROR
    _one_line(capsys, f"network {net_gz} is gzipped: decompress it first")
    plain = tmp_path / "plain.rou.xml"
    plain.write_text("<routes><trip")
    assert main(["network", "import", str(net), "--routes", str(plain), *base]) == EXIT_ERROR
    _one_line(capsys, f"--routes {plain} is not XML: ")


def test_an_unknown_resco_name_lists_the_known_ones() -> None:
    pytest.importorskip("sumo_rl")
    from micro.site_import import resco_file

    assert resco_file("cologne8", ".net.xml").is_file()
    for name in ("", ".", "..", "cologne8/../cologne1", "nowhere"):
        with pytest.raises(ValueError, match=rf"^resco:{re.escape(name)}: no such RESCO scenario; allowed: .*cologne8"):
            resco_file(name, ".net.xml")
    with pytest.raises(ValueError, match=r"^resco:arterial4x4: the scenario has no arterial4x4.rou.xml in "):
        resco_file("arterial4x4", ".rou.xml")


# Item 7: an imported site's draw took any seed ("1" and 1 the same draw; -1 and 1.5 draws of their own).
@pytest.mark.micro
def test_an_imported_sites_trips_take_a_non_negative_integer_seed_only(grid, tmp_path) -> None:
    import numpy as np

    from micro.site_import import ImportRequest, import_site
    from micro.site_region import RegionSpec
    from perimeter_dual.core import Scenario
    from perimeter_dual.core.demand import sample_trips
    from perimeter_dual.core.imported_site import load_site

    net, routes, box = grid
    site = load_site(import_site(ImportRequest(net, (routes,), RegionSpec(bbox=box), tmp_path / "site")))
    scenario = Scenario(name=site.name, site=site)
    for seed in (-1, 1.5, "1", True, None):
        with pytest.raises(ValueError, match=rf"^seed must be a non-negative integer; got {re.escape(repr(seed))}$"):
            sample_trips(scenario, seed)  # type: ignore[arg-type]
    one, numpy_one = sample_trips(scenario, 1), sample_trips(scenario, np.int64(1))
    assert np.array_equal(one.depart_s, numpy_one.depart_s) and len(one.depart_s) == site.demand_vehicles
    assert sample_trips(scenario, 0).depart_s.size > 0


# Item 8: compare took a --calibration that none of its runs read (evaluate, sweep and train refuse it).
@pytest.mark.parametrize(
    ("argv", "why"),
    [
        (["--plants", "micro", "--controllers", "npc", "fixed"], "plant micro takes none and controller(s) npc, fixed"),
        (["--plants", "micro", "meso", "--controllers", "npc"], "plants micro, meso take none"),
        (
            ["--plants", "micro", "--controllers", "npc", "ppo", "--policy", "p.zip"],
            "ppo runs the --policy given (no training)",
        ),
    ],
)
def test_compare_refuses_a_calibration_no_run_reads(tmp_path, capsys, argv, why) -> None:
    out = tmp_path / "cmp"
    assert main(["compare", *argv, "--calibration", "shipped", "--out", str(out)]) == EXIT_ERROR
    _one_line(capsys, "--calibration shipped: no run here reads it (", why, "leave it out")
    assert not out.exists()


@pytest.mark.parametrize(
    ("plants", "controllers", "trains_ppo"),
    [(["micro"], ["npc", "pi"], False), (["macro"], ["npc"], False), (["micro"], ["npc", "ppo"], True)],
)
def test_compare_takes_a_calibration_one_of_its_runs_reads(plants, controllers, trains_ppo) -> None:
    import argparse

    from perimeter_dual.cli.options import calibration_from
    from perimeter_dual.core import Scenario

    args = argparse.Namespace(command="compare", calibration="shipped", plants=plants, controllers=controllers)
    chosen = calibration_from(args, Scenario(), plants=plants, controllers=controllers, trains_ppo=trains_ppo)
    assert chosen == "shipped"


# Item 9: a pi-residual policy trained on SUMO recorded calibration None, though its PI law reads one.
@pytest.mark.micro
def test_a_pi_residual_training_on_sumo_records_the_calibration_its_pi_law_read(tmp_path) -> None:
    pytest.importorskip("stable_baselines3")
    from perimeter_dual.controllers.builders import pi_gains_for
    from perimeter_dual.rl import read_metadata, train
    from perimeter_dual.rl.checkpoint import CONFIG_FILE
    from tests.test_rl_micro import TINY, TINY_RECIPE

    run = {**TINY, "n_envs": 1, "plant": "micro", "recipe": TINY_RECIPE.replace(episodes=1)}
    result = train(out_dir=tmp_path / "run", action="pi-residual-homogeneous", calibration="placeholder", **run)
    metadata = read_metadata(result.policy_path)
    assert metadata.action is not None and metadata.action.pi_gains == pi_gains_for(TINY["scenario"], "placeholder")
    training = metadata.training
    assert (training["calibration"], training["calibration_sha256"]) == ("placeholder", "placeholder-site-scaled")
    assert training["region_model_fingerprint"] is not None
    assert json.loads((tmp_path / "run" / CONFIG_FILE).read_text())["calibration"] == "placeholder-site-scaled"
    # fine-tuned on SUMO, a policy keeps its source's PI law: it records its source's calibration
    source = train(out_dir=tmp_path / "macro", action="pi-residual-homogeneous", **{**run, "plant": "macro"})
    tuned = train(out_dir=tmp_path / "tuned", init_policy=source.policy_path, action="pi-residual-homogeneous", **run)
    ours, theirs = read_metadata(tuned.policy_path).training, read_metadata(source.policy_path).training
    for key in ("calibration", "calibration_sha256", "region_model_fingerprint"):
        assert ours[key] == theirs[key] is not None, key
    # a homogeneous policy on SUMO reads no calibration, and records none
    plain = train(out_dir=tmp_path / "plain", action="homogeneous", **run)
    assert read_metadata(plain.policy_path).training["calibration"] is None


@pytest.mark.slow  # about a minute: a macro policy, then 4 SUMO episodes at a tenth of the demand
@pytest.mark.micro
def test_a_training_that_made_no_update_says_so_and_exits_incomplete(tmp_path: Path, capsys) -> None:
    """Fine-tuning on SUMO at a tenth of the demand: its 4 episodes end before the first rollout
    fills, so no PPO update is made; train said "0 updates" and exited 0."""
    source = tmp_path / "macro"
    assert main(["train", "--plant", "macro", "--episodes", "25", "--out", str(source), "--no-progress"]) == EXIT_OK
    capsys.readouterr()
    micro = ["train", "--plant", "micro", "--init", str(source / "policy.zip"), "--episodes", "4"]
    status = main([*micro, "--demand-scale", "0.1", "--out", str(tmp_path / "micro"), "--no-progress"])
    out = capsys.readouterr()
    assert "0 updates" in out.out  # the case itself (shorter episodes: the rollout never fills)
    assert status == EXIT_INCOMPLETE
    assert "made no PPO update" in out.err and "raise --episodes" in out.err
