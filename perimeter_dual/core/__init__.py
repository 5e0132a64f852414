"""The shared core: scenario, demand, observation, the Plant and Controller protocols and their checker."""

from perimeter_dual.core.checker import PlantContractError, check_plant
from perimeter_dual.core.demand import (
    ENDOGENOUS,
    EXOGENOUS,
    OD_CLASSES,
    DemandProfile,
    Trips,
    interval_weights,
    replication_rng,
    sample_trips,
)
from perimeter_dual.core.scenario import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.types import (
    Controller,
    EpisodeStatus,
    Observation,
    Plant,
    PlantSummary,
    validate_action,
)

__all__ = [
    "DEFAULT_SCENARIO",
    "ENDOGENOUS",
    "EXOGENOUS",
    "OD_CLASSES",
    "Controller",
    "DemandProfile",
    "EpisodeStatus",
    "Observation",
    "Plant",
    "PlantContractError",
    "PlantSummary",
    "Scenario",
    "Trips",
    "check_plant",
    "interval_weights",
    "replication_rng",
    "sample_trips",
    "validate_action",
]
