"""The macro plant's builders, as the registry names them (:mod:`perimeter_dual.core.registry`),
and the one place a calibration becomes a region model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from macro.calibration_file import CALIBRATION_NAMES, ResolvedCalibration, SiteTrips, resolve
from macro.ntm import RegionModel
from macro.plant import BatchMacroPlant, MacroPlant
from macro.site_plant import SiteBatchMacroPlant, SiteMacroPlant
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import Scenario

__all__ = [
    "CalibrationLike",
    "build_batch_macro_plant",
    "build_macro_plant",
    "region_model_for",
    "resolve_calibration",
]

#: What a builder takes as a calibration: a name ("default", "shipped", "placeholder"), a file,
#: a resolved calibration, a region model itself (calibration's candidates under fit), or None
#: for the default.
CalibrationLike = str | Path | ResolvedCalibration | RegionModel | None


def resolve_calibration(
    calibration: str | Path | ResolvedCalibration | None, scenario: Scenario
) -> ResolvedCalibration:
    """A calibration name resolved once into its region model and content hash (see
    :func:`macro.calibration_file.resolve`; None: the default, the shipped calibration where it
    fits the scenario's network). An already resolved calibration is returned as it is."""
    if isinstance(calibration, ResolvedCalibration):
        return calibration
    if isinstance(scenario.site, ImportedSite) and (calibration is None or str(calibration) in CALIBRATION_NAMES):
        raise ValueError(
            f"the imported site {scenario.site.name!r} needs its own calibration file (--calibration FILE, made by "
            f"`perimeter-dual calibrate --site {scenario.site.directory}`); {calibration or 'default'!r} names the "
            "study grid's"
        )
    return resolve(calibration, scenario)


def region_model_for(scenario: Scenario, calibration: CalibrationLike) -> RegionModel:
    """The macro region model of a calibration (see :func:`resolve_calibration`); a region model
    is its own."""
    if isinstance(calibration, RegionModel):
        return calibration
    return resolve_calibration(calibration, scenario).model


def build_macro_plant(
    scenario: Scenario, *, calibration: CalibrationLike = None, options: dict[str, Any] | None = None
) -> MacroPlant:
    """The macro plant on ``calibration``'s region model (takes no options)."""
    if options:
        raise ValueError(f"plant 'macro' takes no plant options; got {sorted(options)}")
    if isinstance(scenario.site, ImportedSite):
        model, trips = _site_calibration(scenario, calibration)
        return SiteMacroPlant(scenario, model, trips.table, trips.outside)
    return MacroPlant(scenario, region_model_for(scenario, calibration))


def build_batch_macro_plant(scenario: Scenario, calibration: CalibrationLike = None) -> BatchMacroPlant:
    """An empty batched macro plant with ``calibration``'s region model."""
    if isinstance(scenario.site, ImportedSite):
        model, trips = _site_calibration(scenario, calibration)
        return SiteBatchMacroPlant(scenario, model, trips.table, trips.outside)
    return BatchMacroPlant(scenario, region_model_for(scenario, calibration))


def _site_calibration(scenario: Scenario, calibration: CalibrationLike) -> tuple[RegionModel, SiteTrips]:
    """An imported site's region model and trips: a region model alone is not enough there."""
    if isinstance(calibration, RegionModel):
        raise ValueError(
            "the macro plant of an imported site needs its calibration (its trip table), not a region model"
        )
    resolved = resolve_calibration(calibration, scenario)
    if resolved.site_trips is None:
        raise ValueError(f"calibration {resolved.name} holds no trip table of site {scenario.site.name!r}")
    return resolved.model, resolved.site_trips
