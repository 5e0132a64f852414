"""What the research scripts share: labelled runs on seeds 1-10 through the store, and their paired differences.

A script names its runs ``{label: (controller, calibration, options)}``; :func:`labelled_records`
runs every one on every seed (reading what the store holds) and relabels each record;
:func:`paired_section` pairs each label by seed against each baseline with its 95 % interval.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import paired_difference

SEEDS = tuple(range(1, 11))
#: label: (controller, calibration or None for the shipped one, options)
Runs = dict[str, tuple[str, str | None, dict[str, Any]]]


def seed_text(seeds: Sequence[int]) -> str:
    """Seeds as a title says them: ``1-10`` for a run of consecutive seeds, else ``1, 3, 5``."""
    seeds = list(seeds)
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(map(str, seeds))


def labelled_records(
    plant: str,
    scenario: dict[str, Any],
    runs: Runs,
    store: ResultStore,
    seeds: tuple[int, ...] = SEEDS,
    workers: int = 2,
) -> list[EpisodeRecord]:
    """Every run on every one of ``seeds`` on ``plant`` (in ``workers`` processes), each record's
    controller replaced by its label."""
    jobs = [(label, RunSpec(plant, c, s, scenario, cal, o)) for label, (c, cal, o) in runs.items() for s in seeds]
    records = run_specs([spec for _, spec in jobs], workers=workers, store=store)
    return [replace(r, controller=label) for (label, _), r in zip(jobs, records)]


def paired_section(
    records: list[EpisodeRecord], labels: list[str], baselines: tuple[str, ...] = ("pi",)
) -> dict[str, Any]:
    """TTS per label and seed (complete episodes), every episode's status and teleports, and each
    label paired against each baseline present (``paired_vs_<baseline>``)."""
    by: dict[str, dict[int, float]] = {}
    for r in records:
        if r.is_complete:
            by.setdefault(r.controller, {})[r.seed] = r.tts_h
    return {
        "tts_h": by,
        "status": {k: [str(r.status) for r in records if r.controller == k] for k in labels},
        "teleports": {k: [r.teleports for r in records if r.controller == k] for k in labels},
        **{
            f"paired_vs_{b}": {k: paired_difference(by[k], by[b]).to_dict() for k in labels if k in by and k != b}
            for b in baselines
            if b in by
        },
    }
