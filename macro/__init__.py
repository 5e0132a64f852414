"""The macroscopic plant: MFD forms, the NTM transition (numpy and CasADi) and the batched plant."""

from macro.mfd import GEROLIMINIS_2013, MFD, CubicMFD, PiecewiseLinearMFD, TrapezoidMFD, mfd_from_dict
from macro.ntm import NTMStep, RegionModel, default_region_model, ntm_substep
from macro.ops import NUMPY_OPS, ArrayOps, casadi_ops
from macro.plant import BatchMacroPlant, MacroOptions, MacroPlant

__all__ = [
    "GEROLIMINIS_2013",
    "MFD",
    "NUMPY_OPS",
    "ArrayOps",
    "BatchMacroPlant",
    "CubicMFD",
    "MacroOptions",
    "MacroPlant",
    "NTMStep",
    "PiecewiseLinearMFD",
    "RegionModel",
    "TrapezoidMFD",
    "casadi_ops",
    "default_region_model",
    "mfd_from_dict",
    "ntm_substep",
]
