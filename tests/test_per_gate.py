"""Unequal feeder demand, queue-balanced PI and who waits (feeder fairness), on both plants."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from macro import BatchMacroPlant, MacroOptions, MacroPlant
from perimeter_dual.cli import main
from perimeter_dual.controllers import PIController, QueueBalancedPI, balanced_split, pi_gains_from_mfd
from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.demand import EXOGENOUS, sample_trips
from perimeter_dual.core.fairness import FeederFairness, feeder_fairness, gini_index, jain_index
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.runner import run_episode
from perimeter_dual.core.site import GridSite
from perimeter_dual.core.store import strict_json
from perimeter_dual.experiments.factory import build_controller
from perimeter_dual.experiments.tables import fairness_table

SMALL = Scenario(demand_scale=0.5, demand_duration_s=2700.0, episode_cap_s=7200.0)
SKEWED = SMALL.replace(feeder_skew=3.0, skewed_side="east")
GAINS = pi_gains_from_mfd(1200.0, 96.0)


# -- the scenario and the demand --------------------------------------------------------------
def test_a_uniform_scenario_keeps_its_identity() -> None:
    # the fingerprint seeds every draw and keys every stored result: the new fields leave it alone
    assert DEFAULT_SCENARIO.fingerprint() == "d7cb8cde57bea8c4"
    assert "feeder_skew" not in DEFAULT_SCENARIO.to_dict()
    assert Scenario(feeder_skew=1, skewed_side="west") == DEFAULT_SCENARIO
    skewed = DEFAULT_SCENARIO.replace(feeder_skew=3)
    assert skewed.fingerprint() != DEFAULT_SCENARIO.fingerprint()
    assert Scenario.from_dict(skewed.to_dict()) == skewed


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"feeder_skew": -1.0}, "Scenario.feeder_skew must be in (0, 100]"),
        ({"feeder_skew": 0.0}, "Scenario.feeder_skew must be in (0, 100]"),
        ({"feeder_skew": float("nan")}, "Scenario.feeder_skew must be a finite number"),
        ({"feeder_skew": 2.0, "skewed_side": "up"}, "Scenario.skewed_side must be one of south, east, north, west"),
    ],
)
def test_bad_skew_names_the_field(changes: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace("]", r"\]")):
        Scenario(**changes)


def test_feeder_shares_and_storage_come_from_the_scenario() -> None:
    shares = np.asarray(SKEWED.feeder_demand_shares())
    n = SKEWED.site.intersections_per_side
    assert shares.sum() == pytest.approx(1.0)
    east = shares[n : 2 * n]
    assert np.allclose(east / np.delete(shares, np.s_[n : 2 * n]).mean(), 3.0)
    assert np.allclose(np.asarray(SMALL.feeder_demand_shares()), 1 / SMALL.site.n_feeders)
    # 60 % of a 170 m two-lane feeder at 7.5 m per queued vehicle
    assert DEFAULT_SCENARIO.site.feeder_storage_veh == pytest.approx(0.6 * 170 * 2 / 7.5)


def test_skewed_trips_follow_the_shares_and_keep_the_total() -> None:
    n = DEFAULT_SCENARIO.site.intersections_per_side
    skewed = DEFAULT_SCENARIO.replace(feeder_skew=3.0)  # north: feeders 2n .. 3n-1
    counts = np.zeros(DEFAULT_SCENARIO.site.n_feeders)
    totals = []
    for seed in range(1, 6):
        trips = sample_trips(skewed, seed)
        exo = trips.kind == EXOGENOUS
        counts += np.bincount(trips.origin[exo], minlength=skewed.site.n_feeders)
        totals.append(trips.n_exogenous)
    north = counts[2 * n : 3 * n].mean()
    others = np.delete(counts, np.s_[2 * n : 3 * n]).mean()
    assert north / others == pytest.approx(3.0, rel=0.05)
    assert np.mean(totals) == pytest.approx(skewed.total_exogenous_trips, rel=0.02)
    uniform = sample_trips(DEFAULT_SCENARIO, 1)
    assert np.bincount(uniform.origin[uniform.kind == EXOGENOUS]).max() < 1.5 * uniform.n_exogenous / 24


def test_the_macro_plant_splits_expected_demand_by_the_shares() -> None:
    plant = BatchMacroPlant(SKEWED, options=MacroOptions(demand="expected"))
    plant.reset([1])
    arrivals = plant._exo.sum(axis=(0, 1))
    assert np.allclose(arrivals / arrivals.sum(), SKEWED.feeder_demand_shares())


# -- fairness ---------------------------------------------------------------------------------
def test_gini_and_jain_of_known_values() -> None:
    assert gini_index([1.0, 1.0, 1.0]) == 0.0
    assert gini_index([0.0, 0.0, 0.0, 4.0]) == pytest.approx(0.75)
    assert jain_index([2.0, 2.0]) == 1.0
    assert jain_index([0.0, 0.0, 0.0, 4.0]) == pytest.approx(0.25)
    assert jain_index([0.0, 0.0]) == 1.0 and gini_index([0.0, 0.0]) == 0.0
    with pytest.raises(ValueError, match="values >= 0"):
        gini_index([-1.0, 1.0])


def test_feeder_fairness_of_a_hand_series() -> None:
    # two feeders, two cycles of 60 s: feeder 0 holds 10 then 40 veh (storage 30), feeder 1 nothing
    f = feeder_fairness([[10.0, 0.0], [40.0, 0.0]], 60.0, [5, 0], 30.0)
    # vehicle-minutes of feeder 0: 0.5*(0+10) + 0.5*(10+40) = 30 over 5 trips; feeder 1 has no trip
    assert f.delay_min[0] == pytest.approx(6.0) and np.isnan(f.delay_min[1])
    assert (f.gini, f.jain) == (0.0, 1.0)  # one measured feeder
    assert f.max_feeder_queue_veh == 40.0 and f.max_spillback_veh == 10.0
    assert f.spillback_veh_h == pytest.approx(0.5 * 10.0 * 60.0 / 3600.0)
    back = FeederFairness.from_dict(json.loads(json.dumps(strict_json(f.to_dict()))))
    assert back.delay_min[0] == f.delay_min[0] and np.isnan(back.delay_min[1])
    with pytest.raises(ValueError, match=r"shape \(cycles, 3\)"):
        feeder_fairness([[1.0, 2.0]], 60.0, [1, 1, 1], 30.0)
    with pytest.raises(ValueError, match="missing the field 'gini'"):
        FeederFairness.from_dict({"delay_min": []})


def test_every_episode_record_says_who_waited_and_survives_json() -> None:
    result = run_episode(MacroPlant(SKEWED), PIController(GAINS), 3)
    record = result.record(with_series=True)
    assert len(record.series.meter_queue_veh[0]) == SKEWED.site.n_feeders
    fairness = record.fairness
    trips = sample_trips(SKEWED, 3)
    per_feeder = np.bincount(trips.origin[trips.kind == EXOGENOUS], minlength=SKEWED.site.n_feeders)
    queue = np.vstack([np.zeros(SKEWED.site.n_feeders), np.asarray(record.series.meter_queue_veh)])
    veh_min = 0.5 * (queue[1:] + queue[:-1]).sum(axis=0) * SKEWED.control_cycle_s / 60.0
    assert np.allclose(fairness.delay_min, veh_min / per_feeder)
    back = EpisodeRecord.from_json(json.loads(json.dumps(strict_json(record.to_json()))))
    assert back.fairness == fairness and back.series.meter_queue_veh == record.series.meter_queue_veh
    doc = strict_json(record.to_json())
    doc["feeder_fairness"]["gini"] = "high"
    with pytest.raises(ValueError, match="feeder_fairness: every field must be a number"):
        EpisodeRecord.from_json(doc)
    doc["series"]["meter_queue_veh"][0] = 3.0
    doc["feeder_fairness"] = {}
    with pytest.raises(ValueError, match=r"series.meter_queue_veh\[0\] must be a list"):
        EpisodeRecord.from_json(doc)


# -- queue-balanced PI ------------------------------------------------------------------------
@settings(max_examples=50, deadline=None)
@given(
    queues=st.lists(st.floats(0.0, 300.0), min_size=24, max_size=24),
    fraction=st.floats(0.0, 1.0),
)
def test_the_balanced_split_keeps_the_total_and_the_bounds(queues: list[float], fraction: float) -> None:
    low, high = 50.0, 300.0
    total = 24 * (low + fraction * (high - low))
    rates = balanced_split(total, np.asarray(queues), np.zeros(24), 27.2, 96.0, (low, high))
    assert rates.sum() == pytest.approx(total, rel=1e-9, abs=1e-6)
    assert np.all(rates >= low - 1e-9) and np.all(rates <= high + 1e-9)
    # a longer queue never gets a lower rate
    order = np.argsort(queues)
    assert np.all(np.diff(rates[order]) >= -1e-9)


def test_the_split_levels_the_relative_queues_where_the_bounds_allow() -> None:
    queue = np.array([[10.0, 20.0, 30.0, 40.0]])
    rates = balanced_split(np.array([4 * 200.0]), queue, np.zeros((1, 4)), 10.0, 3600.0, (0.1, 1000.0))
    after = queue - rates  # one hour at the rates: every queue left at the same level
    assert np.allclose(after, after.mean()) and rates.shape == (1, 4)
    with pytest.raises(ValueError, match=r"total_veh_h must lie in \[200.0, 1200.0\]"):
        balanced_split(100.0, np.zeros(4), np.zeros(4), 10.0, 96.0, (50.0, 300.0))


def test_balanced_pi_commands_pi_total_and_conserves_vehicles_on_a_batch() -> None:
    plant = BatchMacroPlant(SKEWED)
    pi, balanced = PIController(GAINS), QueueBalancedPI(GAINS)
    pi.reset(SKEWED)
    balanced.reset(SKEWED)
    obs = plant.reset([1, 2, 3])
    while not plant.truncated and not np.all(plant.finished):
        rate = balanced.act(obs)
        assert rate.shape == (3, SKEWED.site.n_feeders)
        assert np.allclose(rate.sum(axis=1), pi.act(obs).sum(axis=1))
        obs = plant.step(rate)
        assert np.all(np.abs(plant.generated - plant.completed - plant.remaining_veh) < 1e-6 * SKEWED.total_trips)


def test_balanced_pi_lowers_tts_and_inequality_on_a_skewed_macro_scenario() -> None:
    skewed = DEFAULT_SCENARIO.replace(feeder_skew=3.0)
    pi = run_episode(MacroPlant(skewed), build_controller("pi", skewed), 1)
    balanced = run_episode(MacroPlant(skewed), build_controller("pi-balanced", skewed), 1)
    again = run_episode(MacroPlant(skewed), build_controller("pi-balanced", skewed), 1)
    assert balanced.summary == again.summary and balanced.fairness == again.fairness
    assert balanced.tts_h < pi.tts_h
    assert balanced.fairness.gini < pi.fairness.gini
    assert balanced.fairness.spillback_veh_h < pi.fairness.spillback_veh_h
    header, rows = fairness_table([pi.record(), balanced.record()], "macro", ["pi", "pi-balanced"])
    assert [r[0] for r in rows] == ["pi", "pi-balanced"] and header[5] == "Gini"


def test_the_cli_takes_a_skew_and_refuses_a_bad_one(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["evaluate", "--plant", "macro", "--controller", "pi-balanced", "--seeds", "1"]
    small = ["--grid-blocks", "2", "--demand-scale", "0.2"]  # a demand the 2x2 grid's placeholder model serves
    assert main([*args, "--feeder-skew", "2", "--skewed-side", "south", "--json", *small]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["scenario"]["feeder_skew"] == 2.0 and doc["feeder_fairness"]["jain"] > 0
    assert main([*args, "--feeder-skew", "200"]) == 2
    assert "Scenario.feeder_skew must be in (0, 100]" in capsys.readouterr().err


# -- the per-gate MPC -------------------------------------------------------------------------
def test_gate_classes_follow_the_demand_shares() -> None:
    from perimeter_dual.controllers import gate_classes

    assert [c.tolist() for c in gate_classes(SMALL)] == [list(range(SMALL.site.n_feeders))]
    n = SKEWED.site.intersections_per_side
    heavy, light = gate_classes(SKEWED)
    assert heavy.tolist() == list(range(n, 2 * n)) and len(light) == SKEWED.site.n_feeders - n


def test_the_lumped_class_prediction_is_the_per_meter_ntm() -> None:
    """With equal queues and rates inside each class, one cycle of the MPC's class prediction is
    the plant's per-meter NTM summed over each class (up to the smoothing)."""
    from macro.ntm import default_region_model, ntm_substep
    from perimeter_dual.controllers import gate_classes
    from perimeter_dual.controllers.mpc_gates import GateClassMPC

    controller = GateClassMPC(spillback_weight=0.0)
    controller.reset(SKEWED)
    classes = gate_classes(SKEWED)
    import casadi as ca

    from perimeter_dual.controllers.mpc_model import scaled_casadi_ops

    fn, n_states, n_rates = controller._prediction(SKEWED, scaled_casadi_ops(0.03, 0.01), 8)
    assert (n_states, n_rates) == (4, 2)
    per_gate_queue = {0: 40.0, 1: 10.0}
    rates = np.array([300.0, 120.0])
    queue = np.empty(SKEWED.site.n_feeders)
    rate = np.empty(SKEWED.site.n_feeders)
    for i, gates in enumerate(classes):
        queue[gates], rate[gates] = per_gate_queue[i], rates[i]
    exo_total, endo = 20.0, 30.0
    shares = np.asarray(SKEWED.feeder_demand_shares())
    n, b, q = 1000.0, 50.0, queue.copy()
    for _ in range(8):
        out = ntm_substep(n, q, b, endo, exo_total * shares, rate, 12.0, default_region_model())
        n, b, q = out.accumulation_veh, out.inner_backlog_veh, out.feeder_queue_veh
    x0 = [1000.0, 50.0, *[queue[g].sum() for g in classes]]
    x_next = np.asarray(fn(x0, rates, [endo] * 8, [exo_total] * 8, 0.0)[0]).ravel()  # no hysteresis: peak unread
    expected = [n, b, *[q[g].sum() for g in classes]]
    np.testing.assert_allclose(x_next, expected, rtol=0.02, atol=1.0)
    assert isinstance(fn, ca.Function)


