"""PPO's state designs: what the actor sees of an observation, each an object the registry names.

A state design is any object with

- ``dimension``: the number of state variables (an int >= 1);
- ``features(observation, scales)``: the variables of one :class:`~perimeter_dual.core.types.Observation`,
  shape ``(dimension,)``, or of a batch (every field with a leading batch axis B), shape
  ``(B, dimension)``, each scaled to [0, 1] by ``scales`` (the training scenario's
  :class:`~perimeter_dual.rl.spaces.ObservationScales`, saved with the policy);
  :func:`~perimeter_dual.rl.spaces.state_vector` clips them to [0, 1], the bounds of the
  observation space;
- optionally ``reads_od_demand``: True where it reads the grid's OD demand profile (n_ij), which an
  imported site has none of (training there refuses it; default False).

One call adds one, and training, the env, the batched VecEnv and the PPO controller read it by name::

    from perimeter_dual.core.registry import register_state_design

    class WithThroughput:
        dimension = 3

        def features(self, observation, scales):  # D_p, D_f and the last cycle's completed trips
            columns = (
                np.asarray(observation.inner_density_veh_km, dtype=float) / scales.inner_density_veh_km,
                np.asarray(observation.feeder_density_veh_km, dtype=float) / scales.feeder_density_veh_km,
                np.asarray(observation.trips_completed_veh, dtype=float) / scales.reward_veh,
            )
            return np.stack(columns, axis=-1)

    register_state_design("3d-throughput", WithThroughput(), summary="[D_p, D_f, completed trips]")
    train(out_dir="runs/throughput", state="3d-throughput")

or ``register_state_design("3d-throughput", "mypackage.states:THROUGHPUT", summary=...)`` (imported
on first use). A design registered in this process reaches the worker processes and Ray actors of a
training and of ``run_specs`` (as registered controllers do), so it must pickle. The study's designs
(Li et al., ITSC 2023, Eqs. 4-6) are :class:`StudyState` objects, read through the same
:func:`state_design`: ``"1d"`` [D_p], ``"2d"`` [D_p, D_f], ``"6d"`` [D_p, D_f, n12, n22, n21, n11]
(their registry entries name no entry point, the registry sitting below this layer:
:data:`BUILTIN_STATE_DESIGNS` holds their objects).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from perimeter_dual.core.demand import OD_CLASSES
from perimeter_dual.core.registry import REGISTRY, check_state_design
from perimeter_dual.core.types import Observation

if TYPE_CHECKING:
    from perimeter_dual.rl.spaces import ObservationScales

__all__ = ["BUILTIN_STATE_DESIGNS", "StateDesign", "StudyState", "state_design", "state_design_names"]

#: Where n12, n22, n21, n11 sit in the OD_CLASSES order of Observation.future_demand_veh.
_FUTURE_DEMAND_ORDER = tuple(OD_CLASSES.index(code) for code in ("12", "22", "21", "11"))


@runtime_checkable
class StateDesign(Protocol):
    """What a state design supplies (see the module docstring)."""

    dimension: int

    def features(self, observation: Observation, scales: ObservationScales) -> Any: ...


@dataclass(frozen=True)
class StudyState:
    """The study's designs: the first ``dimension`` of D_p, D_f, n12, n22, n21, n11 (1, 2 or 6),
    D_p by the jam density of an inner link, D_f by every exogenous trip queued at once, n_ij by
    the profile's largest (see :mod:`perimeter_dual.rl.spaces`)."""

    dimension: int

    def __post_init__(self) -> None:
        if self.dimension not in (1, 2, 6):
            raise ValueError(f"a study state design has 1, 2 or 6 variables; got {self.dimension!r}")

    @property
    def reads_od_demand(self) -> bool:
        return self.dimension == 6

    def features(self, observation: Observation, scales: ObservationScales) -> np.ndarray:
        columns = [np.asarray(observation.inner_density_veh_km, dtype=float) / scales.inner_density_veh_km]
        if self.dimension >= 2:
            columns.append(np.asarray(observation.feeder_density_veh_km, dtype=float) / scales.feeder_density_veh_km)
        if self.dimension == 6:
            demand = np.asarray(observation.future_demand_veh, dtype=float)
            scale = np.asarray(scales.future_demand_veh, dtype=float)
            scaled = np.divide(demand, scale, out=np.zeros_like(demand), where=scale > 0)
            columns.extend(scaled[..., j] for j in _FUTURE_DEMAND_ORDER)
        return np.stack(columns, axis=-1)


#: The objects of the registry's built-in state designs.
BUILTIN_STATE_DESIGNS: dict[str, StudyState] = {"1d": StudyState(1), "2d": StudyState(2), "6d": StudyState(6)}


def state_design_names() -> tuple[str, ...]:
    """Every state design the registry holds now (the study's, then those registered)."""
    return REGISTRY.names("state")


def state_design(name: str) -> StateDesign:
    """The state design registered as ``name``; an unknown name, or an object that lacks what a
    design supplies, is refused with one line."""
    if not isinstance(name, str) or name not in REGISTRY.names("state"):
        raise ValueError(f"state design must be one of {', '.join(REGISTRY.names('state'))}; got {name!r}")
    entry = REGISTRY.entry("state", name)
    design = BUILTIN_STATE_DESIGNS[name] if entry.entry_point is None else entry.load()
    check_state_design(name, design)
    return design
