"""The held-out targets of a partition's calibration (issue 35): the calibrated multi-region
macro plant against the SUMO loading runs of the seed the MFD fits left out, per region and
scale.

Each loading run drives the site with every meter green; its macro counterpart is the
calibrated plant at the same demand scale with every gate and boundary open and no demand noise.
Per region, the targets are the vehicle-hours inside the region (SUMO: Edie's accumulation over
the run's cycles; macro: the plant's inside TTS) and the peak accumulation [veh]. The demand the
plant steps is the mean of the scale-1 runs of every seed (the held-out one included): what is
held out is the MFD's fit, not the demand.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from calibration.regions_calibrate import RegionsCalibration
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json

__all__ = ["heldout_markdown", "heldout_targets", "write_heldout"]


def _macro_run(calibration: RegionsCalibration, scale: float) -> tuple[np.ndarray, np.ndarray, str]:
    """The open plant at ``scale``: each region's inside vehicle-hours and peak, and its status."""
    plant = calibration.plant(demand_scale=scale)
    obs = plant.reset([0])
    peak = obs.region_accumulation_veh[0].copy()
    while not (np.all(obs.done) or np.any(obs.truncated)):
        obs = plant.step(None, None)
        peak = np.maximum(peak, obs.region_accumulation_veh[0])
    (summary,) = plant.summaries()
    return np.asarray(summary.tts_inside_h), peak, summary.status.value


def _error(macro: float, sumo: float) -> float | None:
    return (macro - sumo) / sumo if sumo > 0 else None


def heldout_targets(
    names: Sequence[str],
    runs_by_region: Sequence[Sequence[Any]],
    calibration: RegionsCalibration,
    *,
    heldout_seed: int | None = None,
) -> dict[str, Any]:
    """Per scale of the held-out seed's loading runs (``runs_by_region``: per region, its
    :class:`~micro.site_loading.LoadingRun` s; the default held-out seed is the largest, as
    :func:`~calibration.regions_calibrate.calibrate_regions` holds out) and region: SUMO's and
    the macro plant's inside vehicle-hours and peak accumulation, and the relative errors."""
    seeds = sorted({r.seed for r in runs_by_region[0]})
    held = seeds[-1] if heldout_seed is None else heldout_seed
    if held not in seeds:
        raise ValueError(f"the held-out seed {held} is not among the loading runs' seeds {seeds}")
    rows = []
    for scale in sorted({r.scale for r in runs_by_region[0] if r.seed == held}):
        inside, peak, status = _macro_run(calibration, scale)
        for r, (name, runs) in enumerate(zip(names, runs_by_region)):
            run = next(x for x in runs if x.seed == held and x.scale == scale)
            sumo_inside = float(np.sum(run.accumulation_veh)) * run.cycle_s / 3600.0
            sumo_peak = float(np.max(run.accumulation_veh))
            rows.append(
                {
                    "region": name,
                    "scale": float(scale),
                    "macro_status": status,
                    "inside_veh_h": {"sumo": sumo_inside, "macro": float(inside[r])},
                    "peak_veh": {"sumo": sumo_peak, "macro": float(peak[r])},
                    "inside_error": _error(float(inside[r]), sumo_inside),
                    "peak_error": _error(float(peak[r]), sumo_peak),
                }
            )
    return {"heldout_seed": int(held), "rows": rows}


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:+.0f} %"


def heldout_markdown(doc: dict[str, Any]) -> str:
    """The held-out targets as a table, a row per (scale, region)."""
    lines = [
        f"Held-out loading runs (seed {doc['heldout_seed']}, every meter green) against the calibrated macro "
        "plant (every gate and boundary open, no demand noise).",
        "",
        "| scale | region | inside SUMO [veh h] | inside macro [veh h] | error | peak SUMO [veh] | peak macro [veh] "
        "| error |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in doc["rows"]:
        cut = "" if row["macro_status"] == "completed" else f" ({row['macro_status']})"
        lines.append(
            f"| {row['scale']:g} | {row['region']} | {row['inside_veh_h']['sumo']:,.1f} "
            f"| {row['inside_veh_h']['macro']:,.1f}{cut} | {_percent(row['inside_error'])} "
            f"| {row['peak_veh']['sumo']:,.0f} | {row['peak_veh']['macro']:,.0f} | {_percent(row['peak_error'])} |"
        )
    return "\n".join(lines) + "\n"


def write_heldout(mfd: Any, calibration: RegionsCalibration, out: Any) -> str:
    """``out/regions_heldout.json`` and ``.md`` for a :class:`~calibration.regions_mfd.RegionsMFD`
    and its calibration; returns the table."""
    doc = heldout_targets([r.name for r in mfd.partition.regions], mfd.runs, calibration)
    table = heldout_markdown(doc)
    atomic_write_json(Path(out) / "regions_heldout.json", doc)
    atomic_write_bytes(Path(out) / "regions_heldout.md", table.encode())
    return table
