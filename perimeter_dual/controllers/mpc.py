"""A CasADi MPC reference controller on the NTM, and a bang-bang baseline.

The prediction model is the macro plant's own transition, :func:`macro.ntm.ntm_substep`,
evaluated with CasADi symbols through an :class:`~macro.ops.ArrayOps` backend whose min/max
are smoothed so IPOPT sees a differentiable problem: one source of truth for the simulator and
the controller.

Smoothing. The NTM's min/max compare quantities of very different scales: vehicles per
sub-step (a queue against what a meter may release, about 0 to 100), the receiving fraction
(0 to 1) and trip completion in veh/h (about 10^4). One absolute width, as in
:func:`macro.ops.casadi_ops`, is either too sharp for the flows (IPOPT then needs 100+
iterations, or fails, when a queue is about to empty) or far too wide for the fraction (a width
of 1 halves the receiving capacity at the onset). :func:`scaled_casadi_ops` therefore widens
the corner with the size of the compared values: min(a, b) ~ (a + b - sqrt((a - b)^2 + w^2)) / 2
with w^2 = r^2 (a^2 + b^2) + s^2 (``smoothing_relative`` r, ``smoothing_absolute`` s). The
smoothed min never exceeds either argument, so predicted queues, backlog and accumulation
never go negative; its error is at most w / 2.

Aggregation. The action is homogeneous (one rate for every meter per cycle), so the
prediction lumps the meters into one: one feeder queue Q = sum of the meter queues, a total
metering rate M r (M meters at r veh/h each) and a total entry capacity M E
(:func:`aggregate_region_model`). This is exact as long as every meter has a queue at least
as long as what it may release in a sub-step (then sum_m min(Q_m, r dt) = min(sum Q_m, M r dt));
it over-predicts the inflow when some queues are empty and others are not (the plant's trip
draws put slightly different arrivals on each feeder). The prediction state is three numbers:
accumulation N, total feeder queue Q and inner backlog B [veh].

State estimation (:func:`estimate_state`) uses only the shared :class:`Observation`, so the
same controller runs on the micro plant: N = ``accumulation_veh``, Q = the sum of
``feeder_queue_veh`` (incl. the virtual queue), and the inner backlog, which no plant
observes, from conservation of vehicles, B = max(0, generated - finished - N - Q). On the
macro plant that is exact; on the micro plant it holds the endogenous trips that wait to be
inserted (and any counting mismatch of the plant, clipped at zero).

Forecast. The controller knows the scenario's demand *definition* (:class:`DemandProfile`):
the expected endogenous (q22) and exogenous (q12) arrivals in every prediction sub-step. It
does not know the replication's sampled trips. ``forecast="noisy"`` multiplies the expected
arrivals of each future control cycle and OD class by a lognormal factor with mean 1, drawn
once per episode from ``replication_rng(scenario, forecast_seed, "mpc-forecast")``: the
forecaster's error about a given cycle stays the same from one solve to the next.

Optimal control problem, built once per scenario as one :class:`casadi.Opti` (multiple
shooting over control cycles, each shooting interval integrating the cycle's sub-steps of the
NTM, or every ``shooting_substeps`` sub-steps; the NLP is expanded to one SX graph): minimise
the vehicle-hours (inside plus outside, the inner backlog included) over the horizon plus
``rate_change_penalty_veh_h`` times the sum of squared rate changes, each as a fraction of the
range [min, max]; subject to the NTM and min <= r <= max. Solved each cycle
with a warm start from the previous plan shifted by one cycle. A failed or timed-out solve
never stops an episode: the controller applies the previous plan's next move, and once no
plan is left a PI law that runs in the shadow from the start of the episode; both fallbacks
are counted in :meth:`MPCController.info`.

Offset-free prediction (``accumulation_correction`` alpha > 0). A calibrated model is wrong in
ways its parameters cannot fix (on SUMO the region keeps filling after the meters cut, issue
15). As in offset-free MPC (Muske and Badgwell 2002; Pannocchia and Rawlings 2003), the
controller then estimates a disturbance: each cycle it predicts, with the model, the accumulation
that the last cycle's applied rate should have given, and keeps a running estimate d of the
error, d <- (1 - alpha) d + alpha (N measured - N predicted) [veh per cycle]. The prediction adds
d to N at the end of every cycle of the horizon (kept >= 0). alpha = 0 (the default) builds the
problem without the term, exactly as before.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np

from macro.mfd import PiecewiseLinearMFD
from macro.ntm import RegionModel, default_region_model
from macro.ops import ArrayOps
from perimeter_dual.controllers.basic import PIController, pi_gains_from_mfd
from perimeter_dual.controllers.mpc_model import (
    MPCOptions,
    MPCPlan,
    aggregate_region_model,
    cycle_transition,
    estimate_state,
    forecast_arrivals,
    scaled_casadi_ops,
)
from perimeter_dual.core.demand import DemandProfile, replication_rng
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation

__all__ = ["MPCController"]

#: IPOPT return statuses that count as a usable solution.
_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: IPOPT's status when CasADi's own Ctrl-C handler, active inside the solve, stopped it (the
#: signal then never reaches Python's handler: it is raised here instead).
_INTERRUPTED = "User_Requested_Stop"


@contextlib.contextmanager
def _ctrl_c_after_solve() -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) that arrives during a solve, and deliver it when the solve returns.

    CasADi/IPOPT catch Ctrl-C themselves: the solve ends as a failure (``WARNING("Keyboard
    InterruptException")``) and the episode would go on, to be stored as if nothing happened.
    Here the solve runs to its end and the interrupt is then raised as Python's own. Only the
    main thread can take signals; elsewhere nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if held:  # wins over a solver error raised meanwhile
            if callable(previous):
                previous(signal.SIGINT, None)  # Python's default handler raises KeyboardInterrupt
            raise KeyboardInterrupt


#: Vehicles per unit of the scaled state variables (IPOPT converges better on O(1) numbers).
_STATE_SCALE_VEH = 1000.0


def _smooth_for_ipopt(model: RegionModel) -> RegionModel:
    """The prediction model with a piecewise-linear MFD's corners rounded (2 % of the knot spacing).

    IPOPT fails on the unsmoothed corners (about a third of the solves hit max_iter); the
    rounding changes G by at most slope change x width / 4, a small, deliberate mismatch.
    """
    mfd = model.mfd
    if isinstance(mfd, PiecewiseLinearMFD) and mfd.smoothing_veh == 0:
        spacing = float(np.min(np.diff(mfd.accumulation_knots_veh)))
        return model.with_mfd(replace(mfd, smoothing_veh=0.02 * spacing))
    return model


class MPCController:
    """Receding-horizon MPC on the aggregate NTM (Controller protocol; name "mpc").

    ``model``: the region model the prediction uses (the uncalibrated placeholder when None;
    pass the calibrated one, e.g. ``macro.calibration_file.resolve(None, scenario).model``, or
    a mismatched one on purpose; ``build_controller("mpc", ...)`` takes the default calibration). ``options``: see
    :class:`MPCOptions`. The optimisation problem is built in :meth:`reset` (once per
    scenario; a later reset with the same scenario reuses it).
    """

    name = "mpc"

    def __init__(self, *, model: RegionModel | None = None, options: MPCOptions | None = None):
        self.model = _smooth_for_ipopt(model if model is not None else default_region_model())
        self.options = options if options is not None else MPCOptions()
        self._built_for: Scenario | None = None
        self.scenario: Scenario | None = None

    # -- episode ----------------------------------------------------------------------------
    def reset(self, scenario: Scenario) -> None:
        o = self.options
        ratio = scenario.control_cycle_s / o.substep_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"MPCOptions.substep_s ({o.substep_s} s) must divide the control cycle ({scenario.control_cycle_s} s)"
            )
        self.scenario = scenario
        self.substeps_per_cycle = round(ratio)
        per_node = o.shooting_substeps if o.shooting_substeps is not None else self.substeps_per_cycle
        if self.substeps_per_cycle % per_node:
            raise ValueError(
                f"MPCOptions.shooting_substeps ({per_node}) must divide the {self.substeps_per_cycle} sub-steps "
                "of a control cycle"
            )
        self.substeps_per_node = per_node
        self.profile = DemandProfile(scenario)
        if self._built_for != scenario:
            self._build(scenario)
            self._built_for = scenario
        if o.forecast == "noisy" and o.forecast_noise_sigma > 0:
            rng = replication_rng(scenario, o.forecast_seed, "mpc-forecast")
            sigma = o.forecast_noise_sigma
            self._forecast_factor = rng.lognormal(
                -0.5 * sigma**2, sigma, (scenario.n_control_cycles + o.horizon_cycles, 2)
            )
        else:
            self._forecast_factor = None
        self._pi = PIController(pi_gains_from_mfd(self.model.critical_accumulation_veh, scenario.control_cycle_s))
        self._pi.reset(scenario)
        self._previous_rate_veh_h = scenario.max_rate_veh_h
        self.peak_veh = 0.0  # the peak of the observed accumulation (a hysteresis' memory)
        self._plan: np.ndarray | None = None  # the last successful plan [veh/h per meter]
        self._plan_age = 0  # cycles since that plan was computed
        self._warm_x: np.ndarray | None = None
        self._warm_u: np.ndarray | None = None
        self.solve_times_s: list[float] = []
        self.solve_cpu_times_s: list[float] = []
        self.iterations: list[int] = []
        self.statuses: dict[str, int] = {}
        self.fallback_previous_plan = 0
        self.fallback_pi = 0
        self.last_plan: MPCPlan | None = None
        self.accumulation_error_veh = 0.0  # the disturbance estimate d [veh per cycle]
        # the last cycle's start: the state and the expected arrivals (its rate: _previous_rate_veh_h)
        self._last_cycle: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.accumulation_errors_veh: list[float] = []

    # -- the optimal control problem, built once ----------------------------------------
    def _build(self, scenario: Scenario) -> None:
        import casadi as ca

        o = self.options
        h, s_per = o.horizon_cycles, self.substeps_per_cycle
        low, high = scenario.min_rate_veh_h, scenario.max_rate_veh_h
        ops = scaled_casadi_ops(o.smoothing_relative, o.smoothing_absolute)
        per_node = self.substeps_per_node
        nodes_per_cycle = s_per // per_node
        cycle, n_states, n_rates = self._prediction(scenario, ops, per_node)

        opti = ca.Opti()
        # ---- decision variables (scaled: state in kveh, rate as a fraction of [min, max]) ----
        x_scaled = opti.variable(n_states, h * nodes_per_cycle + 1)
        u = opti.variable(n_rates, h)
        rate = low + (high - low) * u

        # ---- parameters: current state, demand forecast, last applied rate ----
        p_x0 = opti.parameter(n_states)
        p_endo = opti.parameter(s_per, h)
        p_exo = opti.parameter(s_per, h)
        p_u_prev = opti.parameter(n_rates)
        # offset-free: the estimated model error on N per cycle (only when the option is on)
        p_dn = opti.parameter() if o.accumulation_correction > 0 else None
        # a model with a hysteresis: the peak of N observed so far (held over the horizon)
        p_peak = opti.parameter() if self.model.hysteresis is not None else None

        # ---- dynamics (multiple shooting, nodes every `per_node` sub-steps) and objective ----
        tts: Any = 0
        for k in range(h):
            for j in range(nodes_per_cycle):
                node = k * nodes_per_cycle + j
                rows = slice(j * per_node, (j + 1) * per_node)
                step = cycle(
                    x=_STATE_SCALE_VEH * x_scaled[:, node],
                    rate_veh_h=rate[:, k],
                    endo_veh=p_endo[rows, k],
                    exo_veh=p_exo[rows, k],
                    peak_veh=0.0 if p_peak is None else p_peak,
                )
                x_next = step["x_next"]
                if p_dn is not None and j == nodes_per_cycle - 1:  # the cycle's end: add d to N
                    x_next = ca.vertcat(ops.maximum(x_next[0] + p_dn, 0.0), x_next[1:])
                opti.subject_to(x_scaled[:, node + 1] == x_next / _STATE_SCALE_VEH)
                tts = tts + step["vehicle_hours"]
        rate_changes = ca.diff(ca.horzcat(p_u_prev, u), 1, 1)
        objective = tts + o.rate_change_penalty_veh_h * ca.sumsqr(rate_changes)
        opti.minimize(objective / _STATE_SCALE_VEH)

        # ---- constraints: initial state, rate bounds ----
        opti.subject_to(x_scaled[:, 0] == p_x0 / _STATE_SCALE_VEH)
        opti.subject_to(opti.bounded(0.0, u, 1.0))

        # ---- solver ----
        opti.solver(
            "ipopt",
            # expand: inline the cycle function into one SX graph (about 2x faster derivatives)
            {"print_time": False, "error_on_fail": False, "expand": True},
            {
                "print_level": 0,
                "sb": "yes",
                "max_iter": o.max_iter,
                "tol": o.tolerance,
                "max_wall_time": o.max_wall_time_s,
            },
        )
        self._opti = opti
        self._x_scaled, self._u = x_scaled, u
        self._p_x0, self._p_endo, self._p_exo, self._p_u_prev = p_x0, p_endo, p_exo, p_u_prev
        self._p_dn, self._p_peak = p_dn, p_peak
        self._objective = objective
        self._cycle = cycle

    def _prediction(self, scenario: Scenario, ops: ArrayOps, per_node: int) -> tuple[Any, int, int]:
        """One shooting interval of ``per_node`` sub-steps as a CasADi function (x, rate_veh_h,
        endo_veh, exo_veh) -> (x_next, vehicle_hours), and the sizes of the state and the rate:
        here the aggregate NTM (N, Q, B) and one rate for every meter."""
        import casadi as ca

        m = scenario.site.n_feeders
        agg = aggregate_region_model(self.model, m)
        x_sym = ca.SX.sym("x", 3)  # N, Q, B [veh]
        rate_sym = ca.SX.sym("rate_veh_h")  # per meter
        endo_sym = ca.SX.sym("endo_veh", per_node)
        exo_sym = ca.SX.sym("exo_veh", per_node)
        peak_sym = ca.SX.sym("peak_veh")  # read only by a model with a hysteresis
        peak = peak_sym if agg.hysteresis is not None else None
        x_next, vehicle_hours = cycle_transition(
            (x_sym[0], x_sym[1], x_sym[2]), m * rate_sym, endo_sym, exo_sym, self.options.substep_s, agg, ops, peak
        )
        cycle = ca.Function(
            "ntm_cycle",
            [x_sym, rate_sym, endo_sym, exo_sym, peak_sym],
            [ca.vertcat(*x_next), vehicle_hours],
            ["x", "rate_veh_h", "endo_veh", "exo_veh", "peak_veh"],
            ["x_next", "vehicle_hours"],
        )
        return cycle, 3, 1

    def _initial_state(self, observation: Observation) -> np.ndarray:
        """The prediction's initial state from an observation (here N, Q, B: :func:`estimate_state`)."""
        return estimate_state(observation).as_array()

    def _fallback_rate(self, pi_rates: np.ndarray) -> Any:
        """The rate(s) to apply when no plan is left: the shadow PI's (one rate for every meter)."""
        return float(np.mean(pi_rates))

    def _gate_rates(self, rate: Any, observation: Observation) -> np.ndarray:
        """The action of a planned rate: here the same rate at every meter."""
        return np.full(self.scenario.site.n_feeders, float(rate))

    # -- control ----------------------------------------------------------------------------
    def _forecast(self, time_s: float, cycles: int) -> tuple[np.ndarray, np.ndarray]:
        """The arrivals the controller expects per sub-step of the next ``cycles`` cycles from
        ``time_s`` (endogenous, exogenous; shapes (cycles, S)), with the noisy forecast's factors."""
        endo, exo = forecast_arrivals(self.profile, time_s, cycles, self.options.substep_s)
        if self._forecast_factor is not None:
            cycle0 = round(time_s / self.scenario.control_cycle_s)
            factor = self._forecast_factor[cycle0 : cycle0 + cycles]
            endo, exo = endo * factor[:, :1], exo * factor[:, 1:]
        return endo, exo

    def _predict_cycle(self, state: np.ndarray, rate: Any, endo: np.ndarray, exo: np.ndarray) -> np.ndarray:
        """The model's state one cycle after ``state`` under ``rate`` and the arrivals (S,) (the
        prediction's own transition, evaluated with numbers, without the disturbance)."""
        x, per_node = np.asarray(state, dtype=float), self.substeps_per_node
        for j in range(self.substeps_per_cycle // per_node):
            rows = slice(j * per_node, (j + 1) * per_node)
            out = self._cycle(
                x=x, rate_veh_h=np.atleast_1d(rate), endo_veh=endo[rows], exo_veh=exo[rows], peak_veh=self.peak_veh
            )
            x = np.asarray(out["x_next"], dtype=float).ravel()
        return x

    def _update_accumulation_error(self, observation: Observation) -> None:
        """Offset-free MPC: fold the last cycle's prediction error of N into the estimate d."""
        alpha = self.options.accumulation_correction
        if alpha <= 0:
            return
        state = self._initial_state(observation)
        if self._last_cycle is not None and np.all(np.isfinite(state)):
            last_state, endo, exo = self._last_cycle
            predicted = self._predict_cycle(last_state, self._previous_rate_veh_h, endo, exo)
            error = float(state[0] - predicted[0])
            self.accumulation_error_veh = (1.0 - alpha) * self.accumulation_error_veh + alpha * error
        self.accumulation_errors_veh.append(self.accumulation_error_veh)
        endo, exo = self._forecast(float(observation.time_s), 1)
        self._last_cycle = (state, endo[0], exo[0])

    def plan(self, observation: Observation) -> MPCPlan:
        """Solve the optimal control problem from this observation (does not advance the episode)."""
        if self.scenario is None:
            raise RuntimeError("reset() the controller before use")
        s, o = self.scenario, self.options
        low, high = s.min_rate_veh_h, s.max_rate_veh_h
        start, start_cpu = time.perf_counter(), time.process_time()
        state = self._initial_state(observation)
        endo, exo = self._forecast(float(observation.time_s), o.horizon_cycles)
        n_rates = int(self._u.shape[0])
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(endo)) and np.all(np.isfinite(exo))):
            elapsed = time.perf_counter() - start
            return MPCPlan(
                rates_veh_h=np.full(o.horizon_cycles if n_rates == 1 else (o.horizon_cycles, n_rates), np.nan),
                predicted_cost_veh_h=math.nan,
                status="non-finite observation",
                success=False,
                iterations=-1,
                solve_s=elapsed,
                solve_cpu_s=time.process_time() - start_cpu,
            )
        opti = self._opti
        opti.set_value(self._p_x0, state)
        opti.set_value(self._p_endo, endo.T)
        opti.set_value(self._p_exo, exo.T)
        opti.set_value(self._p_u_prev, (self._previous_rate_veh_h - low) / (high - low))
        if self._p_dn is not None:
            opti.set_value(self._p_dn, self.accumulation_error_veh)
        if self._p_peak is not None:
            opti.set_value(self._p_peak, self.peak_veh)
        x0 = state[:, None] / _STATE_SCALE_VEH
        shift = self.substeps_per_cycle // self.substeps_per_node  # shooting nodes per cycle
        n_nodes = o.horizon_cycles * shift + 1
        if o.warm_start and self._warm_x is not None and self._warm_u is not None:
            # the previous plan one cycle on: drop its first cycle, hold its last state
            x_init = np.hstack([x0, self._warm_x[:, shift + 1 :], np.repeat(self._warm_x[:, -1:], shift, axis=1)])
            u_init = np.hstack([self._warm_u[:, 1:], self._warm_u[:, -1:]])
        else:
            x_init = np.repeat(x0, n_nodes, axis=1)
            u_init = np.full((n_rates, o.horizon_cycles), 0.5)
        opti.set_initial(self._x_scaled, x_init)
        opti.set_initial(self._u, u_init)
        try:
            with _ctrl_c_after_solve():
                sol = opti.solve_limited()
            stats = opti.stats()
            status = str(stats.get("return_status", "unknown"))
            if status == _INTERRUPTED:
                raise KeyboardInterrupt
            iterations = int(stats.get("iter_count", -1))
            u_opt = np.asarray(sol.value(self._u), dtype=float).reshape(n_rates, o.horizon_cycles)
            x_opt = np.asarray(sol.value(self._x_scaled), dtype=float).reshape(len(state), n_nodes)
            cost = float(sol.value(self._objective))
            success = status in _SUCCESS and bool(np.all(np.isfinite(u_opt)))
        except RuntimeError as exc:  # CasADi raises on evaluation errors (NaN, ...)
            status, iterations, success = f"error: {exc}".splitlines()[0][:200], -1, False
            u_opt = np.full((n_rates, o.horizon_cycles), np.nan)
            x_opt, cost = None, math.nan
        elapsed, elapsed_cpu = time.perf_counter() - start, time.process_time() - start_cpu
        if success:
            self._warm_x, self._warm_u = x_opt, u_opt
        rates = low + (high - low) * np.clip(u_opt, 0.0, 1.0)
        return MPCPlan(
            rates_veh_h=rates[0] if n_rates == 1 else rates.T,
            predicted_cost_veh_h=cost,
            status=status,
            success=success,
            iterations=iterations,
            solve_s=elapsed,
            solve_cpu_s=elapsed_cpu,
        )

    def act(self, observation: Observation) -> np.ndarray:
        if self.scenario is None:
            raise RuntimeError("reset() the controller before act()")
        s = self.scenario
        pi_rates = self._pi.act(observation)  # the shadow PI keeps its state current every cycle
        n = float(estimate_state(observation).accumulation_veh)
        if math.isfinite(n):
            self.peak_veh = max(self.peak_veh, n)
        self._update_accumulation_error(observation)
        result = self.plan(observation)
        self.last_plan = result
        self.solve_times_s.append(result.solve_s)
        self.solve_cpu_times_s.append(result.solve_cpu_s)
        self.iterations.append(result.iterations)
        self.statuses[result.status] = self.statuses.get(result.status, 0) + 1
        if result.success:
            self._plan, self._plan_age = result.rates_veh_h, 0
            rate = result.rates_veh_h[0]
        elif self._plan is not None and self._plan_age + 1 < len(self._plan):
            self._plan_age += 1
            self.fallback_previous_plan += 1
            rate = self._plan[self._plan_age]
        else:
            self._plan = None
            self.fallback_pi += 1
            rate = self._fallback_rate(pi_rates)
            if not np.all(np.isfinite(rate)):  # a non-finite observation: hold the last rate
                rate = self._previous_rate_veh_h
        rate = np.clip(rate, s.min_rate_veh_h, s.max_rate_veh_h)
        self._previous_rate_veh_h = float(rate) if np.ndim(rate) == 0 else rate
        return self._gate_rates(self._previous_rate_veh_h, observation)

    def info(self) -> dict[str, Any]:
        """Solve statistics and fallback counts of the episode (collected by the runner)."""
        times_ms = np.asarray(self.solve_times_s) * 1000.0 if self.solve_times_s else np.zeros(0)
        cpu_ms = np.asarray(self.solve_cpu_times_s) * 1000.0 if self.solve_cpu_times_s else np.zeros(0)
        iters = [i for i in self.iterations if i >= 0]
        return {
            "horizon_cycles": self.options.horizon_cycles,
            "forecast": self.options.forecast,
            "solves": len(self.solve_times_s),
            "solver_failures": self.fallback_previous_plan + self.fallback_pi,
            "fallback_previous_plan": self.fallback_previous_plan,
            "fallback_pi": self.fallback_pi,
            "solve_ms_median": float(np.median(times_ms)) if times_ms.size else math.nan,
            "solve_ms_p95": float(np.percentile(times_ms, 95)) if times_ms.size else math.nan,
            "solve_ms_max": float(np.max(times_ms)) if times_ms.size else math.nan,
            "solve_cpu_ms_median": float(np.median(cpu_ms)) if cpu_ms.size else math.nan,
            "solve_cpu_ms_p95": float(np.percentile(cpu_ms, 95)) if cpu_ms.size else math.nan,
            "iterations_mean": float(np.mean(iters)) if iters else math.nan,
            "statuses": dict(self.statuses),
            **self._correction_info(),
        }

    def _correction_info(self) -> dict[str, Any]:
        if self.options.accumulation_correction <= 0:
            return {}
        d = np.asarray(self.accumulation_errors_veh)
        return {
            "accumulation_correction": self.options.accumulation_correction,
            "accumulation_error_veh_mean": float(d.mean()) if d.size else math.nan,
            "accumulation_error_veh_max": float(d.max()) if d.size else math.nan,
        }
