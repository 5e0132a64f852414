from __future__ import annotations

import json

import numpy as np
import pytest

from macro import (
    GEROLIMINIS_2013,
    CubicMFD,
    PiecewiseLinearMFD,
    RegionModel,
    TrapezoidMFD,
    default_region_model,
    mfd_from_dict,
)
from macro.calibration_file import load_region_model, write_calibration
from perimeter_dual.core import Scenario
from perimeter_dual.core.site import GridSite


def test_geroliminis_cubic_numbers():
    assert GEROLIMINIS_2013.critical_accumulation_veh == pytest.approx(3392, rel=2e-3)
    assert GEROLIMINIS_2013.capacity_veh_h == pytest.approx(22690, rel=2e-3)


def test_default_model_is_the_rescaled_cubic():
    m = default_region_model()
    assert m.critical_accumulation_veh == pytest.approx(1200.0)
    assert m.mfd.capacity_veh_h == pytest.approx(11250.0)
    n = np.linspace(0, 6000, 601)
    g = m.trip_completion_veh_h(n)
    assert g[0] == 0 and np.all(g >= 0)
    assert np.all(g[n > 2 * 1200] >= 11250 / 3 - 1e-6)
    # non-increasing past critical
    assert np.all(np.diff(g[n >= 1200]) <= 1e-9)


@pytest.mark.parametrize(
    "mfd",
    [
        CubicMFD(a1=20.0, a2=-0.01, a3=1e-6, floor_veh_h=1000.0),
        TrapezoidMFD(
            free_flow_slope_per_h=12.0, capacity=12000.0, jam_accumulation_veh=5000.0, congested_slope_per_h=4.0
        ),
        PiecewiseLinearMFD((0.0, 1000.0, 2000.0, 4000.0), (0.0, 12000.0, 10000.0, 3000.0)),
    ],
)
def test_mfd_forms_round_trip_and_shape(mfd):
    again = mfd_from_dict(json.loads(json.dumps(mfd.to_dict())))
    assert again == mfd
    n = np.linspace(0, 4000, 401)
    g = mfd.trip_completion_veh_h(n)
    assert np.all(np.isfinite(g)) and np.all(g >= 0)
    assert g[0] == pytest.approx(0.0, abs=1e-6)
    n_c = mfd.critical_accumulation_veh
    assert 0 < n_c < 4000
    assert mfd.capacity_veh_h == pytest.approx(g.max(), rel=0.02)
    # the calibration's level factor scales G and keeps the shape
    lower = mfd.completion_scaled(0.9)
    np.testing.assert_allclose(lower.trip_completion_veh_h(n), 0.9 * g, rtol=1e-9, atol=1e-6)
    assert lower.critical_accumulation_veh == pytest.approx(n_c)
    with pytest.raises(ValueError, match="factor"):
        mfd.completion_scaled(0.0)


def test_bad_mfd_parameters():
    with pytest.raises(ValueError, match="form"):
        mfd_from_dict({"form": "quartic"})
    with pytest.raises(ValueError, match="unknown field"):
        mfd_from_dict({"form": "cubic", "a1": 1.0, "a2": -1.0, "a3": 0.0, "b": 2})
    with pytest.raises(ValueError, match="a1"):
        CubicMFD(a1=-1.0, a2=-0.01, a3=0.0)
    with pytest.raises(ValueError, match="overlap"):
        TrapezoidMFD(
            free_flow_slope_per_h=1.0, capacity=12000.0, jam_accumulation_veh=5000.0, congested_slope_per_h=4.0
        )
    with pytest.raises(ValueError, match="receiving_onset_veh"):
        RegionModel(CubicMFD(20, -0.01, 1e-6), 1.0, 1000.0, 2000.0, 900.0)


def test_calibration_file_round_trip_and_refusals(tmp_path):
    s = Scenario()
    m = default_region_model()
    path = write_calibration(tmp_path / "cal.json", s, m, fit={"r2": 0.9}, versions={"x": "1"})
    assert load_region_model(path, s.replace(demand_scale=1.2)) == m
    with pytest.raises(ValueError, match="fitted on network"):
        load_region_model(path, Scenario(site=GridSite(grid_blocks=3)))
    text = path.read_text()
    (tmp_path / "trunc.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match="not valid JSON"):
        load_region_model(tmp_path / "trunc.json", s)
    doc = json.loads(text)
    doc["region_model"]["trip_length_km"] = -1
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="trip_length_km"):
        load_region_model(tmp_path / "bad.json", s)
    doc = json.loads(text)
    doc["format_version"] = 99
    (tmp_path / "v.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="format_version"):
        load_region_model(tmp_path / "v.json", s)
    with pytest.raises(ValueError, match="cannot be read"):
        load_region_model(tmp_path / "missing.json", s)


def test_the_shipped_calibration_fits_the_default_network():
    from macro.calibration_file import SHIPPED_CALIBRATION, read_calibration

    doc = read_calibration("shipped")
    assert doc["network_fingerprint"] == Scenario().site.fingerprint()
    assert "micro" in doc["region_model"]["provenance"]
    model = load_region_model(SHIPPED_CALIBRATION, Scenario())
    fit = doc["fit"]
    assert {f["form"] for f in fit["forms"]} == {"cubic", "trapezoid", "piecewise"}
    chosen = next(f for f in fit["forms"] if f["form"] == fit["chosen_form"])
    assert chosen["heldout_rmse_veh_h"] == min(f["heldout_rmse_veh_h"] for f in fit["forms"])
    # the calibrated peak lies where SUMO's production peaks, within a fifth
    assert model.critical_accumulation_veh == pytest.approx(fit["peak_production_accumulation_veh"], rel=0.2)
