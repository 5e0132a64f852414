"""The MPC's prediction: its options, the aggregate state it predicts, the demand forecast, one
control cycle of the NTM and the horizon's cost.

Everything here runs on numpy or CasADi alike through an :class:`~macro.ops.ArrayOps` backend;
the prediction is the macro plant's own transition, :func:`macro.ntm.ntm_substep`. The
controller that solves over it is :class:`perimeter_dual.controllers.mpc.MPCController` (whose
module docstring explains the smoothing, the aggregation, the state estimate and the forecast).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from macro.ntm import RegionModel, ntm_substep
from macro.ops import NUMPY_OPS, ArrayOps, casadi_ops
from perimeter_dual.core.demand import OD_CLASSES, DemandProfile
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation

__all__ = [
    "AggregateState",
    "MPCOptions",
    "MPCPlan",
    "aggregate_region_model",
    "cycle_transition",
    "estimate_state",
    "forecast_arrivals",
    "horizon_cost",
    "scaled_casadi_ops",
]

_FORECASTS = ("perfect", "noisy")


@dataclass(frozen=True)
class MPCOptions:
    """Options of :class:`MPCController`.

    ``horizon_cycles``: prediction horizon [control cycles]. ``substep_s``: prediction
    sub-step [s] (must divide the control cycle; the macro plant's default is 12 s).
    ``rate_change_penalty_veh_h``: vehicle-hours charged for a change of the rate across the
    whole range [min, max] (quadratic; the first move is compared with the rate applied in
    the previous cycle). ``forecast``: "perfect" (the demand profile's expected arrivals) or
    "noisy". ``forecast_noise_sigma``: standard deviation of the lognormal forecast factor.
    ``forecast_seed``: seed of the forecast noise. ``smoothing_relative`` (dimensionless) and
    ``smoothing_absolute`` (in the units of the compared quantities): the corner width of the
    smoothed min/max, see :func:`scaled_casadi_ops`.
    ``max_iter``: IPOPT iteration limit. ``tolerance``: IPOPT ``tol``.
    ``max_wall_time_s``: IPOPT wall-clock limit per solve [s]. ``warm_start``: start each
    solve from the previous plan shifted by a cycle (else from a constant mid-range rate).
    ``shooting_substeps``: sub-steps per multiple-shooting interval (None = one interval per
    control cycle); it must divide the sub-steps of a cycle. ``accumulation_correction``: the
    weight alpha in [0, 1] of the latest one-cycle prediction error of N in the disturbance
    estimate (see the module docstring; 0: no correction).
    """

    horizon_cycles: int = 20
    substep_s: float = 12.0
    rate_change_penalty_veh_h: float = 5.0
    forecast: str = "perfect"
    forecast_noise_sigma: float = 0.2
    forecast_seed: int = 0
    smoothing_relative: float = 0.03
    smoothing_absolute: float = 0.01
    max_iter: int = 100
    tolerance: float = 1e-6
    max_wall_time_s: float = 1.0
    warm_start: bool = True
    shooting_substeps: int | None = None
    accumulation_correction: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.horizon_cycles, bool) or not isinstance(self.horizon_cycles, int) or self.horizon_cycles < 1:
            raise ValueError(f"MPCOptions.horizon_cycles must be an integer >= 1; got {self.horizon_cycles!r}")
        for name in ("substep_s", "smoothing_relative", "smoothing_absolute", "tolerance", "max_wall_time_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MPCOptions.{name} must be a finite number > 0; got {value!r}")
        for name in ("rate_change_penalty_veh_h", "forecast_noise_sigma"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"MPCOptions.{name} must be a finite number >= 0; got {value!r}")
        if self.forecast not in _FORECASTS:
            raise ValueError(f"MPCOptions.forecast must be one of {_FORECASTS}; got {self.forecast!r}")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"MPCOptions.max_iter must be an integer >= 1; got {self.max_iter!r}")
        if isinstance(self.forecast_seed, bool) or not isinstance(self.forecast_seed, int) or self.forecast_seed < 0:
            raise ValueError(f"MPCOptions.forecast_seed must be an integer >= 0; got {self.forecast_seed!r}")
        if self.shooting_substeps is not None and (
            isinstance(self.shooting_substeps, bool)
            or not isinstance(self.shooting_substeps, int)
            or self.shooting_substeps < 1
        ):
            raise ValueError(
                f"MPCOptions.shooting_substeps must be None or an integer >= 1; got {self.shooting_substeps!r}"
            )
        if not isinstance(self.warm_start, bool):
            raise ValueError(f"MPCOptions.warm_start must be a bool; got {self.warm_start!r}")
        alpha = self.accumulation_correction
        if isinstance(alpha, bool) or not (isinstance(alpha, (int, float)) and 0.0 <= alpha <= 1.0):
            raise ValueError(f"MPCOptions.accumulation_correction must be a number in [0, 1]; got {alpha!r}")


@dataclass(frozen=True)
class AggregateState:
    """The prediction state [veh]: accumulation N, total feeder queue Q, inner backlog B."""

    accumulation_veh: float
    feeder_queue_veh: float
    inner_backlog_veh: float

    def as_array(self) -> np.ndarray:
        return np.array([self.accumulation_veh, self.feeder_queue_veh, self.inner_backlog_veh])


@dataclass(frozen=True)
class MPCPlan:
    """One solve: the planned rate per meter for each cycle of the horizon [veh/h].

    ``predicted_cost_veh_h``: the optimiser's objective (vehicle-hours + rate-change penalty)
    under the smoothed model. ``status``: IPOPT's return status (or the exception text).
    ``solve_s``: wall time of the solve incl. setting parameters [s]; ``solve_cpu_s``: the CPU
    time of this process over the same span [s] (what the solve costs on an idle machine).
    """

    rates_veh_h: np.ndarray
    predicted_cost_veh_h: float
    status: str
    success: bool
    iterations: int
    solve_s: float
    solve_cpu_s: float = math.nan


def scaled_casadi_ops(relative: float, absolute: float) -> ArrayOps:
    """CasADi operations whose smoothed min/max widen with the size of the compared values.

    w^2 = relative^2 (a^2 + b^2) + absolute^2 (see :func:`macro.ops.casadi_ops`); one absolute
    width cannot suit both flows (thousands of veh/h) and fractions near 1.
    """
    for name, value in (("relative", relative), ("absolute", absolute)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"smoothing {name} width must be a finite number > 0; got {value!r}")
    return casadi_ops(absolute, relative=relative)


def aggregate_region_model(model: RegionModel, n_feeders: int) -> RegionModel:
    """The region with its ``n_feeders`` meters lumped into one (total entry capacity M E)."""
    if n_feeders < 1:
        raise ValueError(f"n_feeders must be >= 1; got {n_feeders}")
    return replace(model, entry_capacity_veh_h=model.entry_capacity_veh_h * n_feeders)


def estimate_state(observation: Observation) -> AggregateState:
    """Map an observation of one episode to the aggregate NTM state (see the module docstring).

    Raises ValueError for a batched observation (the MPC plans one episode at a time).
    """
    if np.ndim(observation.accumulation_veh) != 0:
        raise ValueError(
            "the MPC plans one episode at a time; got a batched observation with accumulation of shape "
            f"{np.shape(observation.accumulation_veh)}"
        )
    n = max(float(np.sum(observation.accumulation_veh)), 0.0)
    q = max(float(np.sum(observation.feeder_queue_veh)), 0.0)
    b = float(observation.inner_backlog_veh)
    return AggregateState(accumulation_veh=n, feeder_queue_veh=q, inner_backlog_veh=b)


def forecast_arrivals(
    profile: DemandProfile, time_s: float, horizon_cycles: int, substep_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Expected arrivals per prediction sub-step from ``time_s`` on [veh].

    Returns (endogenous (H, S), exogenous summed over the feeders (H, S)) with H cycles of S
    sub-steps each.
    """
    s = profile.scenario
    per_cycle = round(s.control_cycle_s / substep_s)
    edges = time_s + np.arange(horizon_cycles * per_cycle + 1) * substep_s
    cumulative = profile.cumulative(edges)
    arrivals = np.diff(cumulative, axis=0)
    endo = arrivals[:, OD_CLASSES.index("22")].reshape(horizon_cycles, per_cycle)
    exo = arrivals[:, OD_CLASSES.index("12")].reshape(horizon_cycles, per_cycle)
    return endo, exo


def cycle_transition(
    state: tuple[Any, Any, Any],
    total_rate_veh_h: Any,
    endogenous_arrivals_veh: Any,
    exogenous_arrivals_veh: Any,
    substep_s: float,
    aggregate_model: RegionModel,
    ops: ArrayOps = NUMPY_OPS,
    peak_accumulation_veh: Any = None,
) -> tuple[tuple[Any, Any, Any], Any]:
    """One control cycle of the aggregate NTM: ``ntm_substep`` once per sub-step.

    ``state`` = (N, Q, B) [veh]; ``total_rate_veh_h`` = M r [veh/h]; the arrivals are indexable
    by sub-step (length S). Returns the next state and the vehicle-hours of the cycle [veh h].
    Works with numpy (``NUMPY_OPS``; pass Q as an array of one meter, shape (1,)) and CasADi
    symbols (``casadi_ops``). ``peak_accumulation_veh``: the peak of N observed so far, held over
    the prediction (a model with a hysteresis puts N below it on the unloading branch).
    """
    n, q, b = state
    vehicle_hours: Any = 0.0
    for k in range(int(endogenous_arrivals_veh.shape[0])):
        out = ntm_substep(
            n,
            q,
            b,
            endogenous_arrivals_veh[k],
            exogenous_arrivals_veh[k],
            total_rate_veh_h,
            substep_s,
            aggregate_model,
            ops,
            peak_accumulation_veh=peak_accumulation_veh,
        )
        n, q, b = out.accumulation_veh, out.feeder_queue_veh, out.inner_backlog_veh
        vehicle_hours = vehicle_hours + out.vehicle_hours_inside + out.vehicle_hours_outside
    return (n, q, b), vehicle_hours


def horizon_cost(
    state: AggregateState,
    rates_veh_h: np.ndarray,
    endogenous_arrivals_veh: np.ndarray,
    exogenous_arrivals_veh: np.ndarray,
    *,
    scenario: Scenario,
    model: RegionModel,
    options: MPCOptions,
    previous_rate_veh_h: float,
    ops: ArrayOps = NUMPY_OPS,
    peak_accumulation_veh: float | None = None,
) -> float:
    """The MPC objective of a rate sequence (one per-meter rate [veh/h] per cycle), in numpy.

    The same objective the optimiser minimises, evaluated exactly (``NUMPY_OPS``): used to
    check a plan against brute force and to compare plans.
    """
    rates = np.asarray(rates_veh_h, dtype=float)
    agg = aggregate_region_model(model, scenario.site.n_feeders)
    # numpy: the lumped queue keeps a meter axis of length 1, as the NTM's per-meter arrays do
    x: tuple[Any, Any, Any] = (state.accumulation_veh, np.array([state.feeder_queue_veh]), state.inner_backlog_veh)
    total = 0.0
    for k, rate in enumerate(rates):
        x, vh = cycle_transition(
            x,
            scenario.site.n_feeders * float(rate),
            endogenous_arrivals_veh[k],
            exogenous_arrivals_veh[k],
            options.substep_s,
            agg,
            ops,
            peak_accumulation_veh,
        )
        total += float(vh)
    span = scenario.max_rate_veh_h - scenario.min_rate_veh_h
    changes = np.diff(np.concatenate([[previous_rate_veh_h], rates])) / span
    return total + options.rate_change_penalty_veh_h * float(np.sum(changes**2))
