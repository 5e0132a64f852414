"""The MFD of an imported site's region, measured from SUMO loading runs (``network mfd``).

Loading runs (:func:`micro.site_loading.run_loading`) at several demand scales and seeds; each
is cached as one JSON file keyed by the site's fingerprint, the scale, the seed, the cycle and
the SUMO version (a run that finished is never run again: an interrupted command resumes). The
MFD pools every cycle's (accumulation, production) point, split into the **loading** branch
(up to each run's peak accumulation) and the **unloading** branch (after it), binned by
accumulation. Its critical accumulation is the loading bin of highest mean production; the
region **congests** when the loading branch's production past the critical accumulation falls
below :data:`CONGESTED_SHARE` of its peak.
"""

from __future__ import annotations

import itertools
import json
import os
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from micro.site_loading import LOADING_VERSION, LoadingRun, run_key, run_loading
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.versions import versions

__all__ = ["CONGESTED_SHARE", "SiteMFD", "measure_site_mfd", "mfd_markdown", "summarise_mfd", "write_site_mfd"]

#: A loading branch whose production past the critical accumulation falls below this share of its
#: peak has a congested branch.
CONGESTED_SHARE = 0.8
_BINS = 25
_MIN_POINTS_PER_BIN = 3


@dataclass(frozen=True)
class SiteMFD:
    """The loading runs of a site and what their pooled points show (see :func:`summarise_mfd`)."""

    site: ImportedSite
    runs: tuple[LoadingRun, ...]
    summary: dict[str, Any]


def _cached(cache: Path, site: ImportedSite, scale: float, seed: int, cycle_s: float) -> Path:
    return cache / f"loading-{run_key(site, scale, seed, cycle_s)}.json"


def _load_run(path: Path) -> LoadingRun | None:
    """A cached run (None: none, or one of another loading version); ValueError naming a file
    that is not one."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        if data.get("loading_version") != LOADING_VERSION:
            return None
        return LoadingRun(**data["run"])
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError, TypeError, KeyError) as exc:
        raise ValueError(f"loading-run cache {path} is not a loading run ({type(exc).__name__}); remove it") from None


def _store_run(path: Path, site: ImportedSite, run: LoadingRun) -> None:
    doc = {"site": site.fingerprint(), "loading_version": LOADING_VERSION, "versions": versions(), "run": run.to_dict()}
    fd, tmp = tempfile.mkstemp(prefix=".loading-", dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        json.dump(doc, fh)
    os.replace(tmp, path)


def measure_site_mfd(
    site: ImportedSite,
    scales: list[float],
    seeds: list[int],
    *,
    cache: Path,
    cycle_s: float = 96.0,
    workers: int = 2,
    progress: Callable[[str], None] | None = None,
) -> SiteMFD:
    """Every (scale, seed) loading run (cached ones read, the rest run ``workers`` at a time)."""
    say = progress or (lambda _msg: None)
    from perimeter_dual.core.scenario import Scenario

    for scale in scales:  # the demand caps an imported scenario holds (a scale no region takes is refused)
        Scenario(site=site, demand_scale=scale, control_cycle_s=cycle_s)
    cache.mkdir(parents=True, exist_ok=True)
    jobs = [(scale, seed) for scale in scales for seed in seeds]
    done: dict[tuple[float, int], LoadingRun] = {}
    for job in jobs:
        cached = _load_run(_cached(cache, site, *job, cycle_s))
        if cached is not None:
            done[job] = cached
    todo = [job for job in jobs if job not in done]
    say(f"{len(jobs)} loading runs: {len(done)} cached, {len(todo)} to run ({workers} at a time)")
    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = {pool.submit(run_loading, site, scale, seed, cycle_s=cycle_s): (scale, seed) for scale, seed in todo}
        for k, future in enumerate(as_completed(futures), 1):
            scale, seed = futures[future]
            run = future.result()
            _store_run(_cached(cache, site, scale, seed, cycle_s), site, run)
            done[(scale, seed)] = run
            say(
                f"[{k}/{len(todo)}] scale {scale:g} seed {seed}: peak {max(run.accumulation_veh):.0f} veh, "
                f"{run.teleports} teleports, TTS {run.tts_h:.0f} h "
                f"({run.wall_s:.0f} s; {time.perf_counter() - start:.0f} s in all)"
            )
    runs = tuple(done[job] for job in jobs)
    return SiteMFD(site=site, runs=runs, summary=summarise_mfd(site, runs))


def _branches(runs: tuple[LoadingRun, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(accumulation, production) points of the loading and of the unloading branches."""
    loading, unloading = [], []
    for run in runs:
        n, p = np.asarray(run.accumulation_veh), np.asarray(run.production_veh_km_h)
        peak = int(np.argmax(n))
        loading.append(np.column_stack([n[: peak + 1], p[: peak + 1]]))
        unloading.append(np.column_stack([n[peak + 1 :], p[peak + 1 :]]))
    return np.vstack(loading), np.vstack(unloading) if unloading else np.empty((0, 2))