def test_mpc_gates_plans_per_class_and_acts_per_gate_on_a_skewed_scenario() -> None:
    from perimeter_dual.controllers.mpc_gates import GateClassMPC
    from perimeter_dual.controllers.mpc_model import MPCOptions

    controller = GateClassMPC(options=MPCOptions(horizon_cycles=5))
    result = run_episode(MacroPlant(SKEWED), controller, 2)
    info = result.controller_info
    assert info["gate_classes"] == [6, 18] and info["solves"] == len(result.series.time_s)
    assert controller.last_plan.rates_veh_h.shape == (5, 2)
    assert result.summary.status == "completed"
    assert result.summary.trips_completed == pytest.approx(result.summary.trips_generated, abs=1.0)
    pi = run_episode(MacroPlant(SKEWED), PIController(GAINS), 2)
    assert result.fairness.gini < pi.fairness.gini
    with pytest.raises(ValueError, match="spillback_weight must be a finite number >= 0"):
        GateClassMPC(spillback_weight=-1.0)


def test_a_rate_vector_of_the_wrong_length_is_refused() -> None:
    plant = MacroPlant(SKEWED)
    plant.reset(1)
    with pytest.raises(ValueError, match=r"one rate per meter \(last axis 24\)"):
        plant.step(np.full(23, 100.0))


