"""Paired comparisons by replication seed: ``a - b`` over the seeds both have, with its 95 % interval.

Two plants or two controllers run on the same seeds meet the same trips, so their difference per
seed removes the demand's draw from the comparison: the study's tables and the meso calibration's
held-out check both judge on it.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Any

#: A per-seed difference within this share of the reference's magnitude is a tie (floating-point
#: noise between runs that acted alike), counted as zero.
TIE_RELATIVE = 1e-9


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


@dataclass(frozen=True)
class PairedDifference:
    """``a - b`` paired by seed over the seeds both have [h]: the mean, its 95 % confidence
    interval (Student t over the seeds; NaN with fewer than two), the seeds, and on how many
    ``a`` was lower / higher. ``verdict``: "lower" when the whole interval is below zero,
    "higher" when it is above, "equal" when every seed's difference is nil (within
    :data:`TIE_RELATIVE` of the reference: two controllers that acted alike), else "not
    resolved"."""

    mean_h: float
    low_h: float
    high_h: float
    seeds: tuple[int, ...]
    lower: int
    higher: int
    reference_mean_h: float

    @property
    def verdict(self) -> str:
        if self.lower == self.higher == 0:
            return "equal"
        if self.high_h < 0:
            return "lower"
        if self.low_h > 0:
            return "higher"
        return "not resolved"

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean_h": self.mean_h,
            "ci95_h": [self.low_h, self.high_h],
            "relative": self.mean_h / self.reference_mean_h,
            "seeds": list(self.seeds),
            "lower": self.lower,
            "higher": self.higher,
            "verdict": self.verdict,
        }


def paired_difference(a: dict[int, float], b: dict[int, float]) -> PairedDifference | None:
    """``a - b`` by seed (see :class:`PairedDifference`); None when they share no seed."""
    from scipy.stats import t as student_t

    seeds = tuple(sorted(set(a) & set(b)))
    if not seeds:
        return None
    diff = [a[s] - b[s] for s in seeds]
    diff = [0.0 if abs(d) <= TIE_RELATIVE * max(abs(b[s]), 1.0) else d for d, s in zip(diff, seeds)]
    mean = _mean(diff)
    half = math.nan
    if len(diff) >= 2:
        half = float(student_t.ppf(0.975, len(diff) - 1)) * statistics.stdev(diff) / math.sqrt(len(diff))
    return PairedDifference(
        mean_h=mean,
        low_h=mean - half,
        high_h=mean + half,
        seeds=seeds,
        lower=sum(d < 0 for d in diff),
        higher=sum(d > 0 for d in diff),
        reference_mean_h=_mean([b[s] for s in seeds]),
    )
