"""Domain randomisation for macro training: each episode draws its own region model and demand.

A policy trained on one calibrated region model meets, on SUMO, states that model never
produces. Training across the calibration's ensemble (region models refitted on bootstrap
resamples of the fitting seeds, :mod:`calibration.ensemble`) and across demand levels exposes
it to the spread the calibration cannot pin down. Draws come from the batched VecEnv's own
generator, so a run is reproducible and resumes exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from perimeter_dual.core.scenario import Scenario

__all__ = ["DEMAND_FACTOR_RANGE", "PEAKEDNESS_RANGE", "RANDOMISE", "Randomisation"]

#: What ``train --randomise`` draws per episode: nothing, an ensemble member, a demand, or both.
RANDOMISE = ("none", "calibration", "demand", "both")
#: The demand drawn per episode: a factor of the scenario's demand scale and a peakedness, both
#: uniform over the study's generalisation ranges (demand factor 0.8..1.2, peakedness 1..3).
DEMAND_FACTOR_RANGE = (0.8, 1.2)
PEAKEDNESS_RANGE = (1.0, 3.0)


@dataclass(frozen=True)
class Randomisation:
    """What each training episode draws (``kind``, one of :data:`RANDOMISE`): for "calibration"
    and "both" one of ``models`` (the calibration's ensemble) uniformly, for "demand" and "both"
    a demand factor and a peakedness uniformly over their ranges."""

    kind: str = "none"
    models: tuple[Any, ...] = ()
    demand_factor_range: tuple[float, float] = DEMAND_FACTOR_RANGE
    peakedness_range: tuple[float, float] = PEAKEDNESS_RANGE

    def __post_init__(self) -> None:
        if self.kind not in RANDOMISE:
            raise ValueError(f"randomise must be one of {', '.join(RANDOMISE)}; got {self.kind!r}")
        if self.draws_models and not self.models:
            raise ValueError(f"randomise {self.kind!r} draws ensemble members: the calibration holds none")
        for name in ("demand_factor_range", "peakedness_range"):
            low, high = getattr(self, name)
            if not (0 < low <= high):
                raise ValueError(f"Randomisation.{name} must be (low, high) with 0 < low <= high; got {(low, high)}")

    @property
    def draws_models(self) -> bool:
        return self.kind in ("calibration", "both")

    @property
    def draws_demand(self) -> bool:
        return self.kind in ("demand", "both")

    def draw(self, rng: np.random.Generator, n: int, scenario: Scenario) -> list[Any] | None:
        """One :class:`macro.plant.EpisodeVariant` per new episode (None when nothing is drawn)."""
        if self.kind == "none":
            return None
        from macro.plant import EpisodeVariant

        models: Sequence[Any] = [None] * n
        if self.draws_models:
            models = [self.models[k] for k in rng.integers(0, len(self.models), size=n)]
        if not self.draws_demand:
            return [EpisodeVariant(model=m) for m in models]
        factors = rng.uniform(*self.demand_factor_range, size=n)
        peaks = rng.uniform(*self.peakedness_range, size=n)
        return [
            EpisodeVariant(model=m, demand_scale=float(scenario.demand_scale * f), peakedness=float(r))
            for m, f, r in zip(models, factors, peaks)
        ]

    def record(self) -> dict[str, Any]:
        """What the policy file records of what it was trained across."""
        return {
            "kind": self.kind,
            "ensemble_members": len(self.models) if self.draws_models else 0,
            "demand_factor_range": list(self.demand_factor_range) if self.draws_demand else None,
            "peakedness_range": list(self.peakedness_range) if self.draws_demand else None,
        }
