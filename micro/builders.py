"""The SUMO plants' builders, as the registry names them (:mod:`perimeter_dual.core.registry`)."""

from __future__ import annotations

from typing import Any

from micro.episode import MicroOptions
from micro.meso import MesoParameters
from micro.plant import MicroPlant
from micro.site_plant import SiteMicroPlant
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import Scenario

__all__ = ["build_meso_plant", "build_micro_plant"]


def _no_calibration(plant: str, calibration: Any) -> None:
    if calibration is not None:
        raise ValueError(
            f"plant {plant!r} takes no calibration (it is SUMO itself); a calibration is for the macro model, "
            f"the MPC and PI's set-point; got {calibration!r}"
        )


def build_micro_plant(
    scenario: Scenario, *, calibration: Any = None, options: dict[str, Any] | None = None
) -> MicroPlant | SiteMicroPlant:
    """SUMO, microscopic (takes no options; on an imported site, :class:`SiteMicroPlant`). Nothing
    starts until ``reset``."""
    _no_calibration("micro", calibration)
    if options:
        raise ValueError(f"plant 'micro' takes no plant options; got {sorted(options)}")
    if isinstance(scenario.site, ImportedSite):
        return SiteMicroPlant(scenario)
    return MicroPlant(scenario, mode="micro")


def build_meso_plant(
    scenario: Scenario, *, calibration: Any = None, options: dict[str, Any] | None = None
) -> MicroPlant:
    """SUMO's mesoscopic mode; ``options`` ``{"meso": MesoParameters fields}`` (none: the shipped
    meso calibration). Nothing starts until ``reset``."""
    _no_calibration("meso", calibration)
    if isinstance(scenario.site, ImportedSite):
        raise ValueError(
            f"plant 'meso' does not run on the imported site {scenario.site.name!r} yet: its meso parameters were "
            "calibrated on the study grid; use plant 'micro'"
        )
    options = dict(options or {})
    unknown = sorted(set(options) - {"meso"})
    if unknown:
        raise ValueError(f"plant 'meso' takes only the plant option 'meso'; got {unknown}")
    meso = options.get("meso")
    parameters = None if meso is None else MesoParameters.from_dict(meso, where="plant_options.meso")
    return MicroPlant(scenario, mode="meso", options=MicroOptions(meso=parameters))
