"""The multi-region MPC: over a horizon of control cycles it chooses every boundary's control
u in the plant's bounds (and every outer gate's share of its capacity), predicting with the
plant's own transition, :func:`macro.regions.regions_substep`, on CasADi (min and max smoothed,
:func:`macro.ops.casadi_ops`), from the measured n_ij, gate queues and backlogs and the demand's
expected flows (a perfect forecast of the mean). It applies the first cycle's controls and
solves again next cycle (receding horizon), warm-started from the last plan shifted by a cycle.

The objective is the horizon's total time spent (``objective="tts"``), or, as in Geroliminis,
Haddad and Ramezani (2013), the trips that complete in it (``"completions"``, maximised). The
problem is one IPOPT NLP over the controls alone (single shooting): SX expressions of
``horizon_cycles`` x sub-steps transitions, built once per plant, solved with a limited-memory
(L-BFGS) Hessian: the exact Hessian of the single-shooting problem took 7x as long per solve at
horizon 20 with four regions (337 ms against 46 ms here), for the same plans on the 2013
known answer (``benchmarks/test_regions_speed.py`` times it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from macro.ops import casadi_ops
from macro.regions import regions_substep
from macro.regions_plant import RegionsObservation, RegionsPlant

__all__ = ["RegionsMPC", "RegionsMPCOptions", "build_mpc_regions"]

_OBJECTIVES = ("tts", "completions")


@dataclass(frozen=True)
class RegionsMPCOptions:
    """``horizon_cycles``: prediction horizon [control cycles]. ``objective``: "tts" or
    "completions". ``smoothing_veh``: corner width of the smoothed min/max [veh per sub-step].
    ``max_iter`` / ``tolerance``: IPOPT's. ``change_penalty``: weight of the squared change of
    each control from one cycle to the next, relative to the objective's scale (0: none)."""

    horizon_cycles: int = 20
    objective: str = "tts"
    smoothing_veh: float = 1.0
    max_iter: int = 200
    tolerance: float = 1e-6
    change_penalty: float = 0.0

    def __post_init__(self) -> None:
        h = self.horizon_cycles
        if isinstance(h, bool) or not isinstance(h, int) or h < 1:
            raise ValueError(f"RegionsMPCOptions.horizon_cycles must be an int >= 1; got {h!r}")
        if self.objective not in _OBJECTIVES:
            raise ValueError(f"RegionsMPCOptions.objective must be one of {_OBJECTIVES}; got {self.objective!r}")
        for name in ("smoothing_veh", "tolerance", "change_penalty"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"RegionsMPCOptions.{name} must be a finite number >= 0; got {v!r}")
        if not self.smoothing_veh > 0 or not self.tolerance > 0:
            raise ValueError("RegionsMPCOptions.smoothing_veh and tolerance must be > 0")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"RegionsMPCOptions.max_iter must be an int >= 1; got {self.max_iter!r}")


