from __future__ import annotations

import dataclasses
import math

import pytest

from perimeter_dual.core import Scenario
from perimeter_dual.core.site import GridSite


def test_default_scenario_is_the_study_testbed():
    s = Scenario()
    assert s.site.intersections_per_side == 6
    assert s.site.n_feeders == 24
    assert s.site.n_inner_links == 120
    assert s.site.inner_link_length_km == pytest.approx(20.4)
    assert s.total_trips == pytest.approx(0.8 * 17000)  # the SUMO testbed's recovering demand
    assert s.replace(demand_scale=1.0).total_trips == pytest.approx(17000)  # the study's
    assert s.control_cycle_s == 96
    assert s.demand_interval_s == 900


@pytest.mark.parametrize(
    ("field", "value", "needle"),
    [
        ("endogenous_trips", 0, "endogenous_trips"),
        ("exogenous_trips", -5, "exogenous_trips"),
        ("demand_scale", 0.0, "demand_scale"),
        ("peakedness", 0.0, "peakedness"),
        ("peakedness", -1.0, "peakedness"),
        ("min_rate_veh_h", 400.0, "max_rate_veh_h"),
        ("grid_blocks", 0, "grid_blocks"),
        ("grid_blocks", 2.5, "grid_blocks"),
        ("link_length_m", math.nan, "link_length_m"),
        ("episode_cap_s", 100.0, "episode_cap_s"),
        ("control_cycle_s", math.inf, "control_cycle_s"),
    ],
)
def test_bad_scenario_names_the_field(field, value, needle):
    with pytest.raises(ValueError, match=needle):
        Scenario().replace(**{field: value})


def test_unknown_field_is_refused():
    with pytest.raises(ValueError, match="unknown scenario field"):
        Scenario().replace(demand_scal=1.1)
    with pytest.raises(ValueError, match="unknown scenario field"):
        Scenario.from_dict({"bogus": 1})


def test_frozen_and_round_trip():
    s = Scenario(demand_scale=1.1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.demand_scale = 2.0  # type: ignore[misc]
    assert Scenario.from_dict(s.to_dict()) == s
    assert Scenario.from_dict(s.to_dict()).fingerprint() == s.fingerprint()


def test_fingerprints_separate_network_from_demand():
    a, b = Scenario(), Scenario(demand_scale=1.2, peakedness=3.0)
    assert a.fingerprint() != b.fingerprint()
    assert a.site.fingerprint() == b.site.fingerprint()
    assert a.site.fingerprint() != Scenario(site=GridSite(grid_blocks=3)).site.fingerprint()


def test_values_no_demand_profile_holds_are_refused_and_numpy_numbers_taken():
    import numpy as np

    with pytest.raises(ValueError, match="demand_scale must be large enough for one expected trip"):
        Scenario(demand_scale=1e-300)
    with pytest.raises(ValueError, match=r"peakedness must be in \(0, 100\]"):
        Scenario(peakedness=1e300)
    assert Scenario(n_demand_intervals=np.int64(9), demand_scale=np.float64(0.8)) == Scenario()
