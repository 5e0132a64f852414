"""Issue 33, the fifth probe: leftovers still accepted in silence after the fourth.

Each refusal is one line naming the field or file and what is allowed.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from perimeter_dual.cli import EXIT_ERROR, EXIT_INCOMPLETE, EXIT_OK, main


def _notes(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("perimeter-dual:")]


# Item 1: a comparison whose runs did not complete wrote tables that said so, and exited 0.
def test_a_comparison_with_runs_that_did_not_complete_writes_its_tables_and_exits_incomplete(
    tmp_path: Path, capsys
) -> None:
    out = tmp_path / "cmp"
    # the 3x3-block grid under the 5x5 grid's demand jams: every episode ends at the cap (truncated)
    argv = ["compare", "--plants", "macro", "--controllers", "npc", "--state-designs", "--grid-blocks", "3"]
    assert main([*argv, "--out", str(out)]) == EXIT_INCOMPLETE
    captured = capsys.readouterr()
    assert "10 episode(s) truncated at the episode cap" in captured.out
    assert (out / "tables" / "tts_macro.md").is_file() and (out / "summary.md").is_file()
    assert _notes(captured.err) == [
        "perimeter-dual: 10 of 10 runs did not complete (10 truncated); the tables name them and their TTS "
        "enters no mean"
    ]
    # the same command again finds every run stored, and says the same
    assert main([*argv, "--out", str(out)]) == EXIT_INCOMPLETE
    assert len(_notes(capsys.readouterr().err)) == 1
    # `report` from the stored runs exits as `compare` does, and every cut-short run says how it ended
    assert main(["report", str(out)]) == EXIT_INCOMPLETE
    summary = capsys.readouterr().out
    assert ": ;" not in summary and "macro/npc/seed 1: " in summary
    assert "h simulated" in summary and "trips unfinished" in summary
    # a comparison whose runs all complete exits 0 with no such line
    light = ["compare", "--plants", "macro", "--controllers", "npc", "--state-designs", "--demand-scale", "0.3"]
    assert main([*light, "--out", str(tmp_path / "light")]) == EXIT_OK
    assert "did not complete" not in capsys.readouterr().err


# Item 2: a scenario's name stayed "study-5x5" on any grid (Scenario().replace(grid_blocks=3).name).
def test_a_scenarios_name_follows_its_grid_and_the_default_keeps_its_identity() -> None:
    from perimeter_dual.core import Scenario
    from perimeter_dual.core.site import GridSite

    assert Scenario().name == "study-5x5" and Scenario().fingerprint() == "d7cb8cde57bea8c4"  # keys unchanged
    smaller = Scenario().replace(grid_blocks=3)
    assert smaller.name == "study-3x3" == Scenario(site=GridSite(grid_blocks=3)).name
    assert smaller == Scenario(site=GridSite(grid_blocks=3)) and Scenario.from_dict(smaller.to_dict()) == smaller
    assert smaller.replace(grid_blocks=5) == Scenario()  # back to the study's grid, and its name
    assert smaller.replace(demand_scale=1.0).name == "study-3x3"
    named = Scenario(name="mine").replace(grid_blocks=3)
    assert named.name == "mine"  # a name given is kept
    assert "base scenario study-3x3" in _sweep_title(smaller)


def _sweep_title(scenario) -> str:
    import tempfile

    from perimeter_dual.experiments.sweeps import sweep

    with tempfile.TemporaryDirectory() as out:
        kwargs = {"plant": "macro", "parameter": "peakedness", "values": [1.0], "controllers": ["npc"], "seeds": [1]}
        return sweep(out, scenario=scenario.replace(demand_scale=0.3), **kwargs)["markdown"]


# Item 3: a grid too small for SUMO's OD connectors ran as a failed episode (evaluate) or as
# failed runs in a comparison's tables; it is refused up front, with the smallest grid that fits.
@pytest.mark.parametrize(
    ("argv", "blocks"),
    [
        (["evaluate", "--plant", "micro", "--controller", "npc", "--seeds", "1"], "2"),
        (["evaluate", "--plant", "meso", "--controller", "npc", "--seeds", "1"], "3"),
        (["compare", "--plants", "macro", "micro", "--controllers", "npc", "--state-designs"], "2"),
    ],
)
def test_a_grid_too_small_for_sumo_is_refused_before_any_episode(tmp_path: Path, capsys, argv, blocks) -> None:
    pytest.importorskip("libsumo")
    out = tmp_path / "cmp"
    extra = ["--out", str(out)] if argv[0] == "compare" else []
    assert main([*argv, "--grid-blocks", blocks, *extra]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "[1/" not in err, err
    assert err.startswith(f"perimeter-dual: error: Scenario.grid_blocks = {blocks} is too small for the SUMO grid's ")
    assert "allowed: grid_blocks >= 4 (or n_inner_od_points <= " in err and "the macro plant takes any grid" in err
    assert not out.exists()


def test_the_smallest_grid_sumo_takes_builds() -> None:
    from micro.network import check_representable, layout
    from perimeter_dual.core import Scenario
    from perimeter_dual.core.site import GridSite

    assert len(layout(Scenario().replace(grid_blocks=4)).od_in_edges) == 100  # 80 directed links, 2 per link
    check_representable(Scenario(site=GridSite(grid_blocks=2, n_inner_od_points=48)))  # 24 links: the bound
    with pytest.raises(ValueError, match=r"grid_blocks >= 3 \(or n_inner_od_points <= 48\)"):
        check_representable(Scenario(site=GridSite(grid_blocks=2, n_inner_od_points=49)))


# Item 4: a resume with --stop-after below what the folder had trained returned the policy trained
# past it, labelled partial, exit 0. A stop is the first update past it: the folder's checkpoint is
# the stop of every count from the one after its last update's rollout began to what it trained.
def test_a_stop_below_what_the_folder_has_trained_is_refused_and_writes_nothing(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    import json

    from perimeter_dual.cli.train import _train_flags
    from perimeter_dual.rl.config import TrainConfigError
    from tests.test_train_resume import _train

    out = tmp_path / "run"
    first = _train(out, 12, stop_after_episodes=5)
    state = json.loads((out / "checkpoint.json").read_text())
    lowest = state["stops_after_from"]
    assert not first.complete and lowest <= 5 < first.episodes == state["episodes"]
    before = {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}
    assert _train(out, 12, stop_after_episodes=5).episodes == first.episodes  # the same command again
    assert _train(out, 12, stop_after_episodes=lowest).episodes == first.episodes  # the same stop
    with pytest.raises(TrainConfigError, match=rf"^stop_after_episodes {lowest - 1} is below what ") as e:
        _train(out, 12, stop_after_episodes=lowest - 1)
    assert f"({first.episodes} episodes: the stop of stop_after_episodes {lowest} to {first.episodes}); " in str(
        e.value
    )
    assert f"allowed: stop_after_episodes >= {lowest}, or none to go on to the budget" in str(e.value)
    assert e.value.render(_train_flags()).startswith(f"--stop-after {lowest - 1} is below what {out}")
    after = {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}
    assert after == before
    # a finished folder: its last checkpoint is no stop's, so any stop below what it trained is refused
    done = _train(out, 12)
    assert done.complete
    with pytest.raises(TrainConfigError, match=rf"\({done.episodes} episodes\); allowed: stop_after_episodes >= "):
        _train(out, 12, stop_after_episodes=5)
    assert _train(out, 12, stop_after_episodes=done.episodes).episodes == done.episodes


# Item 5: a .sumocfg's settings other than its network, routes, begin, end and scale were dropped in
# silence (additional files, step length, teleport time, routing...): those a run would simulate
# differently without are refused, named; those that change nothing a run simulates are named once.
@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory):
    pytest.importorskip("libsumo")
    from tests.test_site_import import SMALL, _grid_files

    return _grid_files(SMALL, tmp_path_factory.mktemp("probe5"))


def _sumocfg(folder: Path, net: Path, routes: Path, extra: str) -> Path:
    cfg = folder / "run.sumocfg"
    cfg.write_text(
        f'<configuration><input><net-file value="{net}"/><route-files value="{routes}"/></input>{extra}'
        "</configuration>\n"
    )
    return cfg


@pytest.mark.micro
@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (
            '<input><additional-files value="detectors.add.xml"/></input>',
            "<additional-files value='detectors.add.xml'>",
        ),
        (
            '<time><step-length value="0.5"/></time><processing><time-to-teleport value="-1"/></processing>',
            "<step-length value='0.5'>, <time-to-teleport value='-1'>",
        ),
        ('<routing-algorithm value="astar"/>', "<routing-algorithm value='astar'>"),  # outside any section
    ],
)
def test_network_import_refuses_sumocfg_settings_it_does_not_carry_over(grid, tmp_path, capsys, extra, named):
    net, routes, box = grid
    cfg = _sumocfg(tmp_path, net, routes, extra)
    out = tmp_path / "site"
    argv = ["network", "import", "--sumocfg", str(cfg), "--bbox", *map(str, box), "--out", str(out)]
    assert main(argv) == EXIT_ERROR
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"perimeter-dual: error: --sumocfg {cfg}: {named} not carried over by network import")
    assert "give SUMO options with --sumo-args and signal programmes with --signals, or remove them" in err
    assert not out.exists()


@pytest.mark.micro
def test_sumocfg_settings_that_change_no_run_are_named_not_refused(grid, tmp_path) -> None:
    from micro.site_demand import read_sumocfg

    net, routes, _ = grid
    extra = (
        '<output><summary-output value="s.xml"/></output><report><verbose value="true"/></report>'
        '<random_number><seed value="42"/></random_number><tripinfo-output value="t.xml"/>'
    )
    cfg = read_sumocfg(_sumocfg(tmp_path, net, routes, extra))
    assert cfg.routes == (routes.resolve(),)
    assert cfg.ignored == (
        "<summary-output value='s.xml'>",
        "<verbose value='true'>",
        "<seed value='42'>",
        "<tripinfo-output value='t.xml'>",
    )
    assert read_sumocfg(_sumocfg(tmp_path, net, routes, "")).ignored == ()
