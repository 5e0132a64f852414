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

from calibration.loading import LoadingPlan, loading_episode, loading_jobs, pi_loading_jobs, run_loading
from macro.calibration_file import load_region_model, read_calibration, resolve_calibration
from perimeter_dual.core.scenario import Scenario

__all__ = ["validate", "validation_markdown"]


def validate(
    scenario: Scenario,
    calibration: str | Path,
    *,
    seeds: Sequence[int],
    mode: str = "micro",
    controllers: Sequence[str] = ("npc", "pi"),
    cache_dir: str | Path,
    workers: int = 2,
    timeout_s: float | None = None,
) -> dict[str, Any]:
    """TTS on the SUMO plant (``mode``) and the calibrated macro plant, per controller and seed."""
    calibration = str(resolve_calibration(calibration).resolve())
    doc = read_calibration(calibration)
    setpoint = load_region_model(calibration, scenario).critical_accumulation_veh
    plan = LoadingPlan(scales=(1.0,), seeds=tuple(seeds), fixed_rates_veh_h=(), heldout_seeds=(), mode=mode)
    # the same jobs as the calibration's own loading runs at the scenario's demand: shared cache
    by_controller = {"npc": loading_jobs(scenario, plan), "pi": pi_loading_jobs(scenario, plan, setpoint)}
    unknown = sorted(set(controllers) - set(by_controller))
    if unknown:
        raise ValueError(f"validate: controllers {unknown} not supported; allowed: {sorted(by_controller)}")
    jobs = [job for c in controllers for job in by_controller[c]]
    sumo = run_loading(scenario, None, jobs=jobs, cache_dir=cache_dir, workers=workers, timeout_s=timeout_s)
    rows = []
    for job, record in sumo:
        macro = loading_episode({**job, "mode": "macro", "plant_calibration": calibration})
        rows.append(
            {
                "controller": job["controller"],
                "seed": job["seed"],
                "reference_tts_h": record["tts_h"],
                "macro_tts_h": macro["tts_h"],
                "relative_error": macro["tts_h"] / record["tts_h"] - 1.0,
                "reference_status": record["status"],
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
    return {
        "mode": mode,
        "rows": rows,
        "mean_abs_relative_error": per_controller,
        "relative_error_of_mean": mean_error,
        "critical_accumulation_veh": fit.get("critical_accumulation_veh"),
        "peak_production_accumulation_veh": fit.get("peak_production_accumulation_veh"),
    }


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
    lines.append("")
    lines.append(
        f"critical accumulation of the calibration: {result['critical_accumulation_veh']:.0f} veh; "
        f"{mode} production peaks at {result['peak_production_accumulation_veh']:.0f} veh"
    )
    return "\n".join(lines) + "\n"
