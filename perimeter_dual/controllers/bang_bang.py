"""Greedy bang-bang gating, the simplest model-based baseline: all open below a threshold, all shut above."""

from __future__ import annotations

import math

import numpy as np

from macro.ntm import RegionModel, default_region_model
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation

__all__ = ["BangBangController"]


class BangBangController:
    """Greedy bang-bang gating: the upper rate bound while N is below a threshold, the lower above.

    ``threshold_veh``: the accumulation at which the meters switch [veh] (None = the model's
    critical accumulation, the MFD's peak). ``model``: where that default comes from.
    """

    name = "bang-bang"

    def __init__(self, *, threshold_veh: float | None = None, model: RegionModel | None = None):
        if threshold_veh is not None and not (
            isinstance(threshold_veh, (int, float)) and math.isfinite(threshold_veh) and threshold_veh > 0
        ):
            raise ValueError(f"BangBangController.threshold_veh must be a finite number > 0 veh; got {threshold_veh!r}")
        if threshold_veh is None:
            threshold_veh = (model if model is not None else default_region_model()).critical_accumulation_veh
        self.threshold_veh = float(threshold_veh)

    def reset(self, scenario: Scenario) -> None:
        self.scenario = scenario

    def act(self, observation: Observation) -> np.ndarray:
        s = self.scenario
        n = np.asarray(observation.accumulation_veh, dtype=float)
        low, high = s.rate_bounds_veh_h()  # each gate's own (equal on the grid)
        return np.where((n < self.threshold_veh)[..., None], high, low)
