"""The registry: one place that turns names into plants and controllers, and every list of names
(the CLI's choices, compare's controllers, training's plants, the state and action designs)
read from it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perimeter_dual.cli import build_parser, main
from perimeter_dual.core.registry import REGISTRY, Entry, Registry, register_controller, take_options
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.experiments.compare import STATE_DESIGNS, Profile, compare
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec, build_controller, build_plant

#: 30 min of demand at a quarter of the study's totals: an episode in well under a second.
SMALL = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, demand_scale=0.25)


class HalfOpen:
    """A toy controller: every meter at the middle of its bounds (a known answer: FixedRate's)."""

    name = "half-open"

    def reset(self, scenario: Scenario) -> None:
        self.scenario = scenario

    def act(self, observation):
        s = self.scenario
        return np.full(s.site.n_feeders, 0.5 * (s.min_rate_veh_h + s.max_rate_veh_h))


def build_half_open(scenario, *, calibration=None, options=None):
    take_options("half-open", options, {})
    return HalfOpen()


@pytest.fixture
def toy():
    register_controller("half-open", build_half_open, summary="every meter half open")
    yield "half-open"
    REGISTRY.unregister("controller", "half-open")


def test_every_list_of_names_comes_from_the_registry():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    choices = {a.dest: a.choices for a in sub["evaluate"]._actions}
    assert tuple(choices["plant"]) == REGISTRY.names("plant") == ("macro", "micro", "meso")
    assert tuple(choices["controller"]) == REGISTRY.names("controller")
    train = {a.dest: a.choices for a in sub["train"]._actions}
    assert tuple(train["state"]) == REGISTRY.names("state") == STATE_DESIGNS
    assert tuple(train["action"]) == REGISTRY.names("action")


def test_a_controller_registered_in_one_call_runs_through_evaluate_and_compare(toy, tmp_path, capsys):
    assert main(["evaluate", "--plant", "macro", "--controller", toy, "fixed", "--seeds", "1", "--json",
                 "--demand-scale", "0.25", "--calibration", "placeholder"]) == 0  # fmt: skip
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    by = {r["controller"]: r for r in rows}
    assert set(by) == {toy, "fixed"}
    # the toy sets the middle of the bounds, as "fixed" does by default: the same episode
    assert by[toy]["tts_h"] == pytest.approx(by["fixed"]["tts_h"], rel=1e-12)
    profile = Profile("tiny", (1, 2), (), ppo_episodes=1)
    result = compare(tmp_path / "cmp", scenario=SMALL, plants=["macro"], controllers=["npc", toy], profile=profile,
                     calibration="placeholder")  # fmt: skip
    assert {r.controller for r in result["records"]} == {"npc", toy}
    table = (tmp_path / "cmp" / "tables" / "tts_macro.csv").read_text()
    assert toy in table


def test_an_added_controller_reaches_a_spawned_worker_and_keys_its_runs(toy):
    spec = RunSpec("macro", toy, 1, SMALL.to_dict(), calibration="placeholder")
    [record] = run_specs([spec], in_process=False)
    assert record.status == "completed", record.message
    assert record.controller == toy
    versions = spec.store_spec()["versions"]
    assert versions["controller_entry_point"].endswith("build_half_open")
    assert "controller_entry_point" not in RunSpec("macro", "fixed", 1, SMALL.to_dict()).store_spec()["versions"]


def test_names_are_checked_in_one_line():
    with pytest.raises(ValueError, match=r"unknown controller 'ppo2'; allowed: npc, fixed, pi"):
        build_controller("ppo2", SMALL)
    with pytest.raises(ValueError, match=r"unknown plant 'aimsun'; allowed: macro, micro, meso"):
        build_plant("aimsun", SMALL)
    with pytest.raises(ValueError, match="already registered"):
        register_controller("pi", build_half_open, summary="a second pi")
    with pytest.raises(ValueError, match="built in"):
        REGISTRY.unregister("controller", "pi")
    with pytest.raises(ValueError, match=r"entry point must be 'package\.module:attribute'"):
        Entry("controller", "x", "no_colon", "x")
    with pytest.raises(ValueError, match="name must be a non-empty string"):
        Entry("controller", 123, build_half_open, "x")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="registry kind must be one of"):
        Registry().names("design")


def test_entry_points_are_imported_on_first_use():
    entry = REGISTRY.entry("controller", "mpc")
    assert entry.entry_point == "perimeter_dual.controllers.builders:build_mpc"
    assert entry.load().__name__ == "build_mpc"
    assert REGISTRY.entry("plant", "macro").load_model_version() >= 1


def test_options_and_values_are_refused_where_they_enter(toy):
    with pytest.raises(ValueError, match=r"'half-open' takes no option\(s\) \['gain'\]; allowed: none"):
        build_controller(toy, SMALL, options={"gain": 1})
    with pytest.raises(ValueError, match="option setpoint_veh must be in"):
        build_controller("pi", SMALL, options={"setpoint_veh": True})
    with pytest.raises(ValueError, match="option setpoint_veh must be in"):
        build_controller("pi", SMALL, options={"setpoint_veh": 1e9})  # past what the region holds at jam
    with pytest.raises(ValueError, match="option rate_veh_h must be in"):
        build_controller("fixed", SMALL, options={"rate_veh_h": complex(100, 1)})
    with pytest.raises(ValueError, match="horizon_cycles must be <= 38"):
        build_controller("mpc", SMALL, options={"horizon_cycles": 100_000}, calibration="placeholder")
    with pytest.raises(ValueError, match="takes no calibration"):
        build_plant("micro", SMALL, calibration="/nonexistent.json")
    with pytest.raises(ValueError, match="takes no plant options"):
        build_plant("macro", SMALL, options={"meso": {}})


