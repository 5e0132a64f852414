"""How well a calibrated region model replays the held-out seeds' loading runs, against targets.

For each run kind (NPC, each fixed rate, PI at the set-point) the macro plant is driven by the
same trips and the same controller as each SUMO run of the held-out seeds. Per kind:
the error of the mean TTS (macro total / SUMO total - 1), the worst single run's error, and the
error of the mean peak total meter queue and of the mean peak inner insertion backlog.

:data:`TARGETS` are the sim-to-sim targets the calibration is judged by (issue 15): every
kind's mean TTS within 5 %; every fixed-rate and PI run within 10 % and every NPC run within
20 % (SUMO without control is bimodal across seeds); under PI the peak meter queue and the peak
inner backlog within 25 % of SUMO's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.builders import Builders
from calibration.receiving import group_runs, simulate_loading
from macro.ntm import RegionModel

__all__ = ["TARGETS", "KindFidelity", "heldout_fidelity", "target_verdicts", "targets_markdown"]

Runs = Sequence[tuple[dict[str, Any], dict[str, Any]]]


@dataclass(frozen=True)
class KindFidelity:
    """One run kind's held-out runs: per run the SUMO and the macro TTS [h]; the mean over its
    runs of the peak total meter queue and peak inner backlog [veh] (NaN: SUMO's record keeps no
    such series)."""

    kind: str
    sumo_tts_h: tuple[float, ...]
    macro_tts_h: tuple[float, ...]
    sumo_peak_queue_veh: float
    macro_peak_queue_veh: float
    sumo_peak_backlog_veh: float
    macro_peak_backlog_veh: float

    @property
    def mean_error(self) -> float:
        """macro total TTS / SUMO total TTS - 1 over the kind's runs."""
        return sum(self.macro_tts_h) / sum(self.sumo_tts_h) - 1.0

    @property
    def worst_run_error(self) -> float:
        """The run error (macro / SUMO - 1) of largest magnitude."""
        return max((m / s - 1.0 for m, s in zip(self.macro_tts_h, self.sumo_tts_h, strict=True)), key=abs)

    @property
    def peak_queue_error(self) -> float:
        """macro / SUMO - 1 of the mean peak meter queue (NaN where SUMO's is zero or unknown)."""
        return _relative_error(self.macro_peak_queue_veh, self.sumo_peak_queue_veh)

    @property
    def peak_backlog_error(self) -> float:
        """macro / SUMO - 1 of the mean peak inner backlog (NaN where SUMO's is zero or unknown)."""
        return _relative_error(self.macro_peak_backlog_veh, self.sumo_peak_backlog_veh)


def _relative_error(value: float, reference: float) -> float:
    return value / reference - 1.0 if reference > 0 else math.nan


def run_kind(job: dict[str, Any]) -> str:
    """A loading run's kind: "npc", "fixed <rate> veh/h" or "pi" (all demand scales together)."""
    if job["controller"] == "fixed":
        return f"fixed {float(job['rate_veh_h']):.0f} veh/h"
    return str(job["controller"])


def heldout_fidelity(
    model: RegionModel, runs: Runs, heldout_seeds: Sequence[int], builders: Builders
) -> dict[str, KindFidelity]:
    """{run kind: :class:`KindFidelity`} of ``model`` on the held-out seeds' loading runs."""
    parts: dict[str, dict[str, list[float]]] = {}
    for group in group_runs(runs, heldout_seeds).values():
        replay = simulate_loading(model, group["job"], group["seeds"], builders)
        p = parts.setdefault(run_kind(group["job"]), {k: [] for k in ("sumo", "macro", "sq", "mq", "sb", "mb")})
        p["sumo"] += [i + o for i, o in zip(group["inside"], group["outside"], strict=True)]
        p["macro"] += list(replay.inside_h + replay.outside_h)
        p["sq"] += group["peak_queue"]
        p["mq"] += list(replay.peak_queue_veh)
        p["sb"] += group["peak_backlog"]
        p["mb"] += list(replay.peak_backlog_veh)
    return {kind: _kind_fidelity(kind, p) for kind, p in sorted(parts.items())}


def _kind_fidelity(kind: str, p: dict[str, list[float]]) -> KindFidelity:
    def mean(values: list[float]) -> float:
        finite = [v for v in values if math.isfinite(v)]
        return float(np.mean(finite)) if finite else math.nan

    return KindFidelity(
        kind=kind,
        sumo_tts_h=tuple(float(v) for v in p["sumo"]),
        macro_tts_h=tuple(float(v) for v in p["macro"]),
        sumo_peak_queue_veh=mean(p["sq"]),
        macro_peak_queue_veh=mean(p["mq"]),
        sumo_peak_backlog_veh=mean(p["sb"]),
        macro_peak_backlog_veh=mean(p["mb"]),
    )


#: (target, run kind prefix, measure, limit on its magnitude)
TARGETS: tuple[tuple[str, str, str, float], ...] = (
    ("NPC mean TTS", "npc", "mean_error", 0.05),
    ("fixed-rate mean TTS", "fixed", "mean_error", 0.05),
    ("PI mean TTS", "pi", "mean_error", 0.05),
    ("NPC worst run TTS", "npc", "worst_run_error", 0.20),
    ("fixed-rate worst run TTS", "fixed", "worst_run_error", 0.10),
    ("PI worst run TTS", "pi", "worst_run_error", 0.10),
    ("PI peak meter queue", "pi", "peak_queue_error", 0.25),
    ("PI peak inner backlog", "pi", "peak_backlog_error", 0.25),
)


def target_verdicts(fidelity: dict[str, KindFidelity]) -> list[dict[str, Any]]:
    """One row per target and matching run kind: {target, kind, measured, limit, met}; ``met`` is
    None where the measure is unknown (no such runs, or SUMO's records keep no series)."""
    rows = []
    for target, prefix, measure, limit in TARGETS:
        kinds = [k for k in fidelity if k.startswith(prefix)] or [prefix]
        for kind in kinds:
            value = getattr(fidelity[kind], measure) if kind in fidelity else math.nan
            known = math.isfinite(value)
            rows.append(
                {
                    "target": target,
                    "kind": kind,
                    "measured": value if known else None,
                    "limit": limit,
                    "met": (abs(value) <= limit) if known else None,
                }
            )
    return rows


def targets_markdown(verdicts: list[dict[str, Any]]) -> str:
    lines = ["| target | run kind | measured | limit | met |", "|---|---|---|---|---|"]
    for v in verdicts:
        measured = "not measured" if v["measured"] is None else f"{v['measured']:+.1%}"
        met = {True: "yes", False: "**no**", None: "-"}[v["met"]]
        lines.append(f"| {v['target']} | {v['kind']} | {measured} | within {v['limit']:.0%} | {met} |")
    return "\n".join(lines)
