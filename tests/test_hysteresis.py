"""The region model's unloading branch (macro.ntm.Hysteresis): the factor, the plants, the MPC, the file."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from macro.builders import resolve_calibration
from macro.calibration_file import CALIBRATION_FORMAT_VERSION, load_region_model, write_calibration
from macro.ntm import Hysteresis, RegionModel, StackedRegionModel, ntm_substep
from macro.ops import NUMPY_OPS, casadi_ops
from macro.plant import BatchMacroPlant, EpisodeVariant, MacroPlant
from perimeter_dual.controllers import NoControl
from perimeter_dual.controllers.mpc import MPCController
from perimeter_dual.controllers.mpc_model import MPCOptions, cycle_transition, horizon_cost
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode

ca = pytest.importorskip("casadi")  # the mpc extra

SHIPPED = resolve_calibration(None, Scenario()).model
#: A shallow overload unloads 10 % above the loading branch, a deep one 40 % below.
HYSTERESIS = Hysteresis(shallow_gain=0.1, deep_loss=0.4, shallow_peak_veh=1500.0, deep_peak_veh=2500.0)
SHORT = Scenario(demand_duration_s=2700.0, episode_cap_s=3 * 3600.0)


def test_the_factor_is_one_on_the_loading_branch_and_follows_the_peak_below_it() -> None:
    h = HYSTERESIS
    n = np.array([800.0, 1200.0, 3000.0])
    assert np.allclose(h.factor(n, n), 1.0)  # at its peak so far: the loading branch
    assert h.factor(1000.0, 1400.0) == pytest.approx(1.1)  # well below a shallow peak
    assert h.factor(1000.0, 3000.0) == pytest.approx(0.6)  # well below a deep peak
    assert h.factor(1000.0, 2000.0) == pytest.approx(1.0 + 0.1 - 0.5 * 0.5)  # halfway between
    assert h.factor(1975.0, 2000.0) == pytest.approx(1.0 + 0.5 * (0.85 - 1.0))  # half the width below


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"shallow_gain": -1.0}, "shallow_gain > -1"),
        ({"deep_loss": 1.0}, "deep_loss < 1"),
        ({"shallow_peak_veh": 2600.0}, "shallow_peak_veh < deep_peak_veh"),
        ({"width_veh": 0.0}, "width_veh > 0"),
        ({"deep_loss": float("nan")}, "Hysteresis.deep_loss must be a finite number"),
        ({"memory_s": 0.0}, "Hysteresis.memory_s must be a finite number > 0"),
        ({"memory_s": float("inf")}, "Hysteresis.memory_s must be a finite number > 0"),
        ({"memory_s": True}, "Hysteresis.memory_s must be a finite number > 0"),
    ],
)
def test_bad_hysteresis_is_refused_naming_the_field(fields: dict, named: str) -> None:
    with pytest.raises(ValueError, match=named):
        replace(HYSTERESIS, **fields)


def test_a_fading_memory_relaxes_the_peak_toward_n() -> None:
    fading = replace(HYSTERESIS, memory_s=600.0)
    assert fading.relaxation(12.0) == pytest.approx(0.02) and HYSTERESIS.relaxation(12.0) == 0.0
    m = 3
    args = (np.zeros(m), 0.0, 0.0, np.zeros(m), np.full(m, 400.0), 12.0)
    for h, expected in ((HYSTERESIS, 3000.0), (fading, None)):
        out = ntm_substep(1000.0, *args, replace(SHIPPED, hysteresis=h), peak_accumulation_veh=3000.0)
        n_next = float(out.accumulation_veh)
        expected = 3000.0 if expected else 3000.0 - 0.02 * (3000.0 - n_next)
        assert float(out.peak_accumulation_veh) == pytest.approx(expected)
    inflow = (np.zeros(m), 0.0, 500.0, np.zeros(m), np.full(m, 400.0), 12.0)  # inner trips fill the region
    rising = ntm_substep(300.0, *inflow, replace(SHIPPED, hysteresis=fading), peak_accumulation_veh=200.0)
    assert float(rising.accumulation_veh) > 300.0
    assert float(rising.peak_accumulation_veh) == pytest.approx(float(rising.accumulation_veh))  # a new peak
    stacked = StackedRegionModel([replace(SHIPPED, hysteresis=fading), SHIPPED])
    peaks = stacked.next_peak_veh(np.array([3000.0, 3000.0]), np.array([1000.0, 1000.0]), 12.0, NUMPY_OPS)
    assert peaks == pytest.approx([2960.0, 3000.0])


def test_a_model_with_hysteresis_round_trips_and_one_without_writes_as_before(tmp_path) -> None:
    model = replace(SHIPPED, hysteresis=HYSTERESIS)
    assert RegionModel.from_dict(json.loads(json.dumps(model.to_dict()))) == model
    fading = replace(SHIPPED, hysteresis=replace(HYSTERESIS, memory_s=900.0))
    assert RegionModel.from_dict(json.loads(json.dumps(fading.to_dict()))) == fading
    assert "memory_s" not in model.to_dict()["hysteresis"]  # a file without one reads as it was written
    assert "hysteresis" not in SHIPPED.to_dict()
    path = write_calibration(tmp_path / "cal.json", Scenario(), model, fit={}, versions={})
    assert json.loads(path.read_text())["format_version"] == CALIBRATION_FORMAT_VERSION == 4
    assert load_region_model(path, Scenario()) == model
    bad = model.to_dict()
    bad["hysteresis"] = {**HYSTERESIS.to_dict(), "depth": 1.0}
    with pytest.raises(ValueError, match=r"'hysteresis' has unknown field\(s\) \['depth'\]"):
        RegionModel.from_dict(bad)


def test_the_transition_with_a_peak_matches_through_casadi() -> None:
    model = replace(SHIPPED, hysteresis=HYSTERESIS)
    m = 3
    args = (np.full(m, 20.0), 30.0, 40.0, np.full(m, 2.0), np.full(m, 400.0), 12.0)
    for n, peak in ((1000.0, 3000.0), (1000.0, 1300.0), (2000.0, 1000.0)):
        ref = ntm_substep(n, args[0], args[1], args[2], args[3], args[4], args[5], model, peak_accumulation_veh=peak)
        n_sym, p_sym = ca.SX.sym("n"), ca.SX.sym("p")
        q, b, endo, exo, rate, dt = args
        ops = casadi_ops(1e-9)
        out = ntm_substep(n_sym, ca.DM(q), b, endo, ca.DM(exo), ca.DM(rate), dt, model, ops, 1.0, p_sym)
        outputs = [out.accumulation_veh, out.trip_completion_veh_h, out.peak_accumulation_veh]
        f = ca.Function("f", [n_sym, p_sym], outputs)
        got = [float(v) for v in f(n, peak)]
        assert got == pytest.approx([ref.accumulation_veh, ref.trip_completion_veh_h, ref.peak_accumulation_veh])
    plain = ntm_substep(1000.0, *args, model)  # no peak carried: the loading branch
    assert plain.trip_completion_veh_h == pytest.approx(SHIPPED.trip_completion_veh_h(1000.0))
    assert plain.peak_accumulation_veh is None


def test_the_plant_carries_the_peak_and_a_neutral_hysteresis_changes_nothing() -> None:
    neutral = replace(SHIPPED, hysteresis=replace(HYSTERESIS, shallow_gain=0.0, deep_loss=0.0))
    deep = replace(SHIPPED, hysteresis=replace(HYSTERESIS, shallow_gain=0.0))
    tts = {}
    for name, model in (("none", SHIPPED), ("neutral", neutral), ("deep", deep)):
        plant = MacroPlant(SHORT, model)
        tts[name] = run_episode(plant, NoControl(), seed=1).tts_h
        peak = float(plant._batch.peak_accumulation[0])
    assert tts["neutral"] == pytest.approx(tts["none"], rel=1e-12)
    # No control overloads the region past the shallow peak, so it unloads slower: more TTS.
    assert peak > 2000.0 and tts["deep"] > 1.03 * tts["none"]


def test_a_stacked_batch_gives_each_member_its_own_branch() -> None:
    deep = replace(SHIPPED, hysteresis=replace(HYSTERESIS, shallow_gain=0.0))
    stacked = StackedRegionModel([SHIPPED, deep])
    g = stacked.trip_completion_veh_h(np.array([1000.0, 1000.0]), NUMPY_OPS, np.array([3000.0, 3000.0]))
    assert g == pytest.approx(
        [SHIPPED.trip_completion_veh_h(1000.0), 0.6 * SHIPPED.trip_completion_veh_h(1000.0)], rel=1e-3
    )
    alone = [run_episode(MacroPlant(SHORT, m), NoControl(), seed=2).tts_h for m in (SHIPPED, deep)]
    batch = BatchMacroPlant(SHORT, SHIPPED)
    batch.reset([2, 2], variants=[EpisodeVariant(model=SHIPPED), EpisodeVariant(model=deep)])
    while not (batch.truncated or np.all(batch.finished)):
        batch.step(None)
    together = batch.tts_inside_h + batch.tts_outside_h
    assert together == pytest.approx(alone, rel=2e-3)  # the stacked G is tabulated on a 1 veh grid
    assert alone[1] > alone[0]


def test_the_mpc_predicts_on_the_branch_of_the_observed_peak() -> None:
    model = replace(SHIPPED, hysteresis=HYSTERESIS)
    mpc = MPCController(model=model, options=MPCOptions(horizon_cycles=3))
    mpc.reset(SHORT)
    state = np.array([1000.0, 50.0, 20.0])
    endo, exo = np.full(8, 3.0), np.full(8, 6.0)
    for peak in (0.0, 1300.0, 3000.0):
        mpc.peak_veh = peak
        (n, _, _), _ = cycle_transition(
            (state[0], np.array([state[1]]), state[2]),
            SHORT.site.n_feeders * 200.0,
            endo,
            exo,
            mpc.options.substep_s,
            replace(mpc.model, entry_capacity_veh_h=mpc.model.entry_capacity_veh_h * SHORT.site.n_feeders),
            NUMPY_OPS,
            peak,
        )
        assert mpc._predict_cycle(state, 200.0, endo, exo)[0] == pytest.approx(float(n), abs=3.0)  # smoothed ops
    # fewer completions below a deep peak: the state one cycle on holds more vehicles
    mpc.peak_veh = 3000.0
    deep = mpc._predict_cycle(state, 200.0, endo, exo)[0]
    mpc.peak_veh = 0.0
    assert deep > mpc._predict_cycle(state, 200.0, endo, exo)[0] + 50.0
    cost = {p: horizon_cost(_agg(state), np.full(3, 200.0), np.tile(endo, (3, 1)), np.tile(exo, (3, 1)),
                            scenario=SHORT, model=model, options=mpc.options, previous_rate_veh_h=200.0,
                            peak_accumulation_veh=p) for p in (0.0, 3000.0)}  # fmt: skip
    assert cost[3000.0] > cost[0.0]


def _agg(state: np.ndarray):
    from perimeter_dual.controllers.mpc_model import AggregateState

    return AggregateState(*map(float, state))


def test_the_mpc_solves_on_a_model_with_hysteresis_and_tracks_the_peak() -> None:
    model = replace(SHIPPED, hysteresis=HYSTERESIS)
    plant, mpc = MacroPlant(SHORT, model), MPCController(model=model, options=MPCOptions(horizon_cycles=5))
    obs = plant.reset(1)
    mpc.reset(SHORT)
    seen = []
    for _ in range(25):
        obs = plant.step(mpc.act(obs))
        seen.append(float(obs.accumulation_veh))
    assert mpc.peak_veh == pytest.approx(max(seen[:-1]))  # the peak of what it observed
    assert mpc.fallback_pi == 0 and mpc.fallback_previous_plan == 0


def test_the_calibration_recovers_an_unloading_branch(tmp_path) -> None:
    """Loading runs of a macro plant whose region unloads 35 % slower after a deep peak: the fit
    of the unloading branch finds the loss and replays the runs far better than without one."""
    from calibration.loading import LoadingPlan, loading_episode, loading_jobs, pi_loading_jobs
    from calibration.receiving import fit_hysteresis_by_simulation, replay_loss
    from perimeter_dual.experiments.factory import BUILDERS

    n_crit = SHIPPED.critical_accumulation_veh
    truth = replace(SHIPPED, hysteresis=Hysteresis(0.0, 0.35, 1.3 * n_crit, 1.9 * n_crit, 100.0))
    path = write_calibration(tmp_path / "truth.json", SHORT, truth, fit={}, versions={})
    plan = LoadingPlan(scales=(1.0,), seeds=(1, 2), fixed_rates_veh_h=(150.0,), heldout_seeds=(2,), mode="macro")
    jobs = [*loading_jobs(SHORT, plan), *pi_loading_jobs(SHORT, plan, n_crit)]
    runs = [(job, loading_episode(job, BUILDERS)) for job in ({**j, "plant_calibration": str(path)} for j in jobs)]
    without = replay_loss(SHIPPED, runs, [1, 2], BUILDERS)
    fitted = fit_hysteresis_by_simulation(SHIPPED, runs, [1, 2], builders=BUILDERS, max_evaluations=20)
    assert fitted.loss < 0.2 * without
    assert fitted.model.hysteresis is not None and fitted.model.hysteresis.deep_loss > 0.15
    assert replay_loss(fitted.model, runs, [1, 2], BUILDERS) == pytest.approx(fitted.loss)