class RegionsMPC:
    """The multi-region MPC (see the module docstring). ``solve_times_s`` holds the wall time of
    every solve; ``failures`` counts solves IPOPT did not finish (the last plan, shifted, is
    applied then)."""

    name = "mpc-regions"

    def __init__(self, options: RegionsMPCOptions | None = None):
        self.options = options if options is not None else RegionsMPCOptions()
        self.solve_times_s: list[float] = []
        self.failures = 0

    def reset(self, plant: RegionsPlant) -> None:
        self.plant = plant
        net = plant.network
        self.k, self.n_boundaries, self.n_gates = net.k, len(net.boundaries), len(net.gate_regions)
        self.n_controls = self.n_boundaries + self.n_gates
        self._build()
        self._plans: dict[int, np.ndarray] = {}

    # -- the NLP -----------------------------------------------------------------------------
    def _build(self) -> None:
        import casadi as ca

        o, plant, net, k = self.options, self.plant, self.plant.network, self.k
        horizon, substeps = o.horizon_cycles, plant.substeps
        controls = ca.SX.sym("controls", self.n_controls, horizon)
        n0 = ca.SX.sym("n0", k * k)
        backlog0 = ca.SX.sym("backlog0", k * k)
        queue0 = ca.SX.sym("queue0", max(self.n_gates * k, 1))
        endo = ca.SX.sym("endo", k * k, horizon)  # veh per sub-step, per cycle
        exo = ca.SX.sym("exo", max(self.n_gates * k, 1), horizon)
        ops = casadi_ops(o.smoothing_veh)
        state = self._initial_symbols(n0, backlog0, queue0)
        cost = 0.0
        for c in range(horizon):
            u = [controls[b, c] for b in range(self.n_boundaries)]
            rates = self._gate_rates(controls[self.n_boundaries :, c])
            for _ in range(substeps):
                step = regions_substep(
                    state["n"],
                    state["queue"],
                    state["backlog"],
                    self._split(endo[:, c], k),
                    self._gate_split(exo[:, c]),
                    rates,
                    u,
                    plant.substep_s,
                    net,
                    ops=ops,
                )
                state = {"n": step.accumulation_veh, "queue": step.gate_queue_veh, "backlog": step.inner_backlog_veh}
                if o.objective == "tts":
                    cost = cost + step.vehicle_hours_inside + step.vehicle_hours_outside
                else:
                    cost = cost - sum(step.completed_veh) * (plant.substep_s / 3600.0)
        scale = max(1.0, float(np.sum(plant.initial_accumulation_veh)) + plant.demand.total_veh() / 10.0)
        scale *= horizon * plant.cycle_s / 3600.0
        objective = cost / scale
        if o.change_penalty > 0 and horizon > 1:
            objective = objective + o.change_penalty * ca.sumsqr(ca.diff(controls, 1, 1))
        nlp = {"x": ca.vec(controls), "p": ca.vertcat(n0, backlog0, queue0, ca.vec(endo), ca.vec(exo)), "f": objective}
        ipopt = {  # L-BFGS: see the module docstring
            "print_level": 0,
            "sb": "yes",
            "max_iter": o.max_iter,
            "tol": o.tolerance,
            "hessian_approximation": "limited-memory",
        }
        self._solver = ca.nlpsol("regions_mpc", "ipopt", nlp, {"print_time": False, "ipopt": ipopt})
        low = [plant.u_bounds[0]] * self.n_boundaries + [0.0] * self.n_gates
        high = [plant.u_bounds[1]] * self.n_boundaries + [1.0] * self.n_gates
        self._lbx = np.tile(low, horizon)
        self._ubx = np.tile(high, horizon)

    def _initial_symbols(self, n0: Any, backlog0: Any, queue0: Any) -> dict[str, Any]:
        k = self.k
        return {
            "n": self._split(n0, k),
            "backlog": self._split(backlog0, k),
            "queue": self._gate_split(queue0),
        }

    @staticmethod
    def _split(vector: Any, k: int) -> list[list[Any]]:
        """A k*k vector (row-major: region i, destination j) as lists [i][j]."""
        return [[vector[i * k + j] for j in range(k)] for i in range(k)]

    def _gate_split(self, vector: Any) -> list[list[Any]]:
        """A (G*k) vector (gate g, destination j) as per-region lists over j of column vectors."""
        import casadi as ca

        net, k = self.plant.network, self.k
        out = []
        for i in range(k):
            gates = net.gates_of(i)
            out.append([ca.vertcat(*[vector[g * k + j] for g in gates]) for j in range(k)] if gates else [])
        return out

    def _gate_rates(self, shares: Any) -> list[Any]:
        import casadi as ca

        net = self.plant.network
        capacity = self.plant.open_gate_veh_h
        return [
            ca.vertcat(*[shares[g] * capacity[g] for g in net.gates_of(i)]) if net.gates_of(i) else None
            for i in range(self.k)
        ]

    # -- acting ------------------------------------------------------------------------------
    def _parameters(self, observation: RegionsObservation, e: int) -> np.ndarray:
        plant, o = self.plant, self.options
        dt_h = plant.substep_s / 3600.0
        endo, exo = [], []
        for c in range(o.horizon_cycles):
            t = observation.time_s + c * plant.cycle_s + 0.5 * plant.substep_s
            inner, gate = plant.demand.flows_veh_h(t)
            endo.append(inner.reshape(-1) * dt_h)
            exo.append(gate.reshape(-1) * dt_h if self.n_gates else np.zeros(1))
        queue = observation.gate_queue_od_veh[e].reshape(-1) if self.n_gates else np.zeros(1)
        return np.concatenate(
            [
                observation.accumulation_veh[e].reshape(-1),
                observation.inner_backlog_od_veh[e].reshape(-1),
                queue,
                np.stack(endo, axis=1).reshape(-1, order="F"),
                np.stack(exo, axis=1).reshape(-1, order="F"),
            ]
        )

    def _start(self, e: int) -> np.ndarray:
        h, m = self.options.horizon_cycles, self.n_controls
        plan = self._plans.get(e)
        if plan is None:
            return 0.5 * (self._lbx + self._ubx)
        shifted = np.concatenate([plan[m:], plan[-m:]])
        return np.clip(shifted, self._lbx, self._ubx).reshape(h * m)

    def act(self, observation: RegionsObservation) -> tuple[Any, Any]:
        batch = observation.accumulation_veh.shape[0]
        first = np.zeros((batch, self.n_controls))
        for e in range(batch):
            start = time.perf_counter()
            solution = self._solver(x0=self._start(e), p=self._parameters(observation, e), lbx=self._lbx, ubx=self._ubx)
            self.solve_times_s.append(time.perf_counter() - start)
            if self._solver.stats()["success"]:  # IPOPT may end a hair outside its bounds
                self._plans[e] = np.clip(np.asarray(solution["x"]).reshape(-1), self._lbx, self._ubx)
            else:
                self.failures += 1
                self._plans[e] = self._start(e)
            first[e] = self._plans[e][: self.n_controls]
        u = first[:, : self.n_boundaries]
        rates = first[:, self.n_boundaries :] * self.plant.open_gate_veh_h if self.n_gates else None
        return rates, u


def build_mpc_regions() -> RegionsMPC:
    """The registry's ``mpc-regions``: the MPC on TTS, 10 control cycles ahead."""
    return RegionsMPC(RegionsMPCOptions(objective="tts", horizon_cycles=10))
