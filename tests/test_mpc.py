"""Tests of the CasADi MPC reference controller and the bang-bang baseline (perimeter_dual/controllers/)."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from macro.mfd import TrapezoidMFD
from macro.ntm import default_region_model, ntm_substep
from macro.ops import NUMPY_OPS, casadi_ops
from macro.plant import MacroPlant
from perimeter_dual.controllers.bang_bang import BangBangController
from perimeter_dual.controllers.basic import NoControl, PIController, pi_gains_from_mfd
from perimeter_dual.controllers.mpc import MPCController
from perimeter_dual.controllers.mpc_model import (
    MPCOptions,
    MPCPlan,
    aggregate_region_model,
    cycle_transition,
    estimate_state,
    forecast_arrivals,
    horizon_cost,
    scaled_casadi_ops,
)
from perimeter_dual.core import DemandProfile, Observation, Scenario
from perimeter_dual.core.runner import run_episode

ca = pytest.importorskip("casadi")  # the mpc extra

MODEL = default_region_model()
#: A short, congesting scenario: 30 min of demand at a quarter of the study's totals.
SHORT = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, demand_scale=0.25)


def _observation(
    scenario: Scenario, time_s: float, accumulation_veh: float, queue_veh: float, backlog_veh: float = 0.0
) -> Observation:
    m = scenario.site.n_feeders
    return Observation(
        time_s=time_s,
        accumulation_veh=accumulation_veh,
        inner_density_veh_km=accumulation_veh / scenario.site.inner_link_length_km,
        feeder_density_veh_km=queue_veh / scenario.site.feeder_link_length_km,
        feeder_queue_veh=np.full(m, queue_veh / m),
        trips_completed_veh=0.0,
        production_veh_km_h=0.0,
        future_demand_veh=np.zeros(4),
        trips_generated_veh=accumulation_veh + queue_veh + backlog_veh + 1000.0,
        trips_finished_veh=1000.0,
        done=False,
    )


# -- the prediction model -----------------------------------------------------------------


@pytest.mark.parametrize("accumulation_veh", [0.0, 300.0, 1200.0, 2600.0, 3600.0, 5000.0, 5600.0])
@pytest.mark.parametrize("backend", ["casadi_ops", "scaled_casadi_ops"])
def test_ntm_through_casadi_ops_with_tiny_smoothing_matches_numpy(accumulation_veh: float, backend: str) -> None:
    rng = np.random.default_rng(7)
    m, dt = 24, 12.0
    queue = rng.uniform(0.0, 60.0, m)
    queue[:5] = 0.0  # some empty meters: the min(queue, rate dt) branch
    exo = rng.uniform(0.0, 2.0, m)
    rate = rng.uniform(50.0, 900.0, m)
    backlog, endo = 30.0, 45.0
    ref = ntm_substep(accumulation_veh, queue, backlog, endo, exo, rate, dt, MODEL, NUMPY_OPS)

    n_sym, q_sym, b_sym = ca.SX.sym("n"), ca.SX.sym("q", m), ca.SX.sym("b")
    ops = casadi_ops(1e-7) if backend == "casadi_ops" else scaled_casadi_ops(1e-9, 1e-7)
    out = ntm_substep(n_sym, q_sym, b_sym, endo, ca.DM(exo), ca.DM(rate), dt, MODEL, ops)
    f = ca.Function(
        "step",
        [n_sym, q_sym, b_sym],
        [
            out.accumulation_veh,
            out.feeder_queue_veh,
            out.inner_backlog_veh,
            out.completed_veh,
            out.vehicle_hours_inside,
            out.vehicle_hours_outside,
        ],
    )
    got = [np.asarray(v, dtype=float).ravel() for v in f(accumulation_veh, queue, backlog)]
    expected = [
        ref.accumulation_veh,
        ref.feeder_queue_veh,
        ref.inner_backlog_veh,
        ref.completed_veh,
        ref.vehicle_hours_inside,
        ref.vehicle_hours_outside,
    ]
    for g, e in zip(got, expected):
        np.testing.assert_allclose(g, np.ravel(e), rtol=1e-6, atol=1e-5)


def test_default_smoothing_stays_close_to_the_exact_ntm_over_a_cycle() -> None:
    agg = aggregate_region_model(MODEL, 24)
    endo, exo = forecast_arrivals(DemandProfile(Scenario()), 3600.0, 1, 12.0)
    x_sym, r_sym = ca.SX.sym("x", 3), ca.SX.sym("r")
    x_next, vh = cycle_transition(
        (x_sym[0], x_sym[1], x_sym[2]),
        r_sym,
        endo[0],
        exo[0],
        12.0,
        agg,
        scaled_casadi_ops(MPCOptions().smoothing_relative, MPCOptions().smoothing_absolute),
    )
    f = ca.Function("cycle", [x_sym, r_sym], [ca.vertcat(*x_next), vh])
    for state, total_rate in [((1100.0, 900.0, 0.0), 24 * 200.0), ((2800.0, 30.0, 5.0), 24 * 300.0)]:
        n, q, b = state
        exact_x, exact_vh = cycle_transition((n, np.array([q]), b), total_rate, endo[0], exo[0], 12.0, agg, NUMPY_OPS)
        smooth_x, smooth_vh = f(np.array(state), total_rate)
        exact = np.concatenate([np.ravel(v) for v in exact_x])
        np.testing.assert_allclose(np.asarray(smooth_x).ravel(), exact, rtol=2e-3, atol=0.5)
        assert abs(float(smooth_vh) - float(exact_vh)) < 1e-3 * float(exact_vh) + 0.05


def test_aggregate_model_is_exact_when_every_meter_has_the_same_queue() -> None:
    m, dt = 24, 12.0
    agg = aggregate_region_model(MODEL, m)
    for n in (800.0, 1500.0, 3000.0):
        queue, exo, rate = np.full(m, 40.0), np.full(m, 1.5), np.full(m, 180.0)
        per_meter = ntm_substep(n, queue, 10.0, 40.0, exo, rate, dt, MODEL, NUMPY_OPS)
        lumped = ntm_substep(n, np.array([queue.sum()]), 10.0, 40.0, np.array([exo.sum()]), m * 180.0, dt, agg)
        assert float(lumped.accumulation_veh) == pytest.approx(float(per_meter.accumulation_veh))
        assert float(lumped.feeder_queue_veh[0]) == pytest.approx(float(per_meter.feeder_queue_veh.sum()))
        assert float(lumped.vehicle_hours_outside) == pytest.approx(float(per_meter.vehicle_hours_outside))


def test_forecast_arrivals_sum_to_the_profile() -> None:
    s = Scenario()
    profile = DemandProfile(s)
    endo, exo = forecast_arrivals(profile, 1000.0, 5, 12.0)
    assert endo.shape == exo.shape == (5, 8)
    expected = profile.future_demand(1000.0, 5 * s.control_cycle_s)
    assert endo.sum() == pytest.approx(expected[3])
    assert exo.sum() == pytest.approx(expected[1])
    late_endo, late_exo = forecast_arrivals(profile, s.demand_duration_s + 10.0, 3, 12.0)
    assert late_endo.sum() == 0.0 and late_exo.sum() == 0.0


def test_state_estimate_recovers_the_unobserved_inner_backlog_on_the_macro_plant() -> None:
    plant = MacroPlant(Scenario(demand_scale=1.0))  # the study's demand jams the default model
    obs = plant.reset(1)
    backlog = 0.0
    for _ in range(120):  # no control: the region jams and endogenous trips back up at their origins
        obs = plant.step(None)
        backlog = plant.summary().extra["inner_backlog_veh"]
        if backlog > 50.0:
            break
    assert backlog > 50.0
    state = estimate_state(obs)
    assert state.accumulation_veh == pytest.approx(obs.accumulation_veh)
    assert state.feeder_queue_veh == pytest.approx(float(np.sum(obs.feeder_queue_veh)))
    assert state.inner_backlog_veh == pytest.approx(backlog, abs=1e-6)


def test_scaled_smoothing_bounds_the_exact_min_and_max() -> None:
    ops = scaled_casadi_ops(0.03, 0.01)
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    f = ca.Function("minmax", [a, b], [ops.minimum(a, b), ops.maximum(a, b)])
    for x, y in [(0.0, 24.0), (1.448, 1.0), (14000.0, 4667.0), (5.0, 5.0), (0.0, 0.0)]:
        lo, hi = (float(v) for v in f(x, y))
        width = np.sqrt(0.03**2 * (x * x + y * y) + 0.01**2)
        assert min(x, y) - width / 2 - 1e-12 <= lo <= min(x, y)
        assert max(x, y) <= hi <= max(x, y) + width / 2 + 1e-12
    # the receiving fraction in free flow stays within 2% of 1 (an absolute width of 1 would give 0.68)
    lo, _ = f(1.448, 1.0)
    assert float(lo) > 0.98


@pytest.mark.parametrize(
    ("time_s", "state_veh"),
    [(0.0, (0.0, 0.0, 0.0)), (576.0, (298.0, 84.0, 4.0)), (1056.0, (1373.0, 727.0, 71.0))],
)
def test_cold_solves_converge_quickly_on_states_seen_on_sumo(time_s: float, state_veh: tuple[float, ...]) -> None:
    # states logged from a SUMO (meso) episode where an absolute smoothing width of 0.1 veh
    # needed 100 to 200 IPOPT iterations (or failed): queues about to empty
    s = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, demand_scale=0.3)
    controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=10, warm_start=False))
    controller.reset(s)
    plan = controller.plan(_observation(s, time_s, state_veh[0], state_veh[1], state_veh[2]))
    assert plan.success, plan.status
    assert plan.iterations <= 40


# -- optimality against brute force -------------------------------------------------------


@pytest.mark.parametrize(
    ("time_s", "accumulation_veh", "queue_veh", "penalty_veh_h"),
    [
        (3600.0, 1100.0, 800.0, 5.0),
        (3600.0, 1400.0, 1500.0, 0.0),
        (4200.0, 1250.0, 600.0, 5.0),
        (4000.0, 900.0, 2000.0, 0.0),
    ],
)
def test_mpc_is_within_one_percent_of_brute_force_on_a_coarse_rate_grid(
    time_s: float, accumulation_veh: float, queue_veh: float, penalty_veh_h: float
) -> None:
    s = Scenario()
    options = MPCOptions(horizon_cycles=3, rate_change_penalty_veh_h=penalty_veh_h)
    controller = MPCController(model=MODEL, options=options)
    controller.reset(s)
    obs = _observation(s, time_s, accumulation_veh, queue_veh)
    state = estimate_state(obs)
    endo, exo = forecast_arrivals(DemandProfile(s), time_s, options.horizon_cycles, options.substep_s)

    def cost(rates: np.ndarray) -> float:
        return horizon_cost(
            state, rates, endo, exo, scenario=s, model=MODEL, options=options, previous_rate_veh_h=s.max_rate_veh_h
        )

    grid = np.linspace(s.min_rate_veh_h, s.max_rate_veh_h, 6)
    brute_force = min(cost(np.array(r)) for r in itertools.product(grid, repeat=options.horizon_cycles))
    plan = controller.plan(obs)
    assert plan.success, plan.status
    assert np.all((plan.rates_veh_h >= s.min_rate_veh_h) & (plan.rates_veh_h <= s.max_rate_veh_h))
    assert cost(plan.rates_veh_h) <= 1.01 * brute_force


# -- episodes and fallbacks -----------------------------------------------------------------


def test_short_episode_runs_with_successful_solves_and_reports_its_statistics() -> None:
    controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=5))
    result = run_episode(MacroPlant(SHORT), controller, 1)
    info = result.controller_info
    assert result.summary.status == "completed"
    assert info["solves"] == len(result.series.time_s)
    assert info["fallback_pi"] == 0 and info["fallback_previous_plan"] == 0
    assert info["solver_failures"] == 0
    assert info["solve_ms_median"] > 0 and info["solve_ms_p95"] >= info["solve_ms_median"]
    rates = np.asarray(result.series.metering_rate_veh_h)
    assert np.all((rates >= SHORT.min_rate_veh_h - 1e-9) & (rates <= SHORT.max_rate_veh_h + 1e-9))
    assert result.summary.clipped_actions == 0


def test_shooting_over_sub_steps_gives_the_same_plan_as_over_cycles() -> None:
    s = Scenario()
    obs = _observation(s, 4000.0, 900.0, 2000.0)
    plans = []
    for per_node in (None, 2):
        controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=4, shooting_substeps=per_node))
        controller.reset(s)
        plans.append(controller.plan(obs))
    assert plans[0].success and plans[1].success
    np.testing.assert_allclose(plans[0].rates_veh_h, plans[1].rates_veh_h, atol=0.5)
    assert plans[0].predicted_cost_veh_h == pytest.approx(plans[1].predicted_cost_veh_h, rel=1e-6)
    with pytest.raises(ValueError, match="shooting_substeps"):
        MPCController(options=MPCOptions(shooting_substeps=3)).reset(s)


def test_mpc_solves_with_a_trapezoid_mfd_and_beats_pi() -> None:
    trapezoid = TrapezoidMFD(
        free_flow_slope_per_h=14.0,
        capacity=14000.0,
        jam_accumulation_veh=5400.0,
        congested_slope_per_h=5.6,
        smoothing_veh_h=200.0,
        floor_veh_h=4667.0,
    )
    model = MODEL.with_mfd(trapezoid)
    s = SHORT.replace(demand_scale=0.35)
    mpc = run_episode(MacroPlant(s, model), MPCController(model=model, options=MPCOptions(horizon_cycles=10)), 1)
    pi = run_episode(
        MacroPlant(s, model), PIController(pi_gains_from_mfd(model.critical_accumulation_veh, s.control_cycle_s)), 1
    )
    assert mpc.controller_info["solver_failures"] == 0
    assert mpc.tts_h < pi.tts_h


def test_solver_forced_to_fail_falls_back_to_pi_and_the_episode_completes() -> None:
    controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=5, max_iter=1))
    result = run_episode(MacroPlant(SHORT), controller, 1)
    info = result.controller_info
    assert result.summary.status == "completed"
    assert info["fallback_pi"] == info["solves"] == len(result.series.time_s)
    assert info["fallback_previous_plan"] == 0
    assert "Maximum_Iterations_Exceeded" in info["statuses"]
    # with every solve failed the MPC is the shadow PI: the same episode as PI alone
    pi = run_episode(MacroPlant(SHORT), PIController(pi_gains_from_mfd(1200.0, SHORT.control_cycle_s)), 1)
    assert result.tts_h == pytest.approx(pi.tts_h)


def test_absurd_time_limit_is_a_counted_fallback_not_a_crash() -> None:
    controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=5, max_wall_time_s=1e-9))
    result = run_episode(MacroPlant(SHORT), controller, 2)
    assert result.summary.status == "completed"
    assert result.controller_info["solver_failures"] == result.controller_info["solves"] > 0


def test_failed_solve_applies_the_previous_plan_then_pi(monkeypatch: pytest.MonkeyPatch) -> None:
    s = SHORT
    controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=3))
    controller.reset(s)
    obs = _observation(s, 600.0, 1100.0, 800.0)
    first = controller.act(obs)
    planned = controller.last_plan
    assert planned is not None and planned.success
    np.testing.assert_allclose(first, planned.rates_veh_h[0])

    failed = MPCPlan(
        rates_veh_h=np.full(3, np.nan),
        predicted_cost_veh_h=np.nan,
        status="forced",
        success=False,
        iterations=0,
        solve_s=0.0,
    )
    monkeypatch.setattr(controller, "plan", lambda observation: failed)
    second, third = controller.act(obs), controller.act(obs)
    np.testing.assert_allclose(second, planned.rates_veh_h[1])
    np.testing.assert_allclose(third, planned.rates_veh_h[2])
    assert controller.fallback_previous_plan == 2 and controller.fallback_pi == 0
    fourth = controller.act(obs)  # the plan is used up: PI
    assert controller.fallback_pi == 1
    assert np.all((fourth >= s.min_rate_veh_h) & (fourth <= s.max_rate_veh_h))
    assert controller.info()["solver_failures"] == 3


def test_non_finite_or_batched_observations_are_handled() -> None:
    s = SHORT
    controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=3))
    controller.reset(s)
    bad = dataclasses.replace(_observation(s, 600.0, 1100.0, 800.0), accumulation_veh=float("nan"))
    rates = controller.act(bad)
    assert np.all(np.isfinite(rates)) and controller.fallback_pi == 1
    assert controller.statuses == {"non-finite observation": 1}
    batched = dataclasses.replace(_observation(s, 600.0, 1100.0, 800.0), accumulation_veh=np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="one episode at a time"):
        controller.plan(batched)


def test_noisy_forecast_is_seeded() -> None:
    def tts(options: MPCOptions) -> float:
        return run_episode(MacroPlant(SHORT), MPCController(model=MODEL, options=options), 1).tts_h

    noisy = MPCOptions(horizon_cycles=5, forecast="noisy", forecast_noise_sigma=0.5, forecast_seed=3)
    assert tts(noisy) == tts(noisy)
    assert tts(noisy) != tts(dataclasses.replace(noisy, forecast="perfect"))


def test_reset_reuses_the_problem_for_the_same_scenario_and_rebuilds_for_another() -> None:
    controller = MPCController(model=MODEL, options=MPCOptions(horizon_cycles=2))
    controller.reset(SHORT)
    opti = controller._opti
    controller.reset(SHORT)
    assert controller._opti is opti
    controller.reset(SHORT.replace(max_rate_veh_h=250.0))
    assert controller._opti is not opti


@pytest.mark.parametrize(
    "bad",
    [
        {"horizon_cycles": 0},
        {"horizon_cycles": 2.5},
        {"smoothing_relative": 0.0},
        {"smoothing_absolute": -1.0},
        {"forecast": "oracle"},
        {"max_iter": 0},
        {"max_wall_time_s": float("nan")},
        {"rate_change_penalty_veh_h": -1.0},
        {"forecast_seed": -1},
        {"shooting_substeps": 0},
        {"accumulation_correction": -0.1},
        {"accumulation_correction": 1.5},
    ],
)
def test_options_refuse_bad_values(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError, match="MPCOptions"):
        MPCOptions(**bad)  # type: ignore[arg-type]


def test_options_refuse_unknown_keywords() -> None:
    with pytest.raises(TypeError):
        MPCOptions(horizon=5)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        MPCController(MODEL)  # type: ignore[misc]


def test_substep_must_divide_the_control_cycle() -> None:
    with pytest.raises(ValueError, match="substep_s"):
        MPCController(options=MPCOptions(substep_s=7.0)).reset(Scenario())


# -- the bang-bang baseline -----------------------------------------------------------------


def test_bang_bang_switches_between_the_bounds_at_the_threshold() -> None:
    s = Scenario()
    controller = BangBangController(model=MODEL)
    assert controller.threshold_veh == pytest.approx(MODEL.critical_accumulation_veh)
    controller.reset(s)
    below = controller.act(_observation(s, 0.0, 1000.0, 0.0))
    above = controller.act(_observation(s, 0.0, 1300.0, 0.0))
    assert below.shape == (s.site.n_feeders,) and np.all(below == s.max_rate_veh_h)
    assert np.all(above == s.min_rate_veh_h)
    with pytest.raises(ValueError, match="threshold_veh"):
        BangBangController(threshold_veh=-5.0)


def test_bang_bang_beats_no_control_on_the_macro_plant() -> None:
    bang = run_episode(MacroPlant(Scenario()), BangBangController(model=MODEL), 1)
    npc = run_episode(MacroPlant(Scenario()), NoControl(), 1)
    assert bang.summary.status == "completed"
    assert bang.tts_h < npc.tts_h


# -- the reference on the default scenario --------------------------------------------------


def test_mpc_reaches_a_lower_tts_than_pi_on_the_macro_plant() -> None:
    s = Scenario()
    mpc = run_episode(MacroPlant(s), MPCController(model=MODEL), 1)
    pi = run_episode(
        MacroPlant(s), PIController(pi_gains_from_mfd(MODEL.critical_accumulation_veh, s.control_cycle_s)), 1
    )
    npc = run_episode(MacroPlant(s), NoControl(), 1)
    assert mpc.summary.status == "completed"
    assert mpc.controller_info["fallback_pi"] == 0
    assert mpc.tts_h < pi.tts_h < npc.tts_h


def test_mpc_converges_on_a_piecewise_linear_mfd() -> None:
    """The shipped calibration's form: the prediction rounds its corners so IPOPT converges."""
    from macro.mfd import PiecewiseLinearMFD

    mfd = PiecewiseLinearMFD((0.0, 500.0, 1000.0, 1500.0, 2500.0), (0.0, 7000.0, 11000.0, 9000.0, 4000.0))
    model = MODEL.with_mfd(mfd)
    s = Scenario()
    controller = MPCController(model=model, options=MPCOptions(horizon_cycles=10))
    result = run_episode(MacroPlant(s, model), controller, 1)
    info = result.controller_info
    assert result.summary.status == "completed"
    assert info["solver_failures"] <= 0.05 * info["solves"], info
    pi = run_episode(MacroPlant(s, model), PIController(pi_gains_from_mfd(mfd.critical_accumulation_veh, 96.0)), 1)
    assert result.tts_h < pi.tts_h


