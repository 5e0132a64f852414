"""perimeter-dual: perimeter control of a protected urban region at two fidelity levels."""

from perimeter_dual.core import DEFAULT_SCENARIO, Controller, Observation, Plant, Scenario

#: Bumped with every change to what a stored result means; stored runs are keyed by it.
__version__ = "0.2.0"

__all__ = ["DEFAULT_SCENARIO", "Controller", "Observation", "Plant", "Scenario", "__version__"]
