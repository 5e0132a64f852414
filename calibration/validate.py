"""Validation across fidelity: does the calibrated macro plant predict the SUMO plant?

On seeds not used for fitting, the same controllers (NPC, and PI with the calibration's
set-point) run on the SUMO plant and on the calibrated macro plant; the relative TTS error
per controller is the package's headline sim-to-sim gap. Each row holds the reference plant's
TTS (``reference_tts_h``, the plant named by ``mode``) and the calibrated macro plant's
(``macro_tts_h``).
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from calibration.builders import Builders
from calibration.loading import LoadingPlan, loading_episode, loading_jobs, pi_loading_jobs, run_loading
from macro.calibration_file import calibration_path, load_region_model, read_calibration
from perimeter_dual.core.fidelity import (
    TrajectoryGap,
    gap_cells,
    gap_header,
    mean_gap,
    plot_trajectory_overlay,
    trajectory_gap,
)
from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.scenario import Scenario

__all__ = ["plot_validation", "validate", "validation_markdown"]


def validate(
    scenario: Scenario,
    calibration: str | Path,
    *,
    builders: Builders,
    seeds: Sequence[int],
    mode: str = "micro",
    controllers: Sequence[str] = ("npc", "pi"),
    cache_dir: str | Path,
    workers: int = 2,
    timeout_s: float | None = None,
    figures_dir: str | Path | None = None,
) -> dict[str, Any]:
    """TTS on the SUMO plant (``mode``) and the calibrated macro plant, per controller and seed.

    With ``figures_dir``: ``validation_accumulation.png``, the accumulation over time of both
    plants under the same controller and trips, one panel per controller. ``builders``: the
    composition root's (:data:`perimeter_dual.experiments.factory.BUILDERS`).
    """
    calibration = str(calibration_path(calibration).resolve())
    doc = read_calibration(calibration)
    setpoint = load_region_model(calibration, scenario).critical_accumulation_veh
    plan = LoadingPlan(scales=(1.0,), seeds=tuple(seeds), fixed_rates_veh_h=(), heldout_seeds=(), mode=mode)
    # the same jobs as the calibration's own loading runs at the scenario's demand: shared cache
    by_controller = {"npc": loading_jobs(scenario, plan), "pi": pi_loading_jobs(scenario, plan, setpoint)}
    unknown = sorted(set(controllers) - set(by_controller))
    if unknown:
        raise ValueError(f"validate: controllers {unknown} not supported; allowed: {sorted(by_controller)}")
    jobs = [job for c in controllers for job in by_controller[c]]
    sumo = run_loading(
        scenario, None, jobs=jobs, builders=builders, cache_dir=cache_dir, workers=workers, timeout_s=timeout_s
    )
    rows = []
    pairs = []
    for job, record in sumo:
        same_trips = {k: v for k, v in job.items() if k != "meso"}  # the macro plant has no meso parameters
        macro = loading_episode({**same_trips, "mode": "macro", "plant_calibration": calibration}, builders)
        pairs.append((job, record, macro))
        gap = trajectory_gap(EpisodeRecord.from_json(record), EpisodeRecord.from_json(macro))
        rows.append(
            {
                "controller": job["controller"],
                "seed": job["seed"],
                "reference_tts_h": record["tts_h"],
                "macro_tts_h": macro["tts_h"],
                "relative_error": macro["tts_h"] / record["tts_h"] - 1.0,
                "reference_status": record["status"],
                "trajectory": gap.to_dict(),
            }
        )
    per_controller = {
        c: statistics.mean(abs(r["relative_error"]) for r in rows if r["controller"] == c) for c in controllers
    }
    # the error of the mean TTS over the held-out seeds: what a deterministic fluid model predicts
    mean_error = {
        c: statistics.mean(r["macro_tts_h"] for r in rows if r["controller"] == c)
        / statistics.mean(r["reference_tts_h"] for r in rows if r["controller"] == c)
        - 1.0
        for c in controllers
    }
    fit = doc.get("fit", {})
    figure = None
    if figures_dir is not None:
        figure = str(plot_validation(pairs, list(controllers), mode, Path(figures_dir) / "validation_accumulation.png"))
        _plot_trajectories(pairs, controllers, mode, Path(figures_dir))
    return {
        "figure": figure,
        "trajectory": _mean_trajectory(rows, controllers),
        "mode": mode,
        "rows": rows,
        "mean_abs_relative_error": per_controller,
        "relative_error_of_mean": mean_error,
        "critical_accumulation_veh": fit.get("critical_accumulation_veh"),
        "peak_production_accumulation_veh": fit.get("peak_production_accumulation_veh"),
    }


def _mean_trajectory(rows: Sequence[dict[str, Any]], controllers: Sequence[str]) -> dict[str, dict[str, float]]:
    """Per controller, the trajectory gap's mean over the held-out seeds (see :func:`mean_gap`)."""
    return {c: mean_gap([TrajectoryGap(**r["trajectory"]) for r in rows if r["controller"] == c]) for c in controllers}


