"""The MFD of every region of a site's partition, from SUMO loading runs (``regions mfd``).

Each loading run (:func:`micro.site_loading.run_loading_partition`: the site's metered network
with every meter green, its demand at a scale) is measured in each region at once: Edie's
accumulation and production over the region's edges, its entries through the boundaries and its
outer gates, its exits, the distance driven per visit. A run is cached as one JSON file keyed by
the partition's fingerprint (its site's included), the scale, the seed, the cycle and SUMO's
version, so an interrupted command resumes. Each region's points are pooled as the site's
region's are (:func:`calibration.site_mfd.summarise_mfd`): loading and unloading branches, the
critical accumulation, whether it congests.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.site_mfd import summarise_mfd
from micro.partition_loading import PartitionRun, run_loading_partition
from micro.site_loading import LOADING_VERSION, LoadingRun
from micro.site_partition import SitePartition
from micro.sumo_tools import sumo_version
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions

#: Bumped with any change to what a partition's loading run records (2: its trips too).
PARTITION_LOADING_VERSION = 2

__all__ = [
    "PARTITION_LOADING_VERSION",
    "RegionsMFD",
    "measure_regions_mfd",
    "regions_mfd_markdown",
    "write_regions_mfd",
]


@dataclass(frozen=True)
class RegionsMFD:
    """Per region of ``partition``: its loading runs (in (scale, seed) order) and their summary;
    ``loading``: the partition's runs themselves (trips included), by (scale, seed)."""

    site: ImportedSite
    partition: SitePartition
    runs: tuple[tuple[LoadingRun, ...], ...]
    summaries: tuple[dict[str, Any], ...]
    loading: dict[tuple[float, int], PartitionRun]


