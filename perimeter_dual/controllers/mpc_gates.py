"""Per-gate MPC ("mpc-gates"): one rate per class of gates over the NTM, the feeders' storage as a
soft constraint, and each class's inflow split over its gates by queue balancing.

Why classes and not one rate per gate. The NTM with one queue per meter and one rate per gate per
cycle (24 x 20 rates at horizon 20) takes IPOPT 10-35 s per solve on this machine, and does not
converge in 100 iterations; the issue's bound is 100 ms. What the controller can know about the
gates ahead of time is the demand definition: gates with the same share of the exogenous demand
(:meth:`~perimeter_dual.core.scenario.Scenario.feeder_demand_shares`) expect the same arrivals,
so the prediction lumps each such class of gates into one queue, exactly as the homogeneous MPC
lumps all of them (:mod:`perimeter_dual.controllers.mpc`): a class of n gates is a meter with n times one gate's
entry capacity and rate. On the uniform scenario that is one class (the homogeneous MPC with its
storage penalty); on a skewed one, two (the skewed side and the rest).

Prediction state: N, the inner backlog B and one queue per class Q_c [veh]; one rate per gate of
each class per cycle. The NTM is :func:`macro.ntm.ntm_substep` itself, with ``per_meter`` lifting
a gate's entry capacity to its class's. Objective: the homogeneous MPC's (vehicle-hours and rate
changes) plus ``spillback_weight`` times the vehicle-hours each class's queue holds beyond its
gates' storage (n x :attr:`~perimeter_dual.core.scenario.Scenario.site.feeder_storage_veh`), its
corner smoothed over a tenth of the storage.

Action: the first cycle's class rate times the class's gates is that class's inflow, split over
its gates by :func:`perimeter_dual.controllers.per_gate.balanced_split` on the measured queues
(the same split ``pi-balanced`` uses), so the gates of a class level their queues. When no plan
is left, the shadow PI's rate holds for every class (split the same way).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from macro.ntm import RegionModel, ntm_substep
from macro.ops import ArrayOps
from perimeter_dual.controllers.mpc import MPCController
from perimeter_dual.controllers.mpc_model import MPCOptions, estimate_state
from perimeter_dual.controllers.per_gate import gate_classes, split_class_rates
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation

__all__ = ["GateClassMPC"]

#: Width of the smoothed corner of the spillback penalty, as a share of the storage: a corner as
#: sharp as the NTM's (relative) smoothing makes IPOPT hit its iteration limit in 1 solve of 5.
_CORNER = 0.1


class GateClassMPC(MPCController):
    """The MPC with one rate per class of gates (see the module docstring); name "mpc-gates".

    ``spillback_weight``: vehicle-hours charged per vehicle-hour of queue beyond the gates'
    storage (0: TTS alone; the default 1 makes a spilled vehicle's wait count twice).
    """

    name = "mpc-gates"

    def __init__(
        self, *, model: RegionModel | None = None, options: MPCOptions | None = None, spillback_weight: float = 1.0
    ):
        if not (isinstance(spillback_weight, (int, float)) and np.isfinite(spillback_weight) and spillback_weight >= 0):
            raise ValueError(f"GateClassMPC.spillback_weight must be a finite number >= 0; got {spillback_weight!r}")
        self.spillback_weight = float(spillback_weight)
        super().__init__(model=model, options=options)

    def reset(self, scenario: Scenario) -> None:
        if self._built_for != scenario:
            self.classes = gate_classes(scenario)
        super().reset(scenario)
        self._previous_rate_veh_h = np.full(len(self.classes), scenario.max_rate_veh_h)

    def _prediction(self, scenario: Scenario, ops: ArrayOps, per_node: int) -> tuple[Any, int, int]:
        import casadi as ca

        sizes = ca.DM([len(c) for c in self.classes])
        class_shares = ca.DM([float(np.sum(np.asarray(scenario.feeder_demand_shares())[c])) for c in self.classes])
        lumped = replace(ops, per_meter=lambda value: value * sizes)  # a class's entry: n gates' capacity
        n_classes = len(self.classes)
        x_sym = ca.SX.sym("x", 2 + n_classes)  # N, B, Q_1 .. Q_C [veh]
        rate_sym = ca.SX.sym("rate_veh_h", n_classes)  # per gate of each class
        endo_sym = ca.SX.sym("endo_veh", per_node)
        exo_sym = ca.SX.sym("exo_veh", per_node)  # all feeders together
        peak_sym = ca.SX.sym("peak_veh")  # read only by a model with a hysteresis
        peak = peak_sym if self.model.hysteresis is not None else None
        dt_s = self.options.substep_s
        storage = sizes * scenario.site.feeder_storage_veh
        n, b, q = x_sym[0], x_sym[1], x_sym[2:]
        vehicle_hours: Any = 0.0
        for k in range(per_node):
            out = ntm_substep(
                n,
                q,
                b,
                endo_sym[k],
                exo_sym[k] * class_shares,
                sizes * rate_sym,
                dt_s,
                self.model,
                lumped,
                peak_accumulation_veh=peak,
            )
            n, q, b = out.accumulation_veh, out.feeder_queue_veh, out.inner_backlog_veh
            excess = q - storage  # smoothed max(excess, 0), its corner a tenth of the storage wide
            spilled = ca.sum1(0.5 * (excess + ca.sqrt(excess * excess + (_CORNER * storage) ** 2))) * (dt_s / 3600.0)
            vehicle_hours = vehicle_hours + out.vehicle_hours_inside + out.vehicle_hours_outside
            vehicle_hours = vehicle_hours + self.spillback_weight * spilled
        cycle = ca.Function(
            "ntm_gate_classes",
            [x_sym, rate_sym, endo_sym, exo_sym, peak_sym],
            [ca.vertcat(n, b, q), vehicle_hours],
            ["x", "rate_veh_h", "endo_veh", "exo_veh", "peak_veh"],
            ["x_next", "vehicle_hours"],
        )
        return cycle, 2 + n_classes, n_classes

    def _initial_state(self, observation: Observation) -> np.ndarray:
        aggregate = estimate_state(observation)  # N and B as the homogeneous MPC sees them
        queue = np.maximum(np.asarray(observation.feeder_queue_veh, dtype=float), 0.0)
        classes = [queue[c].sum() for c in self.classes]
        return np.array([aggregate.accumulation_veh, aggregate.inner_backlog_veh, *classes])

    def _fallback_rate(self, pi_rates: np.ndarray) -> Any:
        return np.full(len(self.classes), float(np.mean(pi_rates)))

    def _gate_rates(self, rate: Any, observation: Observation) -> np.ndarray:
        return split_class_rates(np.atleast_1d(rate), self.classes, observation, self.scenario)

    def info(self) -> dict[str, Any]:
        return {
            **super().info(),
            "gate_classes": [len(c) for c in self.classes],
            "spillback_weight": self.spillback_weight,
        }
