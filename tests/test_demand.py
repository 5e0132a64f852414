from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perimeter_dual.core import (
    ENDOGENOUS,
    EXOGENOUS,
    OD_CLASSES,
    DemandProfile,
    Scenario,
    interval_weights,
    sample_trips,
)


def test_weights_of_the_study():
    np.testing.assert_allclose(interval_weights(9, 2.0), [1, 2, 4, 8, 16, 8, 4, 2, 1])
    np.testing.assert_allclose(interval_weights(9, 1.0), np.ones(9))


@settings(max_examples=40, deadline=None)
@given(scale=st.floats(0.1, 3.0), r=st.floats(0.5, 4.0))
def test_profile_totals_and_integrals(scale, r):
    s = Scenario(demand_scale=scale, peakedness=r)
    p = DemandProfile(s)
    end = p.cumulative(s.demand_duration_s)
    assert end[OD_CLASSES.index("22")] == pytest.approx(11000 * scale)
    assert end[OD_CLASSES.index("12")] == pytest.approx(6000 * scale)
    assert end[OD_CLASSES.index("11")] == 0 and end[OD_CLASSES.index("21")] == 0
    # future demand is the integral of the rates over the next cycle
    t = np.linspace(0, s.demand_duration_s, 37)
    grid = np.linspace(0, s.control_cycle_s, 2001)
    for ti in t[::6]:
        integral = np.trapezoid(p.rates(ti + grid), ti + grid, axis=0)
        np.testing.assert_allclose(p.future_demand(ti), integral, rtol=2e-3, atol=0.05)


def test_rates_vanish_outside_profile():
    p = DemandProfile(Scenario())
    assert np.all(p.rates(-1.0) == 0)
    assert np.all(p.rates(8100.0) == 0)
    assert np.all(p.future_demand(9000.0) == 0)


def test_sampled_trips_follow_the_profile_and_vary_by_seed():
    s = Scenario(demand_scale=1.0)
    totals = []
    for seed in range(1, 6):
        trips = sample_trips(s, seed)
        totals.append(len(trips))
        assert np.all(np.diff(trips.depart_s) >= 0)
        assert trips.depart_s.min() >= 0 and trips.depart_s.max() < s.demand_duration_s
        exo = trips.kind == EXOGENOUS
        assert np.all(trips.origin[exo] < s.site.n_feeders)
        endo = trips.kind == ENDOGENOUS
        assert np.all(trips.origin[endo] != trips.destination[endo])
        assert np.all(trips.destination < s.site.n_inner_od_points)
        assert abs(trips.n_exogenous - 6000) < 4 * np.sqrt(6000)
        assert abs(trips.n_endogenous - 11000) < 4 * np.sqrt(11000)
    assert len(set(totals)) > 1
    assert (max(totals) - min(totals)) / 17000 < 0.04


def test_trip_sampling_is_seeded_by_scenario_and_seed():
    s = Scenario()
    a, b = sample_trips(s, 7), sample_trips(s, 7)
    np.testing.assert_array_equal(a.depart_s, b.depart_s)
    np.testing.assert_array_equal(a.destination, b.destination)
    c = sample_trips(s.replace(peakedness=2.5), 7)
    assert len(c) != len(a) or not np.array_equal(c.depart_s, a.depart_s)
    with pytest.raises(ValueError, match="seed"):
        sample_trips(s, -1)


def test_counts_per_bin_conserve_trips():
    s = Scenario(demand_scale=0.3)
    trips = sample_trips(s, 3)
    endo, exo = trips.counts_per_bin(12.0, 1500, s.site.n_feeders)
    assert endo.sum() == trips.n_endogenous
    assert exo.sum() == trips.n_exogenous
    assert exo.shape == (1500, s.site.n_feeders)
