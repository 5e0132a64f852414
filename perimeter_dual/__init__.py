"""perimeter-dual: perimeter control of a protected urban region at two fidelity levels."""

from perimeter_dual.core import DEFAULT_SCENARIO, Controller, Observation, Plant, Scenario

__version__ = "0.1.0"

__all__ = ["DEFAULT_SCENARIO", "Controller", "Observation", "Plant", "Scenario", "__version__"]