def _binned(points: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bin centres and mean production of the bins with enough points."""
    centres, means = [], []
    for lo, hi in itertools.pairwise(edges):
        inside = points[(points[:, 0] >= lo) & (points[:, 0] < hi)]
        if len(inside) >= _MIN_POINTS_PER_BIN:
            centres.append(0.5 * (lo + hi))
            means.append(float(inside[:, 1].mean()))
    return np.asarray(centres), np.asarray(means)


def summarise_mfd(site: ImportedSite, runs: tuple[LoadingRun, ...], storage_veh: float | None = None) -> dict[str, Any]:
    """Critical accumulation, peak production, whether the region congests, and the unloading
    branch's production relative to the loading branch's at the same accumulation.
    ``storage_veh``: the region's storage at jam (default the site's region's; a region of a
    partition passes its own)."""
    loading, unloading = _branches(runs)
    edges = np.linspace(0.0, max(float(loading[:, 0].max()), 1.0) * (1 + 1e-9), _BINS + 1)
    centres, means = _binned(loading, edges)
    if len(means) == 0:
        raise ValueError("the loading runs hold too few points for an MFD: run more scales or seeds")
    k_crit = int(np.argmax(means))
    past = means[k_crit + 1 :]
    lowest_past = float(past.min() / means[k_crit]) if len(past) else 1.0
    u_centres, u_means = _binned(unloading, edges)
    shared = [(m, u) for c, m in zip(centres, means) for cu, u in zip(u_centres, u_means) if c == cu]
    return {
        "critical_accumulation_veh": float(centres[k_crit]),
        "peak_production_veh_km_h": float(means[k_crit]),
        "peak_accumulation_veh": float(loading[:, 0].max()),
        "region_storage_veh": site.region_storage_veh if storage_veh is None else storage_veh,
        "lowest_production_past_critical_share": lowest_past,
        "congested_branch": lowest_past < CONGESTED_SHARE,
        "unloading_over_loading_production": float(np.mean([u / m for m, u in shared])) if shared else None,
        "loading_bins": {"accumulation_veh": centres.tolist(), "production_veh_km_h": means.tolist()},
        "unloading_bins": {"accumulation_veh": u_centres.tolist(), "production_veh_km_h": u_means.tolist()},
    }


def write_site_mfd(mfd: SiteMFD, out: Path) -> tuple[Path, Path]:
    """``out/mfd.json`` (every run's series and the summary), ``out/mfd.md`` (its tables) and
    ``out/mfd.png``."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "site": {"name": mfd.site.name, "fingerprint": mfd.site.fingerprint(), "directory": str(mfd.site.directory)},
        "loading_version": LOADING_VERSION,
        "versions": versions(),
        "summary": mfd.summary,
        "runs": [_rounded(run.to_dict()) for run in mfd.runs],
    }
    fd, tmp = tempfile.mkstemp(prefix=".mfd-", dir=out)
    with os.fdopen(fd, "w") as fh:
        json.dump(doc, fh, separators=(",", ":"))
    os.replace(tmp, out / "mfd.json")
    fd, tmp = tempfile.mkstemp(prefix=".mfd-", dir=out)
    with os.fdopen(fd, "w") as fh:
        fh.write(mfd_markdown(mfd))
    os.replace(tmp, out / "mfd.md")
    return out / "mfd.json", _figure(mfd, out / "mfd.png")