def test_piecewise_smoothing_stays_close_to_the_exact_curve() -> None:
    from macro.mfd import PiecewiseLinearMFD

    exact = PiecewiseLinearMFD((0.0, 500.0, 1000.0), (0.0, 7000.0, 3000.0))
    smooth = PiecewiseLinearMFD((0.0, 500.0, 1000.0), (0.0, 7000.0, 3000.0), smoothing_veh=10.0)
    n = np.linspace(0, 1500, 301)
    slope_change = 7000 / 500 + 4000 / 500
    assert (
        np.max(np.abs(smooth.trip_completion_veh_h(n) - exact.trip_completion_veh_h(n))) <= slope_change * 10 / 2 + 1e-9
    )


def test_offset_free_prediction_estimates_the_model_error_and_recovers_tts() -> None:
    """A model whose MFD completes 25 % more trips than the plant's: the disturbance estimate of the
    offset-free MPC turns positive (the region fills faster than predicted) and the corrected MPC
    loses less against the MPC with the right model than the uncorrected one."""
    s = SHORT.replace(demand_scale=0.35)
    wrong = MODEL.with_mfd(MODEL.mfd.scaled(1.0, 1.25))

    def episode(model: object, alpha: float) -> tuple[float, dict[str, object]]:
        options = MPCOptions(horizon_cycles=10, accumulation_correction=alpha)
        result = run_episode(MacroPlant(s, MODEL), MPCController(model=model, options=options), 1)
        assert result.controller_info["solver_failures"] == 0
        return result.tts_h, result.controller_info

    right_h, _ = episode(MODEL, 0.0)
    uncorrected_h, uncorrected = episode(wrong, 0.0)
    corrected_h, corrected = episode(wrong, 0.5)
    _, right_corrected = episode(MODEL, 0.5)
    assert "accumulation_error_veh_mean" not in uncorrected  # alpha = 0: no estimate, the old problem
    assert corrected["accumulation_error_veh_mean"] > 10.0
    assert abs(right_corrected["accumulation_error_veh_mean"]) < corrected["accumulation_error_veh_mean"] / 3
    assert right_h < uncorrected_h
    assert corrected_h - right_h < 0.5 * (uncorrected_h - right_h)
