"""Fitting MFD forms to samples of (accumulation, trip completion) and choosing one by held-out error.

Samples come in groups (one group per loading run = one seed and demand scale), so the model
is chosen by its error on groups not used for fitting, never on the points it was fitted to.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from macro.mfd import MFD, CubicMFD, PiecewiseLinearMFD, TrapezoidMFD

__all__ = ["FORMS", "FitResult", "MFDSamples", "choose_model", "fit_all", "fit_cubic", "fit_piecewise", "fit_trapezoid"]


@dataclass(frozen=True)
class MFDSamples:
    """Per-interval samples: accumulation [veh], trip completion [veh/h], production [veh km/h].

    ``group`` labels the run each sample comes from (held-out splits by group); ``unloading``
    marks samples after the run's peak accumulation (the unloading branch).
    """

    accumulation_veh: np.ndarray
    completion_veh_h: np.ndarray
    production_veh_km_h: np.ndarray
    group: np.ndarray
    unloading: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __post_init__(self) -> None:
        n = len(self.accumulation_veh)
        for name in ("completion_veh_h", "production_veh_km_h", "group"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"MFDSamples.{name} must have {n} entries like accumulation_veh")
        if len(self.unloading) == 0:
            object.__setattr__(self, "unloading", np.zeros(n, dtype=bool))
        if n < 8:
            raise ValueError(f"MFDSamples needs at least 8 samples to fit an MFD; got {n}")
        if not (np.all(np.isfinite(self.accumulation_veh)) and np.all(np.isfinite(self.completion_veh_h))):
            raise ValueError("MFDSamples must be finite")

    def select(self, mask: np.ndarray) -> MFDSamples:
        return MFDSamples(
            self.accumulation_veh[mask],
            self.completion_veh_h[mask],
            self.production_veh_km_h[mask],
            self.group[mask],
            self.unloading[mask],
        )

    @property
    def trip_length_km(self) -> float:
        """Average trip length: total production over total completion."""
        return float(np.sum(self.production_veh_km_h) / max(np.sum(self.completion_veh_h), 1e-9))


@dataclass(frozen=True)
class FitResult:
    """One fitted form with its quality: R2 and RMSE on the fitting data, RMSE on held-out groups."""

    form: str
    mfd: MFD
    r2: float
    rmse_veh_h: float
    heldout_rmse_veh_h: float
    critical_accumulation_veh: float
    capacity_veh_h: float

    def to_dict(self) -> dict:
        return {
            "form": self.form,
            "mfd": self.mfd.to_dict(),
            "r2": self.r2,
            "rmse_veh_h": self.rmse_veh_h,
            "heldout_rmse_veh_h": self.heldout_rmse_veh_h,
            "critical_accumulation_veh": self.critical_accumulation_veh,
            "capacity_veh_h": self.capacity_veh_h,
        }


def fit_cubic(n: np.ndarray, g: np.ndarray) -> CubicMFD:
    """Least squares of G = a1 N + a2 N^2 + a3 N^3 (through the origin), in scaled units."""
    scale = max(float(np.max(n)), 1.0)
    x = n / scale
    design = np.column_stack([x, x**2, x**3])
    coef, *_ = np.linalg.lstsq(design, g, rcond=None)
    a1, a2, a3 = coef[0] / scale, coef[1] / scale**2, coef[2] / scale**3
    message = "the samples do not show a rising then falling MFD (no congested branch reached?)"
    if a1 <= 0 or (a2 >= 0 and a3 >= 0):
        raise ValueError(message)
    mfd = CubicMFD(a1=float(a1), a2=float(a2), a3=float(a3))
    peaks = mfd.stationary_points()
    if not peaks or peaks[0] > float(np.max(n)):
        raise ValueError(message)
    return mfd


def fit_trapezoid(n: np.ndarray, g: np.ndarray) -> TrapezoidMFD:
    """Nonlinear least squares of the smoothed trapezoid (scipy least_squares, bounded)."""
    n_top = float(np.max(n))
    g_top = float(np.max(g))
    low_n = n < np.quantile(n, 0.2)
    v0 = float(np.median(g[low_n] / np.maximum(n[low_n], 1e-9))) if low_n.any() else g_top / max(n_top, 1.0)

    def model(p: np.ndarray, x: np.ndarray) -> np.ndarray:
        v, cap, jam, w = p
        s = 0.02 * cap

        def smin(a, b):
            return 0.5 * (a + b - np.sqrt((a - b) ** 2 + s * s))

        return np.maximum(smin(smin(v * x, cap), w * (jam - x)), 0.0)

    lower = np.array([1e-6, 1.0, n_top * 0.5, 1e-6])
    upper = np.array([1e4, 10 * g_top + 1.0, 20 * n_top + 1.0, 1e4])
    best = None
    # multi-start: the plateau makes the problem non-convex
    for cap0 in (np.quantile(g, 0.9), np.quantile(g, 0.97)):
        for jam_factor in (1.05, 1.5, 3.0):
            jam0 = jam_factor * n_top
            for w_frac in (0.5, 1.0):
                w0 = w_frac * cap0 / max(jam0 - cap0 / max(v0, 1e-9), 1.0)
                x0 = np.clip(np.array([v0, cap0, jam0, w0]), lower * 1.0001, upper * 0.9999)
                res = least_squares(lambda p: model(p, n) - g, x0, bounds=(lower, upper), x_scale="jac")
                if best is None or res.cost < best.cost:
                    best = res
    res = best
    v, cap, jam, w = (float(p) for p in res.x)
    # keep the branches apart (the dataclass refuses overlapping branches)
    cap = min(cap, 0.999 * jam / (1.0 / v + 1.0 / w))
    return TrapezoidMFD(
        free_flow_slope_per_h=v,
        capacity=cap,
        jam_accumulation_veh=jam,
        congested_slope_per_h=w,
        smoothing_veh_h=0.02 * cap,
    )


def fit_piecewise(n: np.ndarray, g: np.ndarray, n_knots: int = 6) -> PiecewiseLinearMFD:
    """Continuous piecewise-linear G through the origin with knots at accumulation quantiles."""
    inner = np.unique(np.quantile(n[n > 0], np.linspace(0, 1, n_knots + 1)[1:]))
    knots = np.concatenate([[0.0], inner])
    # hat-function basis: G(N) = sum_k g_k phi_k(N), g_0 = 0
    basis = np.column_stack([np.interp(n, knots, np.eye(len(knots))[k]) for k in range(1, len(knots))])
    coef, *_ = np.linalg.lstsq(basis, g, rcond=None)
    return PiecewiseLinearMFD(tuple(float(k) for k in knots), (0.0, *(max(float(c), 0.0) for c in coef)))


FORMS = {"cubic": fit_cubic, "trapezoid": fit_trapezoid, "piecewise": fit_piecewise}


def _rmse(mfd: MFD, n: np.ndarray, g: np.ndarray) -> float:
    return float(np.sqrt(np.mean((mfd.trip_completion_veh_h(n) - g) ** 2)))


def fit_all(
    samples: MFDSamples, heldout_groups: Sequence[object], forms: Sequence[str] = tuple(FORMS)
) -> list[FitResult]:
    """Fit every form on the groups not held out; score each on the held-out groups."""
    held = np.isin(samples.group, np.asarray(list(heldout_groups), dtype=samples.group.dtype))
    if not held.any() or held.all():
        raise ValueError("held-out groups must leave samples both to fit and to test")
    train, test = samples.select(~held), samples.select(held)
    results = []
    for form in forms:
        if form not in FORMS:
            raise ValueError(f"unknown MFD form {form!r}; allowed: {sorted(FORMS)}")
        try:
            mfd = FORMS[form](train.accumulation_veh, train.completion_veh_h)
        except ValueError:
            continue
        fitted = mfd.trip_completion_veh_h(train.accumulation_veh)
        ss_res = float(np.sum((fitted - train.completion_veh_h) ** 2))
        ss_tot = float(np.sum((train.completion_veh_h - train.completion_veh_h.mean()) ** 2))
        results.append(
            FitResult(
                form=form,
                mfd=mfd,
                r2=1.0 - ss_res / ss_tot if ss_tot > 0 else math.nan,
                rmse_veh_h=math.sqrt(ss_res / len(fitted)),
                heldout_rmse_veh_h=_rmse(mfd, test.accumulation_veh, test.completion_veh_h),
                critical_accumulation_veh=float(mfd.critical_accumulation_veh),
                capacity_veh_h=float(mfd.capacity_veh_h),
            )
        )
    if not results:
        raise ValueError("no MFD form could be fitted to the samples")
    return results


def choose_model(results: Sequence[FitResult]) -> FitResult:
    """The form with the lowest held-out RMSE."""
    return min(results, key=lambda r: r.heldout_rmse_veh_h)
