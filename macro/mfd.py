"""MFD forms: trip completion G(N) [veh/h] as a function of accumulation N [veh].

Each form is a frozen dataclass evaluated through an :class:`~macro.ops.ArrayOps` backend, so
the same expression serves the numpy plant and the CasADi MPC. Production [veh km/h] is
G(N) times the average trip length, which the region model holds.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import asdict, dataclass, replace
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from macro.ops import NUMPY_OPS, ArrayOps

__all__ = [
    "GEROLIMINIS_2013",
    "MFD",
    "CubicMFD",
    "PiecewiseLinearMFD",
    "TrapezoidMFD",
    "mfd_from_dict",
]


@runtime_checkable
class MFD(Protocol):
    form: ClassVar[str]

    def trip_completion_veh_h(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any: ...

    @property
    def critical_accumulation_veh(self) -> float: ...

    @property
    def capacity_veh_h(self) -> float: ...

    def completion_scaled(self, factor: float) -> MFD: ...

    def to_dict(self) -> dict[str, Any]: ...


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0; got {value!r}")


@dataclass(frozen=True)
class CubicMFD:
    """G(N) = a1 N + a2 N^2 + a3 N^3 through the origin [veh/h], N in veh.

    Past its first stationary point after the peak (the local minimum of a cubic with a3 > 0)
    or its first positive root, G is held at that level, so G never rises again with more
    vehicles and never goes negative. ``floor_veh_h`` bounds G from below in congestion
    (G >= min(floor, a1 N)); 0 = no floor.
    """

    form: ClassVar[str] = "cubic"
    a1: float
    a2: float
    a3: float
    floor_veh_h: float = 0.0

    def __post_init__(self) -> None:
        for name in ("a1", "a2", "a3", "floor_veh_h"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"CubicMFD.{name} must be finite; got {value!r}")
        _positive("CubicMFD.a1 (initial slope)", self.a1)
        if self.a2 >= 0 and self.a3 >= 0:
            raise ValueError("CubicMFD must turn down: need a2 < 0 or a3 < 0")
        if not (math.isfinite(self.floor_veh_h) and self.floor_veh_h >= 0):
            raise ValueError(f"CubicMFD.floor_veh_h must be finite and >= 0; got {self.floor_veh_h!r}")

    def stationary_points(self) -> list[float]:
        roots = np.roots([3 * self.a3, 2 * self.a2, self.a1]) if self.a3 != 0 else np.array([-self.a1 / (2 * self.a2)])
        return sorted(float(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0)

    @property
    def critical_accumulation_veh(self) -> float:
        return self.stationary_points()[0]

    @functools.cached_property
    def hold_accumulation_veh(self) -> float:
        """N past which G is held constant (second stationary point or first positive root)."""
        candidates = self.stationary_points()[1:]
        roots = np.roots([self.a3, self.a2, self.a1]) if self.a3 != 0 else np.array([-self.a1 / self.a2])
        candidates += [float(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
        return min(candidates) if candidates else math.inf

    @property
    def capacity_veh_h(self) -> float:
        return float(self.trip_completion_veh_h(self.critical_accumulation_veh))

    def trip_completion_veh_h(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        hold = self.hold_accumulation_veh
        n = accumulation_veh if math.isinf(hold) else ops.minimum(accumulation_veh, hold)
        g = ops.maximum(((self.a3 * n + self.a2) * n + self.a1) * n, 0.0)
        if self.floor_veh_h > 0:
            g = ops.maximum(g, ops.minimum(self.floor_veh_h, self.a1 * accumulation_veh))
        return g

    def scaled(self, accumulation_factor: float, completion_factor: float) -> CubicMFD:
        """The same shape with N stretched by one factor and G by another."""
        s, g = accumulation_factor, completion_factor
        return CubicMFD(
            a1=self.a1 * g / s, a2=self.a2 * g / s**2, a3=self.a3 * g / s**3, floor_veh_h=self.floor_veh_h * g
        )

    def completion_scaled(self, factor: float) -> CubicMFD:
        """The same curve with G multiplied by ``factor`` (the critical accumulation stays)."""
        _positive("completion factor", factor)
        return self.scaled(1.0, factor)

    def to_dict(self) -> dict[str, Any]:
        return {"form": self.form, **asdict(self)}


@dataclass(frozen=True)
class TrapezoidMFD:
    """A smoothed trapezoid: G = smin(v N, G_max, w (N_jam - N)), floored at ``floor_veh_h``.

    ``free_flow_slope_per_h`` v [1/h], ``capacity`` G_max [veh/h], ``jam_accumulation_veh``
    N_jam, ``congested_slope_per_h`` w [1/h], ``smoothing_veh_h`` the width of the rounded
    corners [veh/h]. ``floor_veh_h`` bounds G from below in congestion (G >= min(floor, v N));
    0 = a true gridlock never clears.
    """

    form: ClassVar[str] = "trapezoid"
    free_flow_slope_per_h: float
    capacity: float
    jam_accumulation_veh: float
    congested_slope_per_h: float
    smoothing_veh_h: float = 200.0
    floor_veh_h: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "free_flow_slope_per_h",
            "capacity",
            "jam_accumulation_veh",
            "congested_slope_per_h",
            "smoothing_veh_h",
        ):
            _positive(f"TrapezoidMFD.{name}", getattr(self, name))
        if not (math.isfinite(self.floor_veh_h) and 0 <= self.floor_veh_h < self.capacity):
            raise ValueError(f"TrapezoidMFD.floor_veh_h must be in [0, capacity); got {self.floor_veh_h!r}")
        if (
            self.capacity / self.free_flow_slope_per_h
            >= self.jam_accumulation_veh - self.capacity / self.congested_slope_per_h
        ):
            raise ValueError("TrapezoidMFD: the free-flow and congested branches overlap (capacity too high)")

    def _smin(self, a: Any, b: Any, ops: ArrayOps) -> Any:
        s = self.smoothing_veh_h
        return 0.5 * (a + b - ops.sqrt((a - b) * (a - b) + s * s))

    @property
    def critical_accumulation_veh(self) -> float:
        """Start of the capacity plateau (where v N reaches G_max)."""
        return self.capacity / self.free_flow_slope_per_h

    @property
    def capacity_veh_h(self) -> float:
        grid = np.linspace(0.0, self.jam_accumulation_veh, 4001)
        return float(np.max(self.trip_completion_veh_h(grid)))

    def trip_completion_veh_h(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        n = accumulation_veh
        g = self._smin(self.free_flow_slope_per_h * n, self.capacity, ops)
        g = self._smin(g, self.congested_slope_per_h * (self.jam_accumulation_veh - n), ops)
        # the smoothed min dips slightly below v*N at N = 0; never below zero
        g = ops.maximum(g, 0.0)
        if self.floor_veh_h > 0:
            g = ops.maximum(g, ops.minimum(self.floor_veh_h, self.free_flow_slope_per_h * n))
        return g

    def completion_scaled(self, factor: float) -> TrapezoidMFD:
        """The same curve with G multiplied by ``factor`` (the critical accumulation stays)."""
        _positive("completion factor", factor)
        return replace(
            self,
            free_flow_slope_per_h=self.free_flow_slope_per_h * factor,
            capacity=self.capacity * factor,
            congested_slope_per_h=self.congested_slope_per_h * factor,
            smoothing_veh_h=self.smoothing_veh_h * factor,
            floor_veh_h=self.floor_veh_h * factor,
        )

    def to_dict(self) -> dict[str, Any]:
        return {"form": self.form, **asdict(self)}


@dataclass(frozen=True)
class PiecewiseLinearMFD:
    """G(N) linear between knots (N_k, G_k), starting at (0, 0), held at the last value.

    ``smoothing_veh`` rounds each corner over about that many vehicles (a ramp max(x, 0)
    becomes (x + sqrt(x^2 + s^2)) / 2), so gradient-based optimisers (the MPC) see a smooth
    curve; 0 (the default) is the exact piecewise-linear curve.
    """

    form: ClassVar[str] = "piecewise"
    accumulation_knots_veh: tuple[float, ...]
    completion_knots_veh_h: tuple[float, ...]
    smoothing_veh: float = 0.0

    def __post_init__(self) -> None:
        n = tuple(float(x) for x in self.accumulation_knots_veh)
        g = tuple(float(x) for x in self.completion_knots_veh_h)
        object.__setattr__(self, "accumulation_knots_veh", n)
        object.__setattr__(self, "completion_knots_veh_h", g)
        if len(n) != len(g) or len(n) < 2:
            raise ValueError("PiecewiseLinearMFD needs >= 2 knots with as many N as G values")
        if n[0] != 0.0 or g[0] != 0.0:
            raise ValueError("PiecewiseLinearMFD must start at (0, 0)")
        if any(b <= a for a, b in itertools.pairwise(n)):
            raise ValueError("PiecewiseLinearMFD.accumulation_knots_veh must increase strictly")
        if any((not math.isfinite(x)) or x < 0 for x in g):
            raise ValueError("PiecewiseLinearMFD.completion_knots_veh_h must be finite and >= 0")
        if not (math.isfinite(self.smoothing_veh) and self.smoothing_veh >= 0):
            raise ValueError(f"PiecewiseLinearMFD.smoothing_veh must be finite and >= 0; got {self.smoothing_veh!r}")

    @property
    def critical_accumulation_veh(self) -> float:
        return self.accumulation_knots_veh[int(np.argmax(self.completion_knots_veh_h))]

    @property
    def capacity_veh_h(self) -> float:
        return max(self.completion_knots_veh_h)

    def trip_completion_veh_h(self, accumulation_veh: Any, ops: ArrayOps = NUMPY_OPS) -> Any:
        # sum of ramps: G = g0 + sum_k slope_change_k * max(N - N_k, 0), written with ops only
        n_k, g_k = self.accumulation_knots_veh, self.completion_knots_veh_h
        slopes = [(g_k[i + 1] - g_k[i]) / (n_k[i + 1] - n_k[i]) for i in range(len(n_k) - 1)] + [0.0]
        n = accumulation_veh
        s = self.smoothing_veh

        def ramp(x: Any) -> Any:
            return ops.maximum(x, 0.0) if s == 0 else 0.5 * (x + ops.sqrt(x * x + s * s))

        g: Any = slopes[0] * ops.maximum(n, 0.0)  # the first corner (the origin) stays exact
        for i in range(1, len(n_k)):
            g = g + (slopes[i] - slopes[i - 1]) * ramp(n - n_k[i])
        return ops.maximum(g, 0.0)

    def completion_scaled(self, factor: float) -> PiecewiseLinearMFD:
        """The same curve with G multiplied by ``factor`` (the critical accumulation stays)."""
        _positive("completion factor", factor)
        return replace(self, completion_knots_veh_h=tuple(g * factor for g in self.completion_knots_veh_h))

    def to_dict(self) -> dict[str, Any]:
        return {"form": self.form, **asdict(self)}


_FORMS: dict[str, type] = {cls.form: cls for cls in (CubicMFD, TrapezoidMFD, PiecewiseLinearMFD)}


def mfd_from_dict(data: dict[str, Any]) -> MFD:
    """Rebuild an MFD from :meth:`to_dict` output; unknown forms and fields are refused."""
    if not isinstance(data, dict) or "form" not in data:
        raise ValueError("an MFD must be a JSON object with a 'form' field")
    form = data["form"]
    if form not in _FORMS:
        raise ValueError(f"unknown MFD form {form!r}; allowed: {sorted(_FORMS)}")
    cls = _FORMS[form]
    params = {k: v for k, v in data.items() if k != "form"}
    known = set(cls.__dataclass_fields__)
    unknown = sorted(set(params) - known)
    if unknown:
        raise ValueError(f"unknown field(s) {unknown} for MFD form {form!r}; allowed: {sorted(known)}")
    try:
        return cls(**params)
    except TypeError as exc:
        raise ValueError(f"MFD form {form!r}: {exc}") from None


#: The cubic trip-completion MFD of Geroliminis, Haddad & Ramezani (2013, IEEE T-ITS 14(1)),
#: G(n) = 1.4877e-7 n^3 - 2.9815e-3 n^2 + 15.0912 n [veh/h] for a region of about 10,000 veh
#: jam accumulation; critical accumulation about 3,390 veh, capacity about 22,700 veh/h.
GEROLIMINIS_2013 = CubicMFD(a1=15.0912, a2=-2.9815e-3, a3=1.4877e-7)