def _key(partition: SitePartition, scale: float, seed: int, cycle_s: float) -> str:
    payload = {
        "partition": partition.fingerprint(),
        "scale": float(scale),
        "seed": int(seed),
        "cycle_s": float(cycle_s),
        "loading_version": LOADING_VERSION,
        "partition_loading_version": PARTITION_LOADING_VERSION,
        "sumo": sumo_version(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _cached(path: Path, k: int) -> PartitionRun | None:
    """A cached run (None: none); ValueError naming a file that is not one of this partition."""
    if not path.is_file():
        return None
    try:
        run = PartitionRun.from_dict(json.loads(path.read_text())["run"])
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, KeyError, ValueError) as exc:
        kind = type(exc).__name__
        raise ValueError(f"loading-run cache {path} is not a partition's loading run ({kind}); remove it") from None
    if len(run.regions) != k:
        raise ValueError(f"loading-run cache {path} holds {len(run.regions)} regions, the partition {k}; remove it")
    return run


def measure_regions_mfd(
    site: ImportedSite,
    partition: SitePartition,
    scales: list[float],
    seeds: list[int],
    *,
    cache: Path,
    cycle_s: float = 96.0,
    workers: int = 2,
    progress: Callable[[str], None] | None = None,
) -> RegionsMFD:
    """Every (scale, seed) loading run of the partition (cached ones read, the rest run
    ``workers`` at a time) and each region's MFD summary."""
    say = progress or (lambda _msg: None)
    if partition.site_fingerprint != site.fingerprint():
        raise ValueError("the partition is of another site")
    cache.mkdir(parents=True, exist_ok=True)
    jobs = [(float(scale), int(seed)) for scale in scales for seed in seeds]
    done = {}
    for job in jobs:
        cached = _cached(cache / f"partition-loading-{_key(partition, *job, cycle_s)}.json", partition.k)
        if cached is not None:
            done[job] = cached
    todo = [job for job in jobs if job not in done]
    say(f"{len(jobs)} loading runs of {partition.k} regions: {len(done)} cached, {len(todo)} to run")
    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = {
            pool.submit(run_loading_partition, site, partition, scale, seed, cycle_s=cycle_s): (scale, seed)
            for scale, seed in todo
        }
        for n, future in enumerate(as_completed(futures), 1):
            job = futures[future]
            run = future.result()
            doc = {"partition": partition.fingerprint(), "versions": versions(), "run": run.to_dict()}
            atomic_write_json(cache / f"partition-loading-{_key(partition, *job, cycle_s)}.json", doc)
            done[job] = run
            peaks = ", ".join(f"{max(r.accumulation_veh):.0f}" for r in run.regions)
            wall = time.perf_counter() - start
            say(f"[{n}/{len(todo)}] scale {job[0]:g} seed {job[1]}: peaks {peaks} veh ({wall:.0f} s)")
    per_region = tuple(tuple(done[job].regions[r] for job in jobs) for r in range(partition.k))
    summaries = tuple(
        summarise_mfd(site, runs, storage_veh=region.storage_veh) for runs, region in zip(per_region, partition.regions)
    )
    return RegionsMFD(site, partition, per_region, summaries, {job: done[job] for job in jobs})


def regions_mfd_markdown(mfd: RegionsMFD) -> str:
    """One row per region: its size, critical accumulation, peak production and whether it congests."""
    lines = [
        f"Regions of {mfd.site.name} (partition {mfd.partition.fingerprint()[:12]}), "
        f"{len(mfd.runs[0])} loading runs, every meter green.",
        "",
        "| region | edges | car lane-km | storage [veh] | peak accumulation [veh] | critical [veh] "
        "| peak production [veh-km/h] | lowest past critical | congests | trip length inside [km] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for region, runs, s in zip(mfd.partition.regions, mfd.runs, mfd.summaries):
        trip_km = float(np.nanmean([r.trip_length_km for r in runs]))
        lines.append(
            f"| {region.name} | {len(region.edges)} | {region.lane_km:.1f} | {region.storage_veh:,.0f} "
            f"| {s['peak_accumulation_veh']:,.0f} | {s['critical_accumulation_veh']:,.0f} "
            f"| {s['peak_production_veh_km_h']:,.0f} | {100 * s['lowest_production_past_critical_share']:.0f} % "
            f"| {'yes' if s['congested_branch'] else 'no'} | {trip_km:.2f} |"
        )
    return "\n".join(lines) + "\n"


def write_regions_mfd(mfd: RegionsMFD, out: Path) -> tuple[Path, Path, Path]:
    """``out/regions_mfd.json`` (every run's series per region and the summaries), ``.md`` and ``.png``."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "site": {"name": mfd.site.name, "fingerprint": mfd.site.fingerprint()},
        "partition": mfd.partition.to_dict(),
        "regions": [
            {"name": region.name, "runs": [r.to_dict() for r in runs], "summary": summary}
            for region, runs, summary in zip(mfd.partition.regions, mfd.runs, mfd.summaries)
        ],
        "versions": versions(),
    }
    paths = (out / "regions_mfd.json", out / "regions_mfd.md", out / "regions_mfd.png")
    atomic_write_json(paths[0], doc)
    atomic_write_bytes(paths[1], regions_mfd_markdown(mfd).encode())
    _figure(mfd, paths[2])
    return paths


def _figure(mfd: RegionsMFD, path: Path) -> None:
    """Each region's (accumulation, production) points, coloured by scale, and its binned loading branch."""
    plt = pyplot()
    k = mfd.partition.k
    fig, axes = plt.subplots(1, k, figsize=(4.2 * k, 3.6))
    for ax, region, runs, s in zip(np.atleast_1d(axes), mfd.partition.regions, mfd.runs, mfd.summaries):
        for run in runs:
            ax.plot(run.accumulation_veh, run.production_veh_km_h, ".", ms=2, alpha=0.5, label=f"x{run.scale:g}")
        bins = s["loading_bins"]
        ax.plot(bins["accumulation_veh"], bins["production_veh_km_h"], "k-", lw=1.2)
        ax.axvline(s["critical_accumulation_veh"], color="grey", ls="--", lw=0.7)
        ax.set_title(f"{region.name} ({'congests' if s['congested_branch'] else 'does not congest'})")
        ax.set_xlabel("accumulation [veh]")
    np.atleast_1d(axes)[0].set_ylabel("production [veh-km/h]")
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    np.atleast_1d(axes)[-1].legend(unique.values(), unique.keys(), fontsize=7, markerscale=3)
    save_figure(fig, path)