def _plot_trajectories(pairs, controllers: Sequence[str], mode: str, folder: Path) -> None:
    """``validation_trajectory_<controller>.png``: the overlay of both plants under each controller."""
    for c in controllers:
        episodes = [
            (EpisodeRecord.from_json(r), EpisodeRecord.from_json(m)) for job, r, m in pairs if job["controller"] == c
        ]
        title = f"{c}: {mode} (solid) and the calibrated macro model (dashed), held-out seeds"
        plot_trajectory_overlay(episodes, title, folder / f"validation_trajectory_{c}.png", (mode, "calibrated macro"))


def plot_validation(
    pairs: Sequence[tuple[dict[str, Any], dict[str, Any], dict[str, Any]]],
    controllers: Sequence[str],
    mode: str,
    path: Path,
) -> Path:
    """Accumulation over time, reference plant (solid) and calibrated macro plant (dashed), per controller."""
    fig, axes = pyplot().subplots(1, len(controllers), figsize=(5.5 * len(controllers), 4), squeeze=False)
    colours = pyplot().rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, controller in zip(axes[0], controllers, strict=True):
        for k, (job, reference, macro) in enumerate(p for p in pairs if p[0]["controller"] == controller):
            colour = colours[k % len(colours)]
            for record, style, label in ((reference, "-", mode), (macro, "--", "calibrated macro")):
                series = record["series"]
                hours = [t / 3600.0 for t in series["time_s"]]
                ax.plot(hours, series["accumulation_veh"], ls=style, color=colour, label=f"{label}, seed {job['seed']}")
        ax.set_title(f"{controller}: {mode} vs calibrated macro")
        ax.set_xlabel("time [h]")
        ax.set_ylabel("accumulation N [veh]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, path)


def validation_markdown(result: dict[str, Any]) -> str:
    mode = result["mode"]
    lines = [
        f"| controller | seed | {mode} TTS [h] | calibrated macro TTS [h] | error |",
        "|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['controller']} | {r['seed']} | {r['reference_tts_h']:.0f} | {r['macro_tts_h']:.0f} "
            f"| {100 * r['relative_error']:+.1f}% |"
        )
    for c, e in result["mean_abs_relative_error"].items():
        lines.append(f"| {c} | mean abs | | | {100 * e:.1f}% |")
    for c, e in result.get("relative_error_of_mean", {}).items():
        rows = [r for r in result["rows"] if r["controller"] == c]
        sumo = statistics.mean(r["reference_tts_h"] for r in rows)
        macro = statistics.mean(r["macro_tts_h"] for r in rows)
        lines.append(f"| {c} | mean TTS | {sumo:.0f} | {macro:.0f} | {100 * e:+.1f}% |")
    lines += ["", *_trajectory_markdown(result, mode), ""]
    lines.append(
        f"critical accumulation of the calibration: {result['critical_accumulation_veh']:.0f} veh; "
        f"{mode} production peaks at {result['peak_production_accumulation_veh']:.0f} veh"
    )
    return "\n".join(lines) + "\n"


def _trajectory_markdown(result: dict[str, Any], mode: str) -> list[str]:
    """The trajectory-fidelity table of a validation: per controller, the mean over the held-out seeds."""
    header = ["controller", *gap_header(mode, "calibrated macro")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += [f"| {c} | " + " | ".join(gap_cells(m)) + " |" for c, m in result.get("trajectory", {}).items()]
    return lines
