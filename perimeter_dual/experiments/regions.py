"""The multi-region known answer: the two-region system of Geroliminis, Haddad and Ramezani
(2013) under no control, the paper's greedy feedback, multi-region PI and the multi-region MPC
(the paper's objective, trip completions, and the package's, TTS), paired over seeds whose
demand carries a seeded lognormal factor per cycle and OD flow; a table, its JSON and a figure
of each region's accumulation over time.

``perimeter-dual regions known-answer --out DIR`` writes ``known_answer.json``,
``known_answer.md`` and ``accumulation.png`` (see :func:`run_known_answer`).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from macro.regions_2013 import two_region_2013_plant
from perimeter_dual.controllers.regions import GreedyRegions, NoControlRegions, RegionsPI, run_regions_episode
from perimeter_dual.controllers.regions_mpc import RegionsMPC, RegionsMPCOptions
from perimeter_dual.core.paired import paired_difference
from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.regions_interfaces import InterfaceLog

__all__ = [
    "KNOWN_ANSWER_CONTROLLERS",
    "KNOWN_ANSWER_VERSION",
    "incomplete_lines",
    "known_answer_batch",
    "known_answer_markdown",
    "paired_against",
    "paired_table_lines",
    "regions_batch",
    "run_known_answer",
    "run_record",
]

#: The controllers of the known answer, by the name its tables use.
KNOWN_ANSWER_CONTROLLERS = {
    "npc": NoControlRegions,
    "greedy": GreedyRegions,
    "pi-regions": RegionsPI,
    "mpc-completions": lambda: RegionsMPC(RegionsMPCOptions(objective="completions")),
    "mpc-tts": lambda: RegionsMPC(RegionsMPCOptions(objective="tts")),
}
#: Bump with any change that moves the known answer's numbers (the model, the controllers).
KNOWN_ANSWER_VERSION = 2


def known_answer_batch(
    name: str, seeds: Sequence[int], noise_sigma: float
) -> tuple[list[Any], np.ndarray, dict[str, Any]]:
    """One batch of the known answer's episodes (one per seed), see :func:`regions_batch`."""
    return regions_batch(two_region_2013_plant(noise_sigma), KNOWN_ANSWER_CONTROLLERS[name](), seeds)


def regions_batch(plant: Any, controller: Any, seeds: Sequence[int]) -> tuple[list[Any], np.ndarray, dict[str, Any]]:
    """One batch of episodes of ``plant`` (one per seed) under ``controller``: the summaries,
    each region's accumulation per cycle of the first seed, and the controller's own figures
    (an MPC's solve times) with, under ``interfaces``, each episode's gate and boundary figures
    (:class:`~perimeter_dual.experiments.regions_interfaces.InterfaceLog`)."""
    log = InterfaceLog(plant.u_bounds)
    summaries = run_regions_episode(plant, controller, list(seeds), observe=log.observe, acted=log.act)
    info: dict[str, Any] = {"interfaces": {str(s): e for s, e in zip(seeds, log.episodes())}}
    if isinstance(controller, RegionsMPC):
        info |= {
            "solves": len(controller.solve_times_s),
            "median_solve_ms": 1000 * float(np.median(controller.solve_times_s)),
            "failed_solves": controller.failures,
        }
    return summaries, np.array(log.first_accumulation), info