def mfd_markdown(mfd: SiteMFD) -> str:
    """The loading runs and the MFD's summary as Markdown tables (what ``mfd.md`` holds)."""
    s = mfd.summary
    lines = [
        f"# MFD of {mfd.site.name} (site {mfd.site.fingerprint()})",
        "",
        "| demand scale | seed | vehicles | arrived | teleports | TTS [h] | peak accumulation [veh] "
        "| max production [veh-km/h] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in mfd.runs:
        lines.append(
            f"| {r.scale:g} | {r.seed} | {r.vehicles} | {r.arrived} | {r.teleports} | {r.tts_h:,.1f} | "
            f"{max(r.accumulation_veh):,.0f} | {max(r.production_veh_km_h):,.0f} |"
        )
    unloading = s["unloading_over_loading_production"]
    lines += [
        "",
        "| critical accumulation [veh] | peak production [veh-km/h] | region storage [veh] | congested branch | "
        "lowest production past critical | unloading / loading production |",
        "|---|---|---|---|---|---|",
        f"| {s['critical_accumulation_veh']:,.0f} | {s['peak_production_veh_km_h']:,.0f} "
        f"| {s['region_storage_veh']:,.0f} | "
        f"{'yes' if s['congested_branch'] else 'no'} | {s['lowest_production_past_critical_share']:.0%} of peak | "
        f"{'n/a' if unloading is None else f'{unloading:.2f}'} |",
        "",
        f"Accumulation and production by Edie's definitions every {mfd.runs[0].cycle_s:g} s; branches split at each "
        "run's peak accumulation (calibration/site_mfd.py). Regenerate: `perimeter-dual network mfd SITE --scales "
        f"{' '.join(f'{x:g}' for x in sorted({r.scale for r in mfd.runs}))} --seeds "
        f"{' '.join(str(x) for x in sorted({r.seed for r in mfd.runs}))} --out OUT`.",
        "",
    ]
    return "\n".join(lines)


def _rounded(value: Any) -> Any:
    """Series values to 0.001 (veh, veh-km/h, veh/h): what a figure or a fit can use."""
    if isinstance(value, float):
        return round(value, 3)
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


def _figure(mfd: SiteMFD, path: Path) -> Path:
    plt = pyplot()
    fig, (ax_p, ax_g, ax_t) = plt.subplots(1, 3, figsize=(15, 4.5))
    colours = plt.get_cmap("viridis")
    scales = sorted({run.scale for run in mfd.runs})
    for run in mfd.runs:
        colour = colours(scales.index(run.scale) / max(len(scales) - 1, 1))
        n, p, g = (np.asarray(x) for x in (run.accumulation_veh, run.production_veh_km_h, run.outflow_veh_h))
        peak = int(np.argmax(n))
        ax_p.scatter(n[: peak + 1], p[: peak + 1], s=8, color=colour)
        ax_p.scatter(n[peak + 1 :], p[peak + 1 :], s=8, facecolors="none", edgecolors=colour)
        ax_g.scatter(n, g, s=8, color=colour)
        ax_t.plot((np.asarray(run.time_s) - run.time_s[0]) / 3600.0, n, color=colour, linewidth=0.8)
    s = mfd.summary
    ax_p.plot(
        s["loading_bins"]["accumulation_veh"], s["loading_bins"]["production_veh_km_h"], "k-", label="loading (binned)"
    )
    ax_p.plot(
        s["unloading_bins"]["accumulation_veh"], s["unloading_bins"]["production_veh_km_h"], "k--", label="unloading"
    )
    ax_p.axvline(
        s["critical_accumulation_veh"],
        color="tab:red",
        linewidth=0.8,
        label=f"critical {s['critical_accumulation_veh']:.0f} veh",
    )
    ax_p.set(
        xlabel="accumulation [veh]", ylabel="production [veh-km/h]", title=f"{mfd.site.name}: MFD (filled: loading)"
    )
    ax_g.set(xlabel="accumulation [veh]", ylabel="vehicles leaving the region [veh/h]", title="outflow")
    ax_t.set(xlabel="time since start [h]", ylabel="accumulation [veh]", title="runs (colour: demand scale)")
    for scale in scales:
        ax_t.plot([], [], color=colours(scales.index(scale) / max(len(scales) - 1, 1)), label=f"x{scale:g}")
    ax_p.legend(fontsize=7)
    ax_t.legend(fontsize=7)
    return save_figure(fig, path)