class NamedBadly(HalfOpen):
    name = 123


def test_a_controller_whose_name_is_not_a_string_is_refused():
    register_controller("named-badly", lambda s, calibration=None, options=None: NamedBadly(), summary="bad name")
    try:
        with pytest.raises(ValueError, match="its name must be a non-empty string; got 123"):
            build_controller("named-badly", SMALL)
    finally:
        REGISTRY.unregister("controller", "named-badly")


def test_complex_rates_are_refused_by_the_plant():
    from perimeter_dual.core.types import validate_action

    with pytest.raises(ValueError, match="must be real numbers"):
        validate_action(np.full(SMALL.site.n_feeders, 100 + 1j), SMALL)
    with pytest.raises(ValueError, match="must be real numbers"):
        validate_action(np.full(SMALL.site.n_feeders, True), SMALL)


def test_an_option_no_chosen_controller_takes_is_refused(capsys):
    base = ["evaluate", "--plant", "macro", "--controller", "pi", "--seeds", "1"]
    assert main([*base, "--rate", "120"]) == 2
    assert "--rate is an option of fixed; none of the controllers ['pi'] takes it" in capsys.readouterr().err
    assert main([*base, "--policy", "/nonexistent.zip"]) == 2
    assert "--policy is an option of ppo" in capsys.readouterr().err


def test_a_controller_an_installed_package_declares_runs_from_the_command_line(tmp_path, monkeypatch, capsys):
    """A distribution's entry point (group perimeter_dual.controllers) is all the CLI needs."""
    (tmp_path / "toy_gating.py").write_text(
        "import numpy as np\n\n\n"
        "class Shut:\n    name = 'shut'\n\n    def reset(self, scenario):\n        self.s = scenario\n\n"
        "    def act(self, observation):\n        return np.full(self.s.site.n_feeders, self.s.min_rate_veh_h)\n\n\n"
        "def build(scenario, *, calibration=None, options=None):\n    return Shut()\n"
    )
    info = tmp_path / "toy_gating-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-gating\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[perimeter_dual.controllers]\nall-shut = toy_gating:build\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        argv = ["evaluate", "--plant", "macro", "--controller", "all-shut", "--seeds", "1", "--json"]
        assert main([*argv, "--demand-scale", "0.25", "--calibration", "placeholder"]) == 0
        [row] = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
        assert row["controller"] == "all-shut" and row["status"] == "completed"
        assert REGISTRY.entry("controller", "all-shut").summary == "from toy-gating"
    finally:
        REGISTRY.unregister("controller", "all-shut")


def test_what_is_not_a_builder_or_its_product_is_refused():
    with pytest.raises(ValueError, match=r"needs a builder: 'package\.module:attribute' or a callable; got 5"):
        register_controller("q2", 5, summary="x")  # type: ignore[arg-type]
    register_controller("returns-none", lambda s, calibration=None, options=None: None, summary="x")
    try:
        with pytest.raises(ValueError, match="its builder returned None, not a Controller"):
            build_controller("returns-none", SMALL)
    finally:
        REGISTRY.unregister("controller", "returns-none")
    with pytest.raises(ValueError, match="scenario must be a Scenario; got dict"):
        build_plant("macro", SMALL.to_dict())  # type: ignore[arg-type]


def test_a_pi_set_point_past_the_calibrations_jam_is_refused(capsys):
    with pytest.raises(ValueError, match=r"at or past the calibration's jam accumulation .*setpoint_fraction < "):
        build_controller("pi", Scenario(), options={"setpoint_fraction": 3.0})
    assert main(["evaluate", "--plant", "macro", "--controller", "pi-balanced", "--setpoint-fraction", "50"]) == 2
    assert "past the calibration's jam" in capsys.readouterr().err


class _HoldBoundaries:
    """Every boundary at its lower bound, the gates open."""

    def reset(self, plant):
        self.plant = plant

    def act(self, observation):
        return None, np.full((1, len(self.plant.network.boundaries)), self.plant.u_bounds[0])


def test_a_multi_region_controller_registered_in_one_call_runs_and_unknown_ones_are_refused():
    from macro.regions_2013 import two_region_2013_plant
    from perimeter_dual.controllers.regions import run_regions_episode
    from perimeter_dual.core.registry import build_regions_controller, register_regions_controller
    from perimeter_dual.experiments.regions_compare import check_comparison, site_regions_controllers

    assert site_regions_controllers() == ("npc", "pi-outer", "greedy", "pi-regions", "mpc-regions", "ppo-regions")
    register_regions_controller("hold", _HoldBoundaries, summary="every boundary at its lower bound")
    try:
        assert site_regions_controllers()[-1] == "hold"
        check_comparison(["hold", "pi-outer"], [1, 2], 0.1, 1.0)
        held, opened = (
            run_regions_episode(two_region_2013_plant(0.0), build_regions_controller(name), [1])[0]
            for name in ("hold", "npc")
        )
        assert held.tts_h != opened.tts_h
    finally:
        REGISTRY.unregister("regions-controller", "hold")
    with pytest.raises(ValueError, match="unknown regions-controller 'hold'; allowed: npc, pi-outer"):
        build_regions_controller("hold")
    with pytest.raises(ValueError, match=r"controllers must be among \['npc'"):
        check_comparison(["hold"], [1], 0.1, 1.0)
