from __future__ import annotations

import numpy as np
import pytest

from calibration.fit import MFDSamples, choose_model, fit_all, fit_cubic, fit_piecewise, fit_trapezoid
from macro import CubicMFD, TrapezoidMFD, default_region_model


def _samples(mfd, seed, n_max=3000.0, noise=0.03, groups=6, per_group=120):
    rng = np.random.default_rng(seed)
    n = rng.uniform(0, n_max, size=groups * per_group)
    g = mfd.trip_completion_veh_h(n) * (1 + noise * rng.standard_normal(n.size))
    group = np.repeat(np.arange(groups), per_group)
    return MFDSamples(n, g, 0.8 * g, group)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_cubic_fit_recovers_the_critical_accumulation(seed):
    truth = default_region_model().mfd
    truth = CubicMFD(truth.a1, truth.a2, truth.a3)  # no floor: exactly a cubic
    s = _samples(truth, seed, n_max=2400.0)
    fitted = fit_cubic(s.accumulation_veh, s.completion_veh_h)
    assert fitted.critical_accumulation_veh == pytest.approx(truth.critical_accumulation_veh, rel=0.02)
    assert fitted.capacity_veh_h == pytest.approx(truth.capacity_veh_h, rel=0.02)


@pytest.mark.parametrize("seed", [1, 2])
def test_trapezoid_fit_recovers_its_parameters(seed):
    truth = TrapezoidMFD(
        free_flow_slope_per_h=12.0,
        capacity=13000.0,
        jam_accumulation_veh=5000.0,
        congested_slope_per_h=4.0,
        smoothing_veh_h=260.0,
    )
    s = _samples(truth, seed, n_max=4800.0)
    fitted = fit_trapezoid(s.accumulation_veh, s.completion_veh_h)
    assert fitted.critical_accumulation_veh == pytest.approx(truth.critical_accumulation_veh, rel=0.02)
    assert fitted.capacity == pytest.approx(truth.capacity, rel=0.02)
    assert fitted.jam_accumulation_veh == pytest.approx(truth.jam_accumulation_veh, rel=0.05)


def test_model_choice_by_heldout_error_prefers_the_true_form():
    truth = TrapezoidMFD(
        free_flow_slope_per_h=12.0,
        capacity=13000.0,
        jam_accumulation_veh=5000.0,
        congested_slope_per_h=4.0,
        smoothing_veh_h=100.0,
    )
    s = _samples(truth, 5, n_max=4800.0, noise=0.02)
    results = fit_all(s, heldout_groups=[4, 5])
    assert {r.form for r in results} == {"cubic", "trapezoid", "piecewise"}
    best = choose_model(results)
    assert best.form in ("trapezoid", "piecewise")
    cubic = next(r for r in results if r.form == "cubic")
    assert best.heldout_rmse_veh_h < cubic.heldout_rmse_veh_h
    assert all(0 < r.r2 <= 1 for r in results)


def test_piecewise_fit_and_bad_samples():
    truth = default_region_model().mfd
    s = _samples(truth, 7)
    pw = fit_piecewise(s.accumulation_veh, s.completion_veh_h)
    assert pw.critical_accumulation_veh == pytest.approx(truth.critical_accumulation_veh, rel=0.25)
    with pytest.raises(ValueError, match="at least 8"):
        MFDSamples(np.ones(3), np.ones(3), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="held-out"):
        fit_all(s, heldout_groups=[99])
    with pytest.raises(ValueError, match="congested branch"):
        fit_cubic(np.linspace(1, 100, 50), np.linspace(1, 100, 50) * 10)
