"""The network transmission model (NTM) of one protected region with metered feeders.

The transition :func:`ntm_substep` is written once, in operations that numpy and CasADi both
evaluate (see :mod:`macro.ops`): the macro plant steps it batched over many episodes, the MPC
optimises over it.

State: accumulation inside N [veh], the queue at each meter Q_m [veh] (vehicles waiting on
the feeder link or not yet able to enter it: the virtual queue) and the backlog of endogenous
trips B [veh] that could not yet enter the network at their inner origin. In one sub-step of dt:

- the region accepts a fraction f(N) = clip((N_jam - N) / (N_jam - N_onset), 0, 1) of each
  entry's capacity: full until N_onset, none at jam accumulation N_jam;
- endogenous trips enter from the inner origins: e = min(B + arrivals, f_in(N) E_inner dt), where
  f_in is f (the "shared" receiving structure) or the inner origins' own fraction of the same
  shape with its own onset and jam ("inner-separate");
- exogenous trips join the queue of their feeder; each meter lets through
  u_m = min(Q_m + arrivals_m, r_m dt, f(N) E_feeder dt), what is queued, the meter's rate r_m
  (the caller passes the feeder's entry capacity for an unmetered feeder) and the feeder's
  share of what the region accepts;
- trips complete at G(N) dt, never more than are inside. With a :class:`Hysteresis`, G after
  the accumulation has peaked at P (the running maximum of N, a fourth state the caller carries
  when it passes ``peak_accumulation_veh``) follows the region's unloading branch: G(N) times
  1 + w (phi(P) - 1), w = clip((P - N) / width, 0, 1), phi = 1 + shallow gain after a shallow peak
  and 1 - deep loss after a deep one (SUMO's no-control runs unload far below their loading
  branch, its PI runs above it: ``docs/research/calibration_branches.md``).

Vehicle-hours inside count N; vehicle-hours outside count what waits to enter: the feeder
queues and the endogenous backlog B (as the micro plant counts SUMO's insertion backlog and
departDelay outside).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from macro.mfd import GEROLIMINIS_2013, MFD, CubicMFD, mfd_from_dict
from macro.ops import NUMPY_OPS, ArrayOps

__all__ = [
    "Hysteresis",
    "NTMStep",
    "RegionModel",
    "StackedRegionModel",
    "default_region_model",
    "hysteresis_factor",
    "ntm_substep",
    "receiving_fraction",
]


def hysteresis_factor(
    shallow_gain: Any,
    deep_loss: Any,
    shallow_peak_veh: Any,
    deep_peak_veh: Any,
    width_veh: Any,
    accumulation_veh: Any,
    peak_accumulation_veh: Any,
    ops: ArrayOps = NUMPY_OPS,
) -> Any:
    """The unloading branch's factor on G(N) (see :class:`Hysteresis`; parameters may be
    per-episode arrays): 1 on the loading branch (N at its peak so far)."""
    depth = ops.minimum(
        ops.maximum((peak_accumulation_veh - shallow_peak_veh) / (deep_peak_veh - shallow_peak_veh), 0.0), 1.0
    )
    branch = 1.0 + shallow_gain - depth * (shallow_gain + deep_loss)
    below_peak = ops.minimum(ops.maximum((peak_accumulation_veh - accumulation_veh) / width_veh, 0.0), 1.0)
    return 1.0 + below_peak * (branch - 1.0)


@dataclass(frozen=True)
class Hysteresis:
    """The region's unloading branch, by the depth of its peak (separate loading and unloading branches).

    Once N has fallen below its peak P so far (by ``width_veh`` for the full effect), G(N) is
    the MFD's times phi(P): 1 + ``shallow_gain`` after a peak up to ``shallow_peak_veh``,
    1 - ``deep_loss`` after one from ``deep_peak_veh`` up, linear between. A shallow overload
    recovers with a homogeneous network that discharges well (gain > 0); a deep one leaves a
    gridlocked, heterogeneous network behind that discharges badly (loss > 0). ``memory_s``: the
    time constant [s] over which the remembered peak relaxes toward N once N is below it (the
    network forgets an old overload); None: it never fades (the episode's running maximum).
    """

    shallow_gain: float
    deep_loss: float
    shallow_peak_veh: float
    deep_peak_veh: float
    width_veh: float = 50.0
    memory_s: float | None = None

    def __post_init__(self) -> None:
        memory = self.memory_s
        number = isinstance(memory, (int, float)) and not isinstance(memory, bool)
        if memory is not None and not (number and math.isfinite(memory) and memory > 0):
            raise ValueError(f"Hysteresis.memory_s must be a finite number > 0 [s] or None (no fading); got {memory!r}")
        for f in _HYSTERESIS_FIELDS:
            value = getattr(self, f)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"Hysteresis.{f} must be a finite number; got {value!r}")
            object.__setattr__(self, f, float(value))
        if not (self.shallow_gain > -1.0 and self.deep_loss < 1.0):
            raise ValueError(
                f"Hysteresis: need shallow_gain > -1 and deep_loss < 1 (G stays positive); "
                f"got {self.shallow_gain!r}, {self.deep_loss!r}"
            )
        if not (0 < self.shallow_peak_veh < self.deep_peak_veh and self.width_veh > 0):
            raise ValueError(
                f"Hysteresis: need 0 < shallow_peak_veh < deep_peak_veh and width_veh > 0; got "
                f"{self.shallow_peak_veh!r}, {self.deep_peak_veh!r}, {self.width_veh!r}"
            )

    def factor(self, accumulation_veh: Any, peak_accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        """The factor on G at accumulation N after the peak P so far."""
        return hysteresis_factor(
            *(getattr(self, f) for f in _HYSTERESIS_FIELDS), accumulation_veh, peak_accumulation_veh, ops
        )

    def relaxation(self, dt_s: float) -> float:
        """The share of the gap between the peak and N that one step of ``dt_s`` forgets (0: none)."""
        return 0.0 if self.memory_s is None else min(dt_s / self.memory_s, 1.0)

    def to_dict(self) -> dict[str, float]:
        memory = {} if self.memory_s is None else {"memory_s": self.memory_s}
        return {**{f: getattr(self, f) for f in _HYSTERESIS_FIELDS}, **memory}

    @classmethod
    def from_dict(cls, data: Any) -> Hysteresis:
        if not isinstance(data, dict):
            raise ValueError(f"region model: 'hysteresis' must be an object of {list(_HYSTERESIS_FIELDS)}")
        unknown = sorted(set(data) - set(_HYSTERESIS_FIELDS) - {"memory_s"})
        missing = sorted(set(_HYSTERESIS_FIELDS[:4]) - set(data))
        if unknown or missing:
            raise ValueError(
                f"region model: 'hysteresis' has unknown field(s) {unknown} / lacks {missing}; "
                f"allowed: {[*_HYSTERESIS_FIELDS, 'memory_s']}"
            )
        return cls(**data)


_HYSTERESIS_FIELDS = ("shallow_gain", "deep_loss", "shallow_peak_veh", "deep_peak_veh", "width_veh")
#: A member without hysteresis in a stacked batch: a factor of exactly 1.
_NO_HYSTERESIS = Hysteresis(0.0, 0.0, 1.0, 2.0, 1.0)


@dataclass(frozen=True)
class RegionModel:
    """The macroscopic model of the protected region.

    ``mfd``: trip completion G(N). ``trip_length_km``: average trip length inside [km]
    (production = G(N) * trip_length_km). ``jam_accumulation_veh``: N at which the region
    accepts no more inflow. ``receiving_onset_veh``: N past which the receiving capacity
    starts to fall. ``entry_capacity_veh_h``: what one unmetered feeder can pass into the
    region [veh/h]. ``inner_entry_capacity_veh_h``: what all inner origins together can insert
    [veh/h]. ``inner_receiving_onset_veh`` / ``inner_jam_accumulation_veh``: where the inner
    origins' own receiving fraction starts to fall and reaches zero (SUMO inserts a trip at an
    inner origin only where its lane has room, which need not follow the feeders' entry); None:
    the inner origins share the feeders' fraction f(N) (the "shared" receiving structure).
    ``hysteresis``: the unloading branch (:class:`Hysteresis`); None: one G(N) for both.
    ``provenance``: where the numbers come from.
    """

    mfd: MFD
    trip_length_km: float
    jam_accumulation_veh: float
    receiving_onset_veh: float
    entry_capacity_veh_h: float
    inner_entry_capacity_veh_h: float = 60000.0
    provenance: str = ""
    inner_receiving_onset_veh: float | None = None
    inner_jam_accumulation_veh: float | None = None
    hysteresis: Hysteresis | None = None

    def __post_init__(self) -> None:
        for name in (
            "trip_length_km",
            "jam_accumulation_veh",
            "receiving_onset_veh",
            "entry_capacity_veh_h",
            "inner_entry_capacity_veh_h",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"RegionModel.{name} must be a finite number > 0; got {value!r}")
        if not self.receiving_onset_veh < self.jam_accumulation_veh:
            raise ValueError(
                f"RegionModel.receiving_onset_veh ({self.receiving_onset_veh}) must be below "
                f"jam_accumulation_veh ({self.jam_accumulation_veh})"
            )
        inner = (self.inner_receiving_onset_veh, self.inner_jam_accumulation_veh)
        if (inner[0] is None) != (inner[1] is None):
            raise ValueError("RegionModel.inner_receiving_onset_veh and inner_jam_accumulation_veh go together")
        if inner[0] is not None and not (
            all(isinstance(v, (int, float)) and math.isfinite(v) for v in inner) and 0 < inner[0] < inner[1]
        ):
            raise ValueError(
                f"RegionModel: need 0 < inner_receiving_onset_veh < inner_jam_accumulation_veh; got {inner}"
            )

    @property
    def receiving_structure(self) -> str:
        """ "shared": inner origins and feeders enter under one f(N); "inner-separate": each its own."""
        return "shared" if self.inner_receiving_onset_veh is None else "inner-separate"

    @property
    def critical_accumulation_veh(self) -> float:
        return self.mfd.critical_accumulation_veh

    def trip_completion_veh_h(
        self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS, peak_accumulation_veh: Any = None
    ) -> Any:
        """G(N) [veh/h]; with a hysteresis and the peak P so far, on the branch it puts N on."""
        g = self.mfd.trip_completion_veh_h(accumulation_veh, ops)
        if self.hysteresis is None or peak_accumulation_veh is None:
            return g
        return g * self.hysteresis.factor(accumulation_veh, peak_accumulation_veh, ops)

    def next_peak_veh(self, peak_accumulation_veh: Any, next_accumulation_veh: Any, dt_s: float, ops: ArrayOps) -> Any:
        """The remembered peak after a sub-step that ends at N': N' if higher, else the peak
        relaxed toward N' by the hysteresis' memory."""
        a = 0.0 if self.hysteresis is None else self.hysteresis.relaxation(dt_s)
        return _next_peak(peak_accumulation_veh, next_accumulation_veh, a, ops)

    def production_veh_km_h(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        return self.trip_length_km * self.mfd.trip_completion_veh_h(accumulation_veh, ops)

    def receiving_fraction(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        """f(N): the fraction of each entry's capacity the region accepts at accumulation N."""
        return receiving_fraction(self.jam_accumulation_veh, self.receiving_onset_veh, accumulation_veh, ops)

    def inner_receiving_fraction(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        """The inner origins' fraction: their own (see the class docstring), else f(N)."""
        if self.inner_receiving_onset_veh is None:
            return self.receiving_fraction(accumulation_veh, ops)
        return receiving_fraction(
            self.inner_jam_accumulation_veh, self.inner_receiving_onset_veh, accumulation_veh, ops
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "mfd": self.mfd.to_dict(),
            "trip_length_km": self.trip_length_km,
            "jam_accumulation_veh": self.jam_accumulation_veh,
            "receiving_onset_veh": self.receiving_onset_veh,
            "entry_capacity_veh_h": self.entry_capacity_veh_h,
            "inner_entry_capacity_veh_h": self.inner_entry_capacity_veh_h,
            "provenance": self.provenance,
            **(
                {}
                if self.inner_receiving_onset_veh is None
                else {
                    "inner_receiving_onset_veh": self.inner_receiving_onset_veh,
                    "inner_jam_accumulation_veh": self.inner_jam_accumulation_veh,
                }
            ),
            **({} if self.hysteresis is None else {"hysteresis": self.hysteresis.to_dict()}),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RegionModel:
        if not isinstance(data, dict):
            raise ValueError("a region model must be a JSON object")
        required = {"mfd", "trip_length_km", "jam_accumulation_veh", "receiving_onset_veh", "entry_capacity_veh_h"}
        missing = sorted(required - set(data))
        if missing:
            raise ValueError(f"region model is missing field(s) {missing}")
        optional = {
            "provenance",
            "inner_entry_capacity_veh_h",
            "inner_receiving_onset_veh",
            "inner_jam_accumulation_veh",
            "hysteresis",
        }
        unknown = sorted(set(data) - required - optional)
        if unknown:
            raise ValueError(f"region model has unknown field(s) {unknown}")
        return cls(
            mfd=mfd_from_dict(data["mfd"]),
            trip_length_km=data["trip_length_km"],
            jam_accumulation_veh=data["jam_accumulation_veh"],
            receiving_onset_veh=data["receiving_onset_veh"],
            entry_capacity_veh_h=data["entry_capacity_veh_h"],
            inner_entry_capacity_veh_h=data.get("inner_entry_capacity_veh_h", 60000.0),
            provenance=str(data.get("provenance", "")),
            inner_receiving_onset_veh=data.get("inner_receiving_onset_veh"),
            inner_jam_accumulation_veh=data.get("inner_jam_accumulation_veh"),
            hysteresis=None if data.get("hysteresis") is None else Hysteresis.from_dict(data["hysteresis"]),
        )

    def with_mfd(self, mfd: MFD) -> RegionModel:
        return replace(self, mfd=mfd)


def receiving_fraction(jam_veh: Any, onset_veh: Any, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
    """f(N) = clip((N_jam - N) / (N_jam - N_onset), 0, 1): full receiving capacity until the onset,
    none at jam accumulation (parameters may be per-episode arrays)."""
    return ops.minimum(ops.maximum((jam_veh - accumulation_veh) / (jam_veh - onset_veh), 0.0), 1.0)


class StackedRegionModel:
    """One region model per episode of a batch, for :func:`ntm_substep` on the whole batch at once.

    The numeric parameters are arrays with one value per episode (B,). G(N) of every member is
    tabulated on a grid of ``grid_step_veh`` up to 1.5 x the largest jam accumulation (held at
    the last value beyond) and interpolated linearly, so one numpy evaluation serves members of
    any MFD form. Accumulations must have the batch's shape (B,). Numpy only (the MPC optimises
    one model).
    """

    def __init__(self, models: Sequence[RegionModel], grid_step_veh: float = 1.0):
        if not models:
            raise ValueError("StackedRegionModel needs at least one region model")
        self.members = tuple(models)
        for name in _STACKED:
            setattr(self, name, np.array([getattr(m, name) for m in self.members], dtype=float))
        # members of the shared structure hold the feeders' f(N) for their inner origins too
        self.inner_receiving_onset_veh = np.array(
            [
                m.receiving_onset_veh if m.inner_receiving_onset_veh is None else m.inner_receiving_onset_veh
                for m in models
            ]
        )
        self.inner_jam_accumulation_veh = np.array(
            [
                m.jam_accumulation_veh if m.inner_jam_accumulation_veh is None else m.inner_jam_accumulation_veh
                for m in models
            ]
        )
        for f in _HYSTERESIS_FIELDS:  # members without one hold the neutral factor 1
            values = [getattr(m.hysteresis or _NO_HYSTERESIS, f) for m in self.members]
            setattr(self, f"hysteresis_{f}", np.array(values, dtype=float))
        self.has_hysteresis = any(m.hysteresis is not None for m in self.members)
        memory = [None if m.hysteresis is None else m.hysteresis.memory_s for m in self.members]
        self._memory_s = np.array([np.inf if t is None else t for t in memory], dtype=float)  # inf: never fades
        separate = any(m.receiving_structure != "shared" for m in self.members)
        self.receiving_structure = "inner-separate" if separate else "shared"
        self.grid_step_veh = float(grid_step_veh)
        grid = np.arange(0.0, 1.5 * float(np.max(self.jam_accumulation_veh)) + 2 * grid_step_veh, grid_step_veh)
        curves = {id(m): np.asarray(m.trip_completion_veh_h(grid), dtype=float) for m in self.members}
        self._table = np.stack([curves[id(m)] for m in self.members])  # each distinct member tabulated once
        self._rows = np.arange(len(self.members))

    def receiving_fraction(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        return receiving_fraction(self.jam_accumulation_veh, self.receiving_onset_veh, accumulation_veh, ops)

    def inner_receiving_fraction(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        return receiving_fraction(
            self.inner_jam_accumulation_veh, self.inner_receiving_onset_veh, accumulation_veh, ops
        )

    def trip_completion_veh_h(
        self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS, peak_accumulation_veh: Any = None
    ) -> Any:
        """G(N) of each episode's own member [veh/h], shape (B,) (on its branch, given the peaks)."""
        last = self._table.shape[1] - 1
        x = np.clip(np.asarray(accumulation_veh, dtype=float) / self.grid_step_veh, 0.0, last - 1e-9)
        i = x.astype(int)
        low = self._table[self._rows, i]
        g = low + (x - i) * (self._table[self._rows, i + 1] - low)
        if not self.has_hysteresis or peak_accumulation_veh is None:
            return g
        params = (getattr(self, f"hysteresis_{f}") for f in _HYSTERESIS_FIELDS)
        return g * hysteresis_factor(*params, accumulation_veh, peak_accumulation_veh, ops)

    def next_peak_veh(self, peak_accumulation_veh: Any, next_accumulation_veh: Any, dt_s: float, ops: ArrayOps) -> Any:
        """Each episode's remembered peak after the sub-step (see :meth:`RegionModel.next_peak_veh`)."""
        a = np.minimum(dt_s / self._memory_s, 1.0)
        return _next_peak(peak_accumulation_veh, next_accumulation_veh, a, ops)


def _next_peak(peak: Any, n_next: Any, relaxation: Any, ops: ArrayOps) -> Any:
    """max(N', P - a (P - N')): N' where it is higher, else P relaxed toward N' by the share a."""
    return ops.maximum(n_next, peak - relaxation * (peak - n_next))


#: The parameters a stacked model holds per episode.
_STACKED = (
    "trip_length_km",
    "jam_accumulation_veh",
    "receiving_onset_veh",
    "entry_capacity_veh_h",
    "inner_entry_capacity_veh_h",
)


@dataclass(frozen=True)
class NTMStep:
    """The result of one sub-step; every count is in vehicles over the sub-step."""

    accumulation_veh: Any
    feeder_queue_veh: Any
    inner_backlog_veh: Any
    inflow_veh: Any  # per meter
    completed_veh: Any
    trip_completion_veh_h: Any  # G(N) x completion_factor at the start of the sub-step
    vehicle_hours_inside: Any
    vehicle_hours_outside: Any
    peak_accumulation_veh: Any = None  # the running maximum of N (when the caller carries it)


def ntm_substep(
    accumulation_veh: Any,
    feeder_queue_veh: Any,
    inner_backlog_veh: Any,
    endogenous_arrivals_veh: Any,
    exogenous_arrivals_veh: Any,
    meter_rate_veh_h: Any,
    dt_s: float,
    model: RegionModel | StackedRegionModel,
    ops: ArrayOps = NUMPY_OPS,
    completion_factor: Any = 1.0,
    peak_accumulation_veh: Any = None,
) -> NTMStep:
    """Advance the region by one sub-step of ``dt_s`` seconds.

    Shapes with numpy: accumulation, inner backlog and endogenous arrivals (...,); queues,
    exogenous arrivals and meter rates (..., n_feeders). ``meter_rate_veh_h`` is the effective
    rate of each meter (the caller passes the entry capacity for an unmetered feeder).
    ``completion_factor`` multiplies G(N) (MFD scatter; 1 = the deterministic MFD). ``model``:
    one region model, or a :class:`StackedRegionModel` of one per episode (numpy).
    ``peak_accumulation_veh``: the peak of N so far (..., ), for a model with a hysteresis; the
    step returns the next one. None: G stays on the loading branch.
    """
    dt_h = dt_s / 3600.0
    n = accumulation_veh
    accepted = model.receiving_fraction(n, ops)
    backlog = inner_backlog_veh + endogenous_arrivals_veh
    inner_accepted = accepted if model.receiving_structure == "shared" else model.inner_receiving_fraction(n, ops)
    entered = ops.minimum(backlog, inner_accepted * (model.inner_entry_capacity_veh_h * dt_h))
    waiting = feeder_queue_veh + exogenous_arrivals_veh
    feeder_share = ops.per_meter(accepted * (model.entry_capacity_veh_h * dt_h))
    inflow = ops.minimum(waiting, ops.minimum(meter_rate_veh_h * dt_h, feeder_share))
    peak = None if peak_accumulation_veh is None else ops.maximum(peak_accumulation_veh, n)
    completion_rate = model.trip_completion_veh_h(n, ops, peak) * completion_factor
    completed = ops.minimum(completion_rate * dt_h, n)
    n_next = n + entered + ops.sum_meters(inflow) - completed
    queue_next = waiting - inflow
    backlog_next = backlog - entered
    # trapezoidal vehicle-hours over the sub-step
    inside_h = 0.5 * (n + n_next) * dt_h
    outside_h = (
        0.5 * (ops.sum_meters(feeder_queue_veh) + inner_backlog_veh + ops.sum_meters(queue_next) + backlog_next) * dt_h
    )
    return NTMStep(
        accumulation_veh=n_next,
        feeder_queue_veh=queue_next,
        inner_backlog_veh=backlog_next,
        inflow_veh=inflow,
        completed_veh=completed,
        trip_completion_veh_h=completion_rate,
        vehicle_hours_inside=inside_h,
        vehicle_hours_outside=outside_h,
        peak_accumulation_veh=None if peak is None else model.next_peak_veh(peak, n_next, dt_s, ops),
    )


def default_region_model() -> RegionModel:
    """The placeholder model used until a calibration file for the scenario exists.

    Shape: the cubic of Geroliminis et al. (2013) rescaled so that its critical accumulation is
    1,200 veh (about 59 veh per km of inner link, 29 veh per lane-km, for the study's 20.4 km
    of two-lane inner links) and its capacity 11,250 trips/h (3.1 veh/s): the SUMO testbed's
    accumulation at peak completion and its peak completion of about 300 trips per 96 s cycle
    (micro/README.md; the study reports about 3 veh/s). Floored at a third of capacity (the
    study's lowest production under congestion). Jam accumulation 5,400 veh (20.4 km x 2 lanes at
    7.5 m per vehicle), receiving capacity falling from 2,500 veh on, 900 veh/h per unmetered
    feeder (two lanes at about 25% effective green of 1,800 veh/h/lane), 60,000 veh/h for all
    100 inner origins together, average trip length 0.8 km. Replace it with
    ``perimeter-dual calibrate`` output.
    """
    g = GEROLIMINIS_2013
    shape = g.scaled(
        accumulation_factor=1200.0 / g.critical_accumulation_veh,
        completion_factor=11250.0 / g.capacity_veh_h,
    )
    mfd = CubicMFD(a1=shape.a1, a2=shape.a2, a3=shape.a3, floor_veh_h=11250.0 / 3.0)
    return RegionModel(
        mfd=mfd,
        trip_length_km=0.8,
        jam_accumulation_veh=5400.0,
        receiving_onset_veh=2500.0,
        entry_capacity_veh_h=900.0,
        provenance="default: Geroliminis et al. (2013) cubic rescaled to the study's 5x5 grid (not calibrated)",
    )
