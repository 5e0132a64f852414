"""Array operations the NTM needs, so one transition serves numpy (plant) and CasADi (MPC).

The NTM and MFD code calls only these operations (plus + - * /). :data:`NUMPY_OPS` evaluates
exactly on numpy arrays with a leading batch axis and a trailing meter axis; the MPC builds a
CasADi counterpart (:func:`casadi_ops`) whose ``minimum``/``maximum`` are smoothed so IPOPT
sees a differentiable problem.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["NUMPY_OPS", "ArrayOps", "casadi_ops"]


@dataclass(frozen=True)
class ArrayOps:
    """The arithmetic backend of the NTM.

    ``sum_meters`` sums over the meter axis; ``per_meter`` lifts a per-region value so it
    broadcasts against per-meter values.
    """

    name: str
    minimum: Callable[[Any, Any], Any]
    maximum: Callable[[Any, Any], Any]
    sqrt: Callable[[Any], Any]
    sum_meters: Callable[[Any], Any]
    per_meter: Callable[[Any], Any]


NUMPY_OPS = ArrayOps(
    name="numpy",
    minimum=np.minimum,
    maximum=np.maximum,
    sqrt=np.sqrt,
    sum_meters=lambda x: np.sum(x, axis=-1),
    per_meter=lambda x: np.asarray(x)[..., None],
)


def casadi_ops(smoothing: float, relative: float = 0.0) -> ArrayOps:
    """CasADi operations with min/max smoothed: min(a, b) ~ (a + b - sqrt((a - b)^2 + w^2)) / 2.

    w^2 = smoothing^2 + relative^2 (a^2 + b^2): ``smoothing`` is an absolute width in the units
    of the compared quantities (vehicles per sub-step in the NTM), ``relative`` widens it with
    their size. The error is at most w / 2; the smoothed min never exceeds either argument and
    the smoothed max never falls below either.
    """
    import casadi as ca

    if not smoothing > 0:
        raise ValueError(f"smoothing must be > 0; got {smoothing}")
    if not relative >= 0:
        raise ValueError(f"relative smoothing must be >= 0; got {relative}")
    s2, r2 = float(smoothing) ** 2, float(relative) ** 2

    def width(a: Any, b: Any) -> Any:
        return ca.sqrt((a - b) ** 2 + r2 * (a * a + b * b) + s2) if r2 > 0 else ca.sqrt((a - b) ** 2 + s2)

    return ArrayOps(
        name="casadi" if r2 == 0 else "casadi-scaled",
        minimum=lambda a, b: 0.5 * (a + b - width(a, b)),
        maximum=lambda a, b: 0.5 * (a + b + width(a, b)),
        sqrt=ca.sqrt,
        sum_meters=ca.sum1,
        per_meter=lambda x: x,
    )
