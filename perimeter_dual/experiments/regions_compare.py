"""Controllers compared on a site partition's calibrated multi-region macro plant (issue 35):
no control, the single-region PI on the outer perimeter, the greedy feedback, multi-region PI
and the multi-region MPC, paired over seeds (a seeded lognormal demand factor per cycle and OD
flow), against the single-region PI. ``perimeter-dual regions compare`` writes
``comparison.json``, ``comparison.md`` and ``accumulation.png``.

The macro plant counts time inside the regions and at the outer gates, not on the site's roads
outside the regions (a single site region's calibration adds those with its trip table; a
partition's does not yet), so its TTS is below SUMO's for the same demand.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from calibration.regions_calibrate import RegionsCalibration
from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.registry import REGISTRY, build_regions_controller
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.regions import (
    incomplete_lines,
    paired_against,
    paired_table_lines,
    regions_batch,
    run_record,
)
from perimeter_dual.experiments.regions_interfaces import interface_table_lines

__all__ = [
    "NEEDS_OPTIONS",
    "check_comparison",
    "check_policy_partition",
    "comparison_markdown",
    "default_controllers",
    "draw_accumulation",
    "run_regions_comparison",
    "site_regions_controllers",
]


def site_regions_controllers() -> tuple[str, ...]:
    """The registered multi-region controllers (:data:`~perimeter_dual.core.registry.REGISTRY`'s
    ``regions-controller`` entries), in registration order: the built-ins npc, pi-outer, greedy,
    pi-regions, mpc-regions and ppo-regions, then any added."""
    return REGISTRY.names("regions-controller")


#: Controllers that need an option to be built (ppo-regions: its policy file).
NEEDS_OPTIONS = ("ppo-regions",)


def default_controllers(options: dict[str, Any] | None = None) -> tuple[str, ...]:
    """Every registered controller that can be built: those of :data:`NEEDS_OPTIONS` only when
    ``options`` names theirs."""
    options = options or {}
    return tuple(n for n in site_regions_controllers() if n not in NEEDS_OPTIONS or n in options)


_REFERENCES = ("pi-outer", "npc")


def check_policy_partition(options: dict[str, dict[str, Any]], partition_fingerprint: str) -> None:
    """A PPO policy of ``options`` must have been trained on this partition: one line if not."""
    policy = options.get("ppo-regions", {}).get("policy")
    if policy is not None:
        from perimeter_dual.rl.regions_ppo import policy_partition

        trained = policy_partition(policy)
        if trained != partition_fingerprint:
            raise ValueError(
                f"--policy {policy}: trained on another partition ({trained[:12]}); this one is "
                f"{partition_fingerprint[:12]}"
            )


def check_comparison(controllers: Sequence[str], seeds: Sequence[int], noise_sigma: float, demand_scale: float) -> None:
    known = site_regions_controllers()
    unknown = [c for c in controllers if c not in known]
    if unknown or not controllers:
        raise ValueError(f"regions compare: controllers must be among {list(known)}; got {unknown}")
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"regions compare: seeds must be distinct; got {list(seeds)}")
    for name, value in (("noise_sigma", noise_sigma), ("demand_scale", demand_scale)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"regions compare: {name} must be a finite number >= 0; got {value!r}")


def run_regions_comparison(
    calibration: RegionsCalibration,
    out: str | Path,
    *,
    seeds: Sequence[int] = tuple(range(1, 11)),
    noise_sigma: float = 0.1,
    demand_scale: float = 1.0,
    controllers: Sequence[str] | None = None,
    options: dict[str, dict[str, Any]] | None = None,
    title: str = "",
    progress: bool = True,
) -> dict[str, Any]:
    """Every controller on the calibrated plant at ``demand_scale``, one batch of ``seeds``
    (on SUMO: :func:`perimeter_dual.experiments.regions_micro.run_regions_micro_comparison`).
    ``options``: per controller, its builder's options (``{"ppo-regions": {"policy": FILE}}``)."""
    options = options or {}
    controllers = default_controllers(options) if controllers is None else tuple(controllers)
    check_comparison(controllers, seeds, noise_sigma, demand_scale)
    check_policy_partition(options, calibration.partition_fingerprint)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs, traces = {}, {}
    for name in controllers:
        start = time.perf_counter()
        plant = calibration.plant(demand_scale=demand_scale, noise_sigma=noise_sigma)
        summaries, trace, info = regions_batch(plant, build_regions_controller(name, options.get(name)), seeds)
        runs[name] = run_record(seeds, summaries, time.perf_counter() - start, info, outside=True)
        traces[name] = trace
        if progress:
            print(f"regions compare: {name} done in {runs[name]['wall_s']:.1f} s", file=sys.stderr)
    doc = {
        "title": title,
        "partition_fingerprint": calibration.partition_fingerprint,
        "regions": list(calibration.network.names),
        "boundaries": [[int(i), int(h)] for i, h in calibration.network.boundaries],
        "seeds": [int(s) for s in seeds],
        "noise_sigma": float(noise_sigma),
        "demand_scale": float(demand_scale),
        "runs": runs,
        "paired": paired_against(runs, _REFERENCES),
        "versions": versions(),
    }
    atomic_write_json(out / "comparison.json", doc)
    atomic_write_bytes(out / "comparison.md", comparison_markdown(doc).encode())
    draw_accumulation(traces, calibration, out / "accumulation.png")
    return doc


