"""From loading runs to the calibration file the macro plant, the MPC and PI read."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from calibration.builders import Builders
from calibration.ensemble import EnsembleMember, fit_ensemble
from calibration.fit import FORMS, FitResult, MFDSamples, choose_model, fit_all, forms_table_lines
from calibration.loading import LoadingPlan, pi_loading_jobs, run_loading, samples_from_runs
from calibration.receiving import ReceivingFit, fit_hysteresis_by_simulation, fit_receiving_by_simulation, replay_loss
from calibration.targets import heldout_fidelity, target_verdicts
from macro.calibration_file import placeholder_region_model, write_calibration
from macro.mfd import mfd_from_dict
from macro.ntm import RegionModel
from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.versions import versions

__all__ = [
    "build_region_model",
    "calibrate",
    "check_calibratable",
    "ensemble_markdown",
    "fit_markdown",
    "plot_calibration",
]


def build_region_model(best: FitResult, samples: MFDSamples, provenance: str, scenario: Scenario) -> RegionModel:
    """The fitted MFD and trip length, with the placeholder's receiving parameters on the scenario's
    site (fitted next; on another grid they start from its storage, not the study grid's)."""
    trip_length = samples.trip_length_km
    if not (math.isfinite(trip_length) and trip_length > 0):
        raise ValueError("the loading runs measured no positive production: cannot estimate the trip length")
    return replace(placeholder_region_model(scenario), mfd=best.mfd, trip_length_km=trip_length, provenance=provenance)


def check_calibratable(plan: LoadingPlan) -> None:
    """Refuse, before any run, a plan whose runs cannot give an MFD (ValueError saying why)."""
    if plan.mode == "meso":
        raise ValueError(
            "calibrate --mode meso (LoadingPlan.mode 'meso'): SUMO's mesoscopic mode does not measure "
            "production (reading edge speeds changes meso's own dynamics), so no MFD can be fitted from "
            "meso runs; calibrate from --mode micro"
        )


def calibrate(
    scenario: Scenario,
    plan: LoadingPlan,
    *,
    builders: Builders,
    out: str | Path,
    cache_dir: str | Path,
    workers: int = 2,
    timeout_s: float | None = None,
    figures_dir: str | Path | None = None,
    receiving_evaluations: int = 300,
    ensemble_members: int = 8,
    hysteresis: str | None = None,
) -> dict[str, Any]:
    """Run (or reuse) the loading runs, fit, choose, and write the calibration file ``out``.

    Stage 1: NPC and fixed-rate loading runs -> the MFD (form chosen by held-out error) and the
    trip length. Stage 2: PI runs at the fitted critical accumulation; then the receiving
    parameters and the MFD's level by replaying the fitting seeds' runs on the macro plant
    (at most ``receiving_evaluations`` replays of all of them); with ``hysteresis`` (its memory:
    "peak" or "fading", :data:`calibration.receiving.HYSTERESIS_MEMORIES`), also an unloading
    branch (:class:`macro.ntm.Hysteresis`, half as many replays) on the better of the two. The
    held-out seeds' replay loss chooses the structure. (The shipped calibration was made without
    the unloading branch; with it the same plan chooses it: see ``docs/results/calibration-hysteresis``.)

    ``builders``: the composition root's (:data:`perimeter_dual.experiments.factory.BUILDERS`),
    which build every plant and controller of the loading runs and the replays.
    Stage 3: ``ensemble_members`` bootstrap refits (:func:`calibration.ensemble.fit_ensemble`,
    each with a third of ``receiving_evaluations``), stored with the point model; every model's
    held-out TTS errors on the held-out seeds' loading runs are in ``fit["heldout_tts_error"]``, the
    point model's verdict on each sim-to-sim target (:data:`calibration.targets.TARGETS`) in
    ``fit["heldout_targets"]``.
    """
    check_calibratable(plan)
    loading = partial(
        run_loading, scenario, builders=builders, cache_dir=cache_dir, workers=workers, timeout_s=timeout_s
    )
    runs = loading(plan)
    samples = samples_from_runs(runs, scenario.control_cycle_s)
    heldout = sorted({g for g in samples.group if int(g.split("/")[1]) in plan.heldout_seeds})
    results = fit_all(samples, heldout)
    best = choose_model(results)
    train = samples.select(~np.isin(samples.group, heldout))
    all_runs = [*runs, *loading(None, jobs=pi_loading_jobs(scenario, plan, best.critical_accumulation_veh))]
    fit_seeds = [s for s in plan.seeds if s not in plan.heldout_seeds]
    shape = build_region_model(best, train, provenance="", scenario=scenario)
    receiving, structures = _fit_receiving_structures(
        shape, all_runs, fit_seeds, plan.heldout_seeds, builders, receiving_evaluations, hysteresis
    )
    model = replace(receiving.model, provenance=_provenance(plan, len(all_runs)))
    fit = _fit_record(plan, results, best, model, receiving, samples, train, all_runs)
    fit["receiving_structures"] = structures
    fit.update(_heldout_scores(model, all_runs, plan.heldout_seeds, builders))
    ensemble = fit_ensemble(
        scenario,
        best.form,
        samples,
        all_runs,
        fit_seeds,
        plan.heldout_seeds,
        members=ensemble_members,
        builders=builders,
        receiving_evaluations=max(1, receiving_evaluations // 3),
        start=model,
    )
    path = write_calibration(
        out, scenario, model, fit=fit, versions=versions(), ensemble=[m.to_dict() for m in ensemble]
    )
    figure = None
    if figures_dir is not None:
        figure = plot_calibration(
            samples, results, best, Path(figures_dir) / "calibration_mfd.png", hysteresis=fit["hysteresis"]
        )
    return {
        "path": str(path),
        "model": model,
        "fit": fit,
        "ensemble": ensemble,
        "figure": None if figure is None else str(figure),
    }


def _heldout_scores(
    model: RegionModel, runs: Sequence[tuple[dict[str, Any], dict[str, Any]]], seeds: Sequence[int], builders: Builders
) -> dict[str, Any]:
    """The model's mean TTS error per run kind on the held-out seeds and its verdict on each
    sim-to-sim target (:data:`calibration.targets.TARGETS`)."""
    fidelity = heldout_fidelity(model, runs, seeds, builders)
    return {
        "heldout_tts_error": {kind: f.mean_error for kind, f in fidelity.items()},
        "heldout_targets": target_verdicts(fidelity),
    }


def _fit_receiving_structures(
    shape: RegionModel,
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]],
    fit_seeds: Sequence[int],
    heldout_seeds: Sequence[int],
    builders: Builders,
    evaluations: int,
    hysteresis: str | None = None,
) -> tuple[ReceivingFit, dict[str, dict[str, float]]]:
    """Fit every receiving structure on the fitting seeds (inner-separate starting from the shared
    fit; with ``hysteresis``, "hysteresis": the better of the two with an unloading branch whose
    memory is ``hysteresis``) and
    keep the one whose replay of the held-out seeds' runs (NPC, fixed rate and PI together) has
    the lowest loss; returns it and each structure's fit and held-out loss."""
    fits = {
        "shared": fit_receiving_by_simulation(shape, runs, fit_seeds, builders=builders, max_evaluations=evaluations)
    }
    fits["inner-separate"] = fit_receiving_by_simulation(
        shape,
        runs,
        fit_seeds,
        builders=builders,
        max_evaluations=evaluations,
        structure="inner-separate",
        start=fits["shared"].model,
    )
    if hysteresis:
        base = min(fits.values(), key=lambda f: f.loss)
        branch = fit_hysteresis_by_simulation(
            base.model, runs, fit_seeds, builders=builders, max_evaluations=max(1, evaluations // 2), memory=hysteresis
        )
        fits["hysteresis"] = replace(branch, completion_factor=base.completion_factor)
    scores = {
        name: {"fit_loss": f.loss, "heldout_loss": replay_loss(f.model, runs, heldout_seeds, builders)}
        for name, f in fits.items()
    }
    chosen = min(scores, key=lambda name: scores[name]["heldout_loss"])
    return fits[chosen], {name: {**score, "chosen": name == chosen} for name, score in scores.items()}


def _provenance(plan: LoadingPlan, n_runs: int) -> str:
    return (
        f"calibrated from {n_runs} {plan.mode} loading runs (scales {list(plan.scales)}, "
        f"seeds {list(plan.seeds)}, held out {list(plan.heldout_seeds)}); MFD form chosen by held-out RMSE, "
        f"receiving capacity and MFD level by macro replay of the fitting seeds, the receiving structure "
        f"by the replay of the held-out seeds"
    )


def _fit_record(
    plan: LoadingPlan,
    results: list[FitResult],
    best: FitResult,
    model: RegionModel,
    receiving: ReceivingFit,
    samples: MFDSamples,
    train: MFDSamples,
    runs: Sequence[tuple[dict[str, Any], dict[str, Any]]],
) -> dict[str, Any]:
    """What the calibration file keeps of the fit: every form, the chosen one, the receiving fit,
    the samples' own peak, scatter and hysteresis, the plan and every loading run's outcome."""
    return {
        "chosen_form": best.form,
        "forms": [r.to_dict() for r in results],
        "critical_accumulation_veh": best.critical_accumulation_veh,
        "capacity_veh_h": model.mfd.capacity_veh_h,
        "sample_fit_capacity_veh_h": best.capacity_veh_h,
        "trip_length_km": model.trip_length_km,
        "receiving": receiving.to_dict(),
        "peak_production_accumulation_veh": _peak_production_accumulation(samples),
        "scatter_sigma": _scatter_sigma(best, train),
        "hysteresis": _hysteresis(best, samples),
        "plan": asdict(plan),
        "n_samples": int(samples.accumulation_veh.size),
        "loading_runs": [
            {"job": job, "tts_h": rec["tts_h"], "status": rec["status"], "teleports": rec["teleports"]}
            for job, rec in runs
        ],
    }


def _peak_production_accumulation(samples: MFDSamples, bins: int = 30) -> float:
    """The accumulation bin of highest mean production in the samples (micro's own peak)."""
    n, p = samples.accumulation_veh, samples.production_veh_km_h
    edges = np.linspace(0, np.quantile(n, 0.99), bins + 1)
    idx = np.clip(np.digitize(n, edges) - 1, 0, bins - 1)
    counts = np.bincount(idx, minlength=bins)
    means = np.bincount(idx, weights=p, minlength=bins) / np.maximum(counts, 1)
    means[counts < 3] = -np.inf
    k = int(np.argmax(means))
    return float(0.5 * (edges[k] + edges[k + 1]))


def _scatter_sigma(best: FitResult, samples: MFDSamples) -> float:
    """Std of log(observed / fitted) completion where the fit is well above zero: the noise model."""
    fitted = best.mfd.trip_completion_veh_h(samples.accumulation_veh)
    ok = (fitted > 0.1 * best.capacity_veh_h) & (samples.completion_veh_h > 0)
    return float(np.std(np.log(samples.completion_veh_h[ok] / fitted[ok]))) if ok.any() else 0.0


def _hysteresis(best: FitResult, samples: MFDSamples) -> dict[str, Any]:
    """The loading and the unloading branch: each fitted on its own with the chosen form, and the
    mean residual of each against the chosen fit [veh/h] (a capacity drop shows as a gap)."""
    resid = samples.completion_veh_h - best.mfd.trip_completion_veh_h(samples.accumulation_veh)
    out: dict[str, Any] = {}
    for name, mask in (("loading", ~samples.unloading), ("unloading", samples.unloading)):
        out[f"{name}_mean_residual_veh_h"] = float(resid[mask].mean()) if mask.any() else float("nan")
        if np.count_nonzero(mask) < 20:
            continue
        try:
            mfd = FORMS[best.form](samples.accumulation_veh[mask], samples.completion_veh_h[mask])
        except ValueError:
            continue
        out[name] = {
            "mfd": mfd.to_dict(),
            "critical_accumulation_veh": float(mfd.critical_accumulation_veh),
            "capacity_veh_h": float(mfd.capacity_veh_h),
            "samples": int(np.count_nonzero(mask)),
        }
    return out


def plot_calibration(
    samples: MFDSamples,
    results: list[FitResult],
    best: FitResult,
    path: str | Path,
    hysteresis: dict[str, Any] | None = None,
) -> Path:
    """The samples (loading and unloading coloured) with every fitted form, the chosen one bold,
    and the chosen form fitted to each branch on its own (dashed, from ``hysteresis``)."""
    fig, ax = pyplot().subplots(figsize=(7, 4.5))
    load = ~samples.unloading
    ax.scatter(
        samples.accumulation_veh[load], samples.completion_veh_h[load], s=6, c="tab:blue", alpha=0.5, label="loading"
    )
    ax.scatter(
        samples.accumulation_veh[~load], samples.completion_veh_h[~load], s=6, c="tab:red", alpha=0.5, label="unloading"
    )
    grid = np.linspace(0, samples.accumulation_veh.max() * 1.05, 400)
    for r in results:
        ax.plot(
            grid,
            r.mfd.trip_completion_veh_h(grid),
            lw=2.5 if r is best else 1.0,
            label=f"{r.form}: held-out RMSE {r.heldout_rmse_veh_h:.0f} veh/h" + (" (chosen)" if r is best else ""),
        )
    for name, colour in (("loading", "tab:blue"), ("unloading", "tab:red")):
        branch = (hysteresis or {}).get(name)
        if branch is not None:
            mfd = mfd_from_dict(branch["mfd"])
            ax.plot(grid, mfd.trip_completion_veh_h(grid), ls="--", color=colour, lw=1.5, label=f"{name} branch fit")
    ax.axvline(best.critical_accumulation_veh, color="k", ls=":", lw=1)
    ax.set_xlabel("accumulation N [veh]")
    ax.set_ylabel("trip completion G(N) [veh/h]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def fit_markdown(fit: dict[str, Any], mode: str) -> str:
    """The calibration file's fit as a Markdown table: every MFD form, the chosen one marked."""
    lines = forms_table_lines(fit)
    lines.append(
        f"{mode} production peaks at N = {fit['peak_production_accumulation_veh']:.0f} veh; "
        f"trip length {fit['trip_length_km']:.3f} km"
    )
    structures = fit.get("receiving_structures", {})
    if structures:
        scores = ", ".join(
            f"{name} {s['heldout_loss']:.4f}{' (chosen)' if s['chosen'] else ''}" for name, s in structures.items()
        )
        lines.append(f"receiving structure by held-out replay loss: {scores}")
    return "\n".join(lines)


def ensemble_markdown(model: RegionModel, point_error: dict[str, float], ensemble: Sequence[EnsembleMember]) -> str:
    """The point model and every ensemble member: critical accumulation, capacity, held-out TTS errors."""
    kinds = list(point_error)
    lines = [
        "| model | drawn seeds | N_crit [veh] | capacity [veh/h] | " + " | ".join(kinds) + " |",
        "|" + "---|" * (4 + len(kinds)),
    ]

    def row(name: str, seeds: str, model: RegionModel, errors: dict[str, float]) -> str:
        cells = [f"{100 * errors[k]:+.1f}%" if k in errors else "-" for k in kinds]
        mfd = model.mfd
        return (
            f"| {name} | {seeds} | {mfd.critical_accumulation_veh:.0f} | {mfd.capacity_veh_h:.0f} | "
            + " | ".join(cells)
            + " |"
        )

    lines.append(row("point model", "all fitting seeds", model, point_error))
    lines += [
        row(f"member {k}", " ".join(map(str, m.drawn_seeds)), m.model, m.heldout_error) for k, m in enumerate(ensemble)
    ]
    return "\n".join(lines)