@pytest.mark.micro
def test_skewed_demand_and_balanced_pi_on_sumo() -> None:
    """The skew reaches SUMO (the skewed side's meters release more vehicles, as its trips say),
    and pi-balanced runs a whole small SUMO episode with every trip and its fairness counted."""
    from micro import MicroPlant

    small = Scenario(
        name="micro-test",
        site=GridSite(grid_blocks=2, n_inner_od_points=10),
        demand_scale=0.05,
        episode_cap_s=3 * 3600.0,
    ).replace(exogenous_trips=30000.0, demand_duration_s=1800.0, n_demand_intervals=1, feeder_skew=4.0)
    plant = MicroPlant(small)
    result = run_episode(plant, build_controller("pi-balanced", small, calibration="placeholder"), 2)
    plant.close()
    s = result.summary
    assert s.status == "completed" and s.trips_completed == s.trips_generated
    trips = sample_trips(small, 2)
    per_feeder = np.bincount(trips.origin[trips.kind == EXOGENOUS], minlength=small.site.n_feeders)
    n = small.site.intersections_per_side
    north = slice(2 * n, 3 * n)
    assert per_feeder[north].mean() > 2.5 * np.delete(per_feeder, np.s_[north]).mean()
    released = plant.meter_released_veh.sum(axis=0)
    assert released.sum() == pytest.approx(per_feeder.sum(), abs=0.5)  # every exogenous trip passed a meter
    assert released[north].mean() > 2.5 * np.delete(released, np.s_[north]).mean()
    fairness = result.fairness
    assert fairness is not None and len(fairness.delay_min) == small.site.n_feeders
    assert all(np.isfinite(fairness.delay_min)) and fairness.max_feeder_queue_veh > 0