def comparison_markdown(doc: dict[str, Any]) -> str:
    """Mean TTS per controller (inside each region, at the gates) and the paired differences."""
    order = site_regions_controllers()
    names = [n for n in order if n in doc["runs"]] + [n for n in doc["runs"] if n not in order]
    regions = doc["regions"]
    seeds = doc["seeds"]
    micro = doc.get("plant") == "micro"
    where = "SUMO (micro plant, meters on every boundary)" if micro else "macro plant"
    noise = "" if micro else f", demand noise sigma {doc['noise_sigma']:g}"
    outside = "outside the regions" if micro else "at the gates"
    lines = [
        f"{doc['title'] or 'Regions'}: {where}, demand x{doc['demand_scale']:g}, seeds {seeds[0]}-{seeds[-1]} "
        f"({len(seeds)}){noise}.",
        "",
        f"| controller | mean TTS [veh h] | inside {' / '.join(regions)} [veh h] | {outside} [veh h] | completed |"
        + (" teleports |" if micro else ""),
        "|---|---:|---:|---:|---:|" + ("---:|" if micro else ""),
    ]
    for name in names:
        lines.append(_controller_row(name, doc["runs"][name], len(seeds), micro))
    labels = [f"{n} - {r}" for r in _REFERENCES for n in names]
    lines += paired_table_lines(doc["paired"], labels, decimals=1)
    lines += incomplete_lines(doc["runs"], names)
    failed = [f"{n} (seeds {', '.join(doc['runs'][n]['failed'])})" for n in names if doc["runs"][n].get("failed")]
    if failed:
        lines += ["", f"Failed on SUMO (left out of the means and the pairs): {'; '.join(failed)}."]
    lines += interface_table_lines(doc, names)
    return "\n".join(lines) + "\n"


def _controller_row(name: str, run: dict[str, Any], n_seeds: int, micro: bool) -> str:
    """One controller's means over its seeds (a failed SUMO episode left out, and counted)."""
    done = sum(v == "completed" for v in run["status"].values())
    if not run["tts_h"]:
        return f"| {name} | - | - | - | {done} of {n_seeds} |" + (" - |" if micro else "")
    inside = np.mean(np.array(list(run["tts_inside_h"].values())), axis=0)
    row = (
        f"| {name} | {np.mean(list(run['tts_h'].values())):,.1f} | {' / '.join(f'{v:,.1f}' for v in inside)} "
        f"| {np.mean(list(run['tts_outside_h'].values())):,.1f} | {done} of {n_seeds} |"
    )
    return row + (f" {np.mean(list(run['teleports'].values())):,.0f} |" if micro else "")


def draw_accumulation(traces: dict[str, np.ndarray], calibration: RegionsCalibration, path: Path) -> None:
    plt = pyplot()
    net = calibration.network
    fig, axes = plt.subplots(1, net.k, figsize=(5 * net.k, 3.8))
    for name, trace in traces.items():
        for r, ax in enumerate(np.atleast_1d(axes)):
            ax.plot(np.arange(len(trace)) * calibration.cycle_s / 60.0, trace[:, r], label=name)
    for r, ax in enumerate(np.atleast_1d(axes)):
        ax.axhline(net.regions[r].critical_accumulation_veh, color="grey", lw=0.6, ls="--")
        ax.set_title(net.names[r])
        ax.set_xlabel("time [min]")
    np.atleast_1d(axes)[0].set_ylabel("accumulation [veh] (first seed)")
    np.atleast_1d(axes)[-1].legend(fontsize=8)
    save_figure(fig, path)
