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


def casadi_ops(smoothing: float) -> ArrayOps:
    """CasADi operations with min/max smoothed: min(a, b) ~ (a + b - sqrt((a - b)^2 + s^2)) / 2.

    ``smoothing`` is in the units of the compared quantities (vehicles per sub-step in the
    NTM); the error of the smoothed min is at most smoothing / 2.
    """
    import casadi as ca

    if not smoothing > 0:
        raise ValueError(f"smoothing must be > 0; got {smoothing}")
    s2 = float(smoothing) ** 2

    def smooth_min(a: Any, b: Any) -> Any:
        return 0.5 * (a + b - ca.sqrt((a - b) ** 2 + s2))

    def smooth_max(a: Any, b: Any) -> Any:
        return 0.5 * (a + b + ca.sqrt((a - b) ** 2 + s2))

    return ArrayOps(
        name="casadi",
        minimum=smooth_min,
        maximum=smooth_max,
        sqrt=ca.sqrt,
        sum_meters=ca.sum1,
        per_meter=lambda x: x,
    )
