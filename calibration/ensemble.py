"""The calibration's uncertainty: region models refitted on bootstrap resamples of the fitting seeds.

Each member redraws the fitting seeds with replacement (a draw seeded from the scenario and the
member's index), refits the chosen MFD form on those seeds' samples (a seed drawn twice weighs
twice), re-estimates the trip length, and refits the receiving parameters by macro replay of
those seeds' loading runs. Every member is a valid region model, scored like the point model on
the held-out seeds' loading runs: the relative error of its mean TTS per run kind.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from calibration.builders import Builders
from calibration.fit import FORMS, MFDSamples
from calibration.receiving import fit_receiving_by_simulation
from calibration.targets import heldout_fidelity
from macro.calibration_file import placeholder_region_model
from macro.ntm import RegionModel
from perimeter_dual.core.demand import replication_rng
from perimeter_dual.core.scenario import Scenario

__all__ = ["EnsembleMember", "fit_ensemble", "heldout_tts_errors"]

Runs = Sequence[tuple[dict[str, Any], dict[str, Any]]]


@dataclass(frozen=True)
class EnsembleMember:
    """One refit: its region model, the fitting seeds its resample drew (with repeats) and its
    held-out errors ({run kind: macro mean TTS / SUMO mean TTS - 1} on the held-out seeds)."""

    model: RegionModel
    drawn_seeds: tuple[int, ...]
    heldout_error: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return {
            "region_model": self.model.to_dict(),
            "drawn_seeds": list(self.drawn_seeds),
            "heldout_error": dict(self.heldout_error),
        }


def heldout_tts_errors(
    model: RegionModel, runs: Runs, heldout_seeds: Sequence[int], builders: Builders
) -> dict[str, float]:
    """{run kind: mean macro TTS / mean SUMO TTS - 1} over the held-out seeds' loading runs, the
    macro plant driven by the same trips and controller as each SUMO run."""
    return {kind: f.mean_error for kind, f in heldout_fidelity(model, runs, heldout_seeds, builders).items()}


def _resample(samples: MFDSamples, drawn: Sequence[int]) -> MFDSamples:
    """The samples of the drawn seeds, each seed's as often as it was drawn."""
    seed_of = np.array([int(g.split("/")[1]) for g in samples.group])
    index = np.concatenate([np.nonzero(seed_of == s)[0] for s in drawn])
    return samples.select(index)


def _member_shape(form: str, samples: MFDSamples, scenario: Scenario) -> RegionModel:
    mfd = FORMS[form](samples.accumulation_veh, samples.completion_veh_h)
    trip_length = samples.trip_length_km
    if not (math.isfinite(trip_length) and trip_length > 0):
        raise ValueError("the resample measured no positive production")
    return replace(placeholder_region_model(scenario), mfd=mfd, trip_length_km=trip_length, provenance="")


def fit_ensemble(
    scenario: Scenario,
    form: str,
    samples: MFDSamples,
    runs: Runs,
    fit_seeds: Sequence[int],
    heldout_seeds: Sequence[int],
    *,
    members: int,
    builders: Builders,
    receiving_evaluations: int = 120,
    start: RegionModel | None = None,
) -> list[EnsembleMember]:
    """``members`` bootstrap refits (see the module docstring); ``samples`` and ``runs`` hold
    every seed's (the held-out ones are only scored on). ``start``: the point model, whose
    receiving structure and unloading branch (not refitted) every member keeps and whose
    parameters start each member's search (None: the shared structure from a coarse grid). A
    draw whose refit fails (too few samples for the form) is replaced by the next draw, at most
    ``3 * members`` draws in all."""
    if members < 0:
        raise ValueError(f"ensemble members must be >= 0; got {members}")
    out: list[EnsembleMember] = []
    for k in range(3 * members):
        if len(out) == members:
            break
        drawn = tuple(
            int(s) for s in replication_rng(scenario, k, "calibration-ensemble").choice(fit_seeds, len(fit_seeds))
        )
        try:
            shape = _member_shape(form, _resample(samples, drawn), scenario)
        except ValueError:
            continue
        if start is not None:
            shape = replace(shape, hysteresis=start.hysteresis)
        fit = fit_receiving_by_simulation(
            shape,
            runs,
            sorted(set(drawn)),
            builders=builders,
            max_evaluations=receiving_evaluations,
            structure="shared" if start is None else start.receiving_structure,
            start=start,
        )
        model = replace(fit.model, provenance=f"ensemble member {len(out)}: bootstrap of fitting seeds {list(drawn)}")
        out.append(EnsembleMember(model, drawn, heldout_tts_errors(model, runs, heldout_seeds, builders)))
    return out
