"""Fitting MFD forms to samples of (accumulation, trip completion) and choosing one by held-out error.

Samples come in groups (one group per loading run = one seed and demand scale), so the model
is chosen by its error on groups not used for fitting, never on the points it was fitted to.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from macro.mfd import MFD, CubicMFD, PiecewiseLinearMFD, TrapezoidMFD

__all__ = [
    "FORMS",
    "FitResult",
    "MFDSamples",
    "choose_model",
    "fit_all",
    "fit_cubic",
    "fit_piecewise",
    "fit_trapezoid",
    "forms_table_lines",
]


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
        """Average trip length [km]: production over completion, on samples with valid production.

        NaN when no sample has a positive, finite production (the plant did not measure it).
        """
        ok = np.isfinite(self.production_veh_km_h) & (self.production_veh_km_h > 0)
        total_g = float(np.sum(self.completion_veh_h[ok]))
        return float(np.sum(self.production_veh_km_h[ok]) / total_g) if total_g > 0 else math.nan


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


def _robust_fit(make, x0: np.ndarray, n: np.ndarray, g: np.ndarray, lower, upper) -> np.ndarray:
    """Least squares of an MFD family ``make(params)``; invalid parameter sets cost a large residual."""
    scale = max(float(np.max(np.abs(g))), 1.0)

    def residual(p: np.ndarray) -> np.ndarray:
        try:
            return (make(p).trip_completion_veh_h(n) - g) / scale
        except ValueError:
            return np.full(n.shape, 10.0)

    x0 = np.clip(x0, np.asarray(lower) + 1e-12, np.asarray(upper) - 1e-12)
    return least_squares(residual, x0, bounds=(lower, upper), x_scale="jac").x


def fit_cubic(n: np.ndarray, g: np.ndarray) -> CubicMFD:
    """G = max(a1 N + a2 N^2 + a3 N^3, min(floor, a1 N)): a cubic through the origin with a floor.

    Starts from the linear least-squares cubic of the samples up to where G falls to its lower
    plateau, then refines all four parameters (floor included) by nonlinear least squares.
    """
    message = "the samples do not show a rising then falling MFD (no congested branch reached?)"
    g_peak = float(np.quantile(g, 0.98))
    n_peak = float(np.median(n[g >= 0.95 * g_peak])) if np.any(g >= 0.95 * g_peak) else float(np.max(n))
    floor0 = float(np.quantile(g[n > n_peak], 0.1)) if np.count_nonzero(n > n_peak) >= 3 else 0.0
    head = (n <= n_peak) | (g > floor0 * 1.05)
    scale = max(float(np.max(n[head])), 1.0)
    x = n[head] / scale
    coef, *_ = np.linalg.lstsq(np.column_stack([x, x**2, x**3]), g[head], rcond=None)
    a1, a2, a3 = coef[0] / scale, coef[1] / scale**2, coef[2] / scale**3
    if a1 <= 0 or (a2 >= 0 and a3 >= 0):
        raise ValueError(message)

    def make(p: np.ndarray) -> CubicMFD:
        return CubicMFD(
            a1=float(p[0]) / scale, a2=float(p[1]) / scale**2, a3=float(p[2]) / scale**3, floor_veh_h=float(p[3])
        )

    x0 = np.array([a1 * scale, a2 * scale**2, a3 * scale**3, max(floor0, 0.0)])
    big = 100 * g_peak + 1.0
    p = _robust_fit(make, x0, n, g, [1e-9, -big, -big, 0.0], [big, big, big, g_peak])
    try:
        mfd = make(p)
    except ValueError:
        raise ValueError(message) from None
    peaks = mfd.stationary_points()
    if not peaks or peaks[0] > float(np.max(n)):
        raise ValueError(message)
    return mfd


def fit_trapezoid(n: np.ndarray, g: np.ndarray) -> TrapezoidMFD:
    """Nonlinear least squares of the smoothed trapezoid with a floor (bounded, multi-start)."""
    n_top = float(np.max(n))
    g_top = float(np.max(g))
    low_n = n < np.quantile(n, 0.2)
    v0 = float(np.median(g[low_n] / np.maximum(n[low_n], 1e-9))) if low_n.any() else g_top / max(n_top, 1.0)

    def make(p: np.ndarray) -> TrapezoidMFD:
        v, cap, jam, w, floor = (float(x) for x in p)
        return TrapezoidMFD(
            free_flow_slope_per_h=v,
            capacity=cap,
            jam_accumulation_veh=jam,
            congested_slope_per_h=w,
            smoothing_veh_h=0.02 * cap,
            floor_veh_h=min(floor, 0.99 * cap),
        )

    lower = [1e-6, 1.0, n_top * 0.5, 1e-6, 0.0]
    upper = [1e4, 10 * g_top + 1.0, 20 * n_top + 1.0, 1e4, g_top]
    best, best_cost = None, np.inf
    # multi-start: the plateau makes the problem non-convex
    for cap0 in (np.quantile(g, 0.9), np.quantile(g, 0.97)):
        for jam_factor in (1.05, 1.5, 3.0):
            jam0 = jam_factor * n_top
            for w_frac in (0.5, 1.0):
                w0 = w_frac * cap0 / max(jam0 - cap0 / max(v0, 1e-9), 1.0)
                for floor0 in (0.0, float(np.quantile(g[n > np.median(n)], 0.1)) if np.any(n > np.median(n)) else 0.0):
                    p = _robust_fit(make, np.array([v0, cap0, jam0, w0, floor0]), n, g, lower, upper)
                    try:
                        cost = float(np.sum((make(p).trip_completion_veh_h(n) - g) ** 2))
                    except ValueError:
                        continue
                    if cost < best_cost:
                        best, best_cost = p, cost
    if best is None:
        raise ValueError("the smoothed trapezoid could not be fitted to the samples")
    return make(best)


def fit_piecewise(n: np.ndarray, g: np.ndarray, n_knots: int = 10) -> PiecewiseLinearMFD:
    """Continuous piecewise-linear G through the origin with knots evenly spaced in N."""
    top = float(np.max(n))
    knots = np.linspace(0.0, top, n_knots + 1)
    # keep only knots with samples around them, so every segment is identified
    counts = np.histogram(n, bins=knots)[0]
    knots = np.concatenate([[0.0], knots[1:][counts > 0]])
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


def forms_table_lines(fit: dict[str, Any]) -> list[str]:
    """A calibration fit's MFD forms as Markdown table lines (``fit["forms"]``, each a
    :meth:`FitResult.to_dict`), the chosen one (``fit["chosen_form"]``) marked."""
    lines = [
        "| form | R2 | RMSE [veh/h] | held-out RMSE [veh/h] | N_crit [veh] | capacity [veh/h] |",
        "|---|---|---|---|---|---|",
    ]
    for f in fit["forms"]:
        chosen = " (chosen)" if f["form"] == fit["chosen_form"] else ""
        lines.append(
            f"| {f['form']}{chosen} | {f['r2']:.3f} | {f['rmse_veh_h']:.0f} | {f['heldout_rmse_veh_h']:.0f} "
            f"| {f['critical_accumulation_veh']:.0f} | {f['capacity_veh_h']:.0f} |"
        )
    return lines