def run_known_answer(
    out: str | Path,
    *,
    seeds: Sequence[int] = tuple(range(1, 11)),
    noise_sigma: float = 0.1,
    controllers: Sequence[str] = tuple(KNOWN_ANSWER_CONTROLLERS),
    progress: bool = True,
) -> dict[str, Any]:
    """Run the known answer into folder ``out`` (made if missing) and return its document."""
    unknown = [c for c in controllers if c not in KNOWN_ANSWER_CONTROLLERS]
    if unknown or not controllers:
        raise ValueError(
            f"regions known-answer: controllers must be among {list(KNOWN_ANSWER_CONTROLLERS)}; got {unknown}"
        )
    if not seeds or len(set(seeds)) != len(seeds) or any(isinstance(s, bool) or int(s) != s or s < 0 for s in seeds):
        raise ValueError(f"regions known-answer: seeds must be distinct integers >= 0; got {list(seeds)}")
    if not (isinstance(noise_sigma, (int, float)) and math.isfinite(noise_sigma) and noise_sigma >= 0):
        raise ValueError(f"regions known-answer: noise_sigma must be a finite number >= 0; got {noise_sigma!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs, traces = {}, {}
    for name in controllers:
        start = time.perf_counter()
        summaries, trace, info = known_answer_batch(name, seeds, noise_sigma)
        runs[name] = run_record(seeds, summaries, time.perf_counter() - start, info)
        traces[name] = trace
        if progress:
            print(f"regions known-answer: {name} done in {runs[name]['wall_s']:.1f} s", file=sys.stderr)
    doc = {
        "system": "Geroliminis, Haddad and Ramezani (2013), two regions (macro.regions_2013)",
        "known_answer_version": KNOWN_ANSWER_VERSION,
        "seeds": [int(s) for s in seeds],
        "noise_sigma": float(noise_sigma),
        "runs": runs,
        "paired": paired_against(runs),
        "versions": versions(),
    }
    atomic_write_json(out / "known_answer.json", doc)
    atomic_write_bytes(out / "known_answer.md", known_answer_markdown(doc).encode())
    _figure(traces, out / "accumulation.png")
    return doc


def run_record(
    seeds: Sequence[int], summaries: Sequence[Any], wall_s: float, info: dict[str, Any], *, outside: bool = False
) -> dict[str, Any]:
    """What a table holds of one controller's batch: TTS in all and inside each region (and at the
    gates, with ``outside``) and the status, by seed; its wall time and the controller's figures."""
    record: dict[str, Any] = {
        "tts_h": {str(s): m.tts_h for s, m in zip(seeds, summaries)},
        "tts_inside_h": {str(s): list(m.tts_inside_h) for s, m in zip(seeds, summaries)},
    }
    if outside:
        record["tts_outside_h"] = {str(s): m.tts_outside_h for s, m in zip(seeds, summaries)}
    record["status"] = {str(s): m.status.value for s, m in zip(seeds, summaries)}
    return {**record, "wall_s": wall_s, **info}


def paired_table_lines(paired: dict[str, Any], labels: Sequence[str], *, decimals: int) -> list[str]:
    """The paired-difference table of the ``labels`` that ``paired`` holds (None entries left out)."""
    lines = ["", "| paired difference | mean [veh h] | 95 % interval | relative | lower / higher | verdict |"]
    lines.append("|---|---:|---|---:|---:|---|")
    for label in labels:
        d = paired.get(label)
        if d is None:
            continue
        low, high = d["ci95_h"]
        f = f"+,.{decimals}f"
        lines.append(
            f"| {label} | {d['mean_h']:{f}} | [{low:{f}}, {high:{f}}] | {100 * d['relative']:+.1f} % "
            f"| {d['lower']} / {d['higher']} | {d['verdict']} |"
        )
    return lines


def incomplete_lines(runs: dict[str, Any], names: Sequence[str]) -> list[str]:
    """A line naming the controllers with an episode that did not complete (none: no line)."""
    incomplete = [n for n in names if any(v != "completed" for v in runs[n]["status"].values())]
    if not incomplete:
        return []
    return ["", f"Not completed (TTS a lower bound, the episode cap reached): {', '.join(incomplete)}."]


def _tts(run: dict[str, Any]) -> dict[int, float]:
    return {int(s): v for s, v in run["tts_h"].items()}


def paired_against(runs: dict[str, Any], references: Sequence[str] = ("greedy", "npc")) -> dict[str, Any]:
    """Every controller against each reference that ran (the greedy feedback and no control by
    default), paired by seed: ``"name - reference"`` to its :class:`PairedDifference` dict."""
    out = {}
    for reference in references:
        if reference not in runs:
            continue
        for name, run in runs.items():
            if name != reference:
                diff = paired_difference(_tts(run), _tts(runs[reference]))
                out[f"{name} - {reference}"] = None if diff is None else diff.to_dict()
    return out


def known_answer_markdown(doc: dict[str, Any]) -> str:
    """The known answer's table: mean TTS per controller and the paired differences."""
    seeds = doc["seeds"]
    lines = [
        f"Two-region system of Geroliminis, Haddad and Ramezani (2013); seeds {seeds[0]}-{seeds[-1]} "
        f"({len(seeds)}), demand noise sigma {doc['noise_sigma']:g} per cycle and OD flow.",
        "",
        "| controller | mean TTS [veh h] | region 1 / region 2 inside [veh h] | completed | median solve [ms] |",
        "|---|---:|---:|---:|---:|",
    ]
    names = [n for n in KNOWN_ANSWER_CONTROLLERS if n in doc["runs"]]  # the JSON's keys are sorted
    for name in names:
        run = doc["runs"][name]
        tts = list(run["tts_h"].values())
        inside = np.mean(np.array(list(run["tts_inside_h"].values())), axis=0)
        done = sum(v == "completed" for v in run["status"].values())
        solve = f"{run['median_solve_ms']:.0f}" if "median_solve_ms" in run else "-"
        lines.append(
            f"| {name} | {np.mean(tts):,.0f} | {inside[0]:,.0f} / {inside[1]:,.0f} | {done} of {len(tts)} | {solve} |"
        )
    labels = [f"{n} - {ref}" for ref in ("greedy", "npc") for n in names]
    lines += paired_table_lines(doc["paired"], labels, decimals=0)
    lines += incomplete_lines(doc["runs"], names)
    return "\n".join(lines) + "\n"


def _figure(traces: dict[str, np.ndarray], path: Path) -> None:
    """Each region's accumulation over time under each controller (first seed); dashed: critical."""
    critical_veh = two_region_2013_plant().network.regions[0].critical_accumulation_veh
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for name, trace in traces.items():
        minutes = np.arange(len(trace))
        for r, ax in enumerate(axes):
            ax.plot(minutes, trace[:, r], label=name)
    for r, ax in enumerate(axes):
        ax.set_title(f"region {r + 1}")
        ax.set_xlabel("time [control cycles of 60 s]")
        ax.axhline(critical_veh, color="grey", lw=0.6, ls="--")
    axes[0].set_ylabel("accumulation [veh] (first seed)")
    axes[1].legend(fontsize=8)
    save_figure(fig, path)
