"""Calibrating SUMO's meso mode against micro: the middle rung between macro and micro.

At SUMO's own meso parameters the default scenario barely congests (no control: about
1,200-1,500 h on meso against 3,800-5,100 h on micro). Three parameters are fitted
(:class:`micro.meso.MesoParameters`): ``free`` multiplies SUMO's free-free and free-jam headways
(how fast uncongested traffic discharges: what PI meets), ``jam`` the jam-free and jam-jam ones
(how a jammed segment discharges: what no control meets), and ``jam_threshold`` is the occupancy
above which a segment counts as jammed (SUMO's own speed rule, -1, counts segments jammed early:
at the same headways an occupancy of 0.3 congests less than it does, and meso's critical
accumulation under it is about 18 % below micro's).

A grid search over the three on the fitting seeds minimises the sum of three squared relative
errors: meso's mean TTS against micro's for no control and for PI (the same trips on both), and
meso's critical accumulation against micro's (the shipped macro calibration's), meso's MFD fitted
from its loading runs exactly as micro's is (:func:`calibration.fit.fit_all`). Held-out data judge
the choice: the held-out seeds' mean TTS per controller (target: within 10 %), and the critical
accumulation of loading runs on other seeds than the fit's (target: within 10 %).

Every episode is a loading job (:mod:`calibration.loading`) cached on disk and keyed by
everything that made it, the meso parameters included, so an interrupted calibration resumes
and a changed grid reruns only what is new. PI runs at micro's critical accumulation on both
plants (the set-point the package's PI uses).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from calibration.builders import Builders
from calibration.fit import choose_model, fit_all
from calibration.loading import LoadingPlan, loading_job, loading_jobs, run_loading, samples_from_runs
from micro.meso import MESO_FILE_FORMAT, MESO_FILE_VERSION, SUMO_DEFAULTS, MesoParameters, is_jam_threshold
from perimeter_dual.core.paired import paired_difference
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import atomic_write_json

__all__ = [
    "MESO_TARGET_NCRIT_ERROR",
    "MESO_TARGET_TTS_ERROR",
    "MesoFitPlan",
    "calibrate_meso",
    "episode_jobs",
    "error_interval",
    "format_interval",
    "meso_critical_accumulation",
    "meso_markdown",
    "meso_parameters",
    "tts_by_controller",
    "tts_errors",
    "write_meso_file",
]

#: The issue's targets: held-out mean TTS per controller and critical accumulation within 10 % of micro's.
MESO_TARGET_TTS_ERROR = 0.10
MESO_TARGET_NCRIT_ERROR = 0.10
_CONTROLLERS = ("npc", "pi")
#: A grid point's coordinates, in :func:`meso_parameters`'s order.
_FACTORS = ("free", "jam", "jam_threshold", "recheck_s")
#: Meso's loading runs for its MFD: no control and 150 veh/h at 0.75 and 1 x the demand, seeds 1-4 (4 held out).
_MESO_LOADING = LoadingPlan(scales=(0.75, 1.0), seeds=(1, 2, 3, 4), heldout_seeds=(4,), mode="meso")
#: The check of the chosen parameters' MFD: the same loading runs on seeds 5-8, none of them fitted.
_MESO_CHECK_LOADING = LoadingPlan(scales=(0.75, 1.0), seeds=(5, 6, 7, 8), heldout_seeds=(8,), mode="meso")


@dataclass(frozen=True)
class MesoFitPlan:
    """What the meso calibration runs: the grid of ``free_factors`` x ``jam_factors`` x
    ``jam_thresholds`` (occupancy in (0, 1), or -1: SUMO's speed rule) x ``rechecks_s`` (meso's
    retry interval after a full segment [s], 0: SUMO's default), each point on
    ``fit_seeds`` (no control and PI on both plants) and on meso loading runs (``loading``:
    scales, seeds, fixed rates, held-out seeds) for its MFD; then the held-out check of the
    chosen point: ``heldout_seeds`` and the loading runs of ``check_loading`` (other seeds)."""

    fit_seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    heldout_seeds: tuple[int, ...] = (6, 7, 8, 9, 10)
    free_factors: tuple[float, ...] = (1.0, 1.15)
    jam_factors: tuple[float, ...] = (2.2, 2.4, 2.6, 2.8)
    jam_thresholds: tuple[float, ...] = (0.4, 0.45)
    rechecks_s: tuple[float, ...] = (0.0,)
    loading: LoadingPlan = field(default_factory=lambda: _MESO_LOADING)
    check_loading: LoadingPlan = field(default_factory=lambda: _MESO_CHECK_LOADING)

    def __post_init__(self) -> None:
        for name in ("fit_seeds", "heldout_seeds"):
            seeds = getattr(self, name)
            if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
                raise ValueError(f"MesoFitPlan.{name} must be non-negative integers; got {seeds!r}")
        if set(self.fit_seeds) & set(self.heldout_seeds):
            raise ValueError(
                f"MesoFitPlan: fit_seeds and heldout_seeds overlap: {self.fit_seeds}, {self.heldout_seeds}"
            )
        for name in ("free_factors", "jam_factors"):
            factors = getattr(self, name)
            if not factors or any(not (isinstance(f, (int, float)) and math.isfinite(f) and f > 0) for f in factors):
                raise ValueError(f"MesoFitPlan.{name} must be finite numbers > 0; got {factors!r}")
        if not self.jam_thresholds or not all(is_jam_threshold(t) for t in self.jam_thresholds):
            raise ValueError(f"MesoFitPlan.jam_thresholds must be -1 or in (0, 1); got {self.jam_thresholds!r}")
        if not self.rechecks_s or any(
            isinstance(r, bool) or not (isinstance(r, (int, float)) and math.isfinite(r) and r >= 0)
            for r in self.rechecks_s
        ):
            raise ValueError(f"MesoFitPlan.rechecks_s must be finite numbers >= 0; got {self.rechecks_s!r}")
        for name in ("loading", "check_loading"):
            if getattr(self, name).mode != "meso":
                raise ValueError(f"MesoFitPlan.{name}.mode must be 'meso'; got {getattr(self, name).mode!r}")
        if set(self.loading.seeds) & set(self.check_loading.seeds):
            raise ValueError(
                f"MesoFitPlan: loading and check_loading seeds overlap: "
                f"{self.loading.seeds}, {self.check_loading.seeds}"
            )


def meso_parameters(free: float, jam: float, jam_threshold: float = -1.0, recheck_s: float = 0.0) -> MesoParameters:
    """The grid's point: SUMO's own meso parameters with the headway factors ``free`` and ``jam``,
    the segment's ``jam_threshold`` (occupancy; -1: SUMO's speed rule) and ``recheck_s``."""
    scaled = SUMO_DEFAULTS.scaled_headways(free, jam)
    return MesoParameters(**{**scaled.to_dict(), "jam_threshold": jam_threshold, "recheck_s": recheck_s})


def episode_jobs(
    scenario: Scenario, mode: str, seeds: Sequence[int], setpoint_veh: float, meso: MesoParameters | None
) -> list[dict[str, Any]]:
    """The calibration's TTS episodes as loading jobs (:func:`calibration.loading.loading_job`): no
    control and PI (at ``setpoint_veh`` [veh]) on each of ``seeds``, on plant ``mode`` ("micro" or
    "meso"), keyed by the meso parameters ``meso`` (None: the plant's own). A no-control episode is
    the loading run at scale 1 of the same seed: one job. Run them with :func:`run_loading`."""
    return [
        loading_job(scenario, mode, seed, controller, pi_setpoint_veh=setpoint_veh, meso=meso)
        for controller, seed in itertools.product(_CONTROLLERS, seeds)
    ]


def tts_by_controller(runs: Sequence[tuple[dict[str, Any], dict[str, Any]]]) -> dict[str, dict[int, float]]:
    """The TTS [h] of :func:`episode_jobs`' runs (``(job, record)`` pairs, as :func:`run_loading`
    returns them), per controller ("npc", "pi") and seed."""
    out: dict[str, dict[int, float]] = {c: {} for c in _CONTROLLERS}
    for job, record in runs:
        out[job["controller"]][int(job["seed"])] = float(record["tts_h"])
    return out


def tts_errors(meso: dict[str, dict[int, float]], micro: dict[str, dict[int, float]]) -> dict[str, float]:
    """The relative error of meso's mean TTS against micro's, per controller ("npc", "pi"), on the
    seeds meso ran (both as :func:`tts_by_controller` returns them; micro must hold those seeds)."""
    return {
        c: float(np.mean([meso[c][s] for s in meso[c]]) / np.mean([micro[c][s] for s in meso[c]]) - 1.0)
        for c in _CONTROLLERS
    }


def error_interval(meso: dict[Any, float], micro: dict[Any, float]) -> tuple[float, float]:
    """The 95 % interval of meso's relative TTS error against micro's on the seeds meso ran: their
    difference paired by seed (Student t) as a share of micro's mean there; NaN with one seed."""
    d = paired_difference({int(s): v for s, v in meso.items()}, {int(s): micro[s] for s in meso})
    return d.low_h / d.reference_mean_h, d.high_h / d.reference_mean_h


def meso_critical_accumulation(scenario: Scenario, plan: LoadingPlan, meso: MesoParameters, run: Any) -> dict[str, Any]:
    """Meso's MFD from its loading runs (``plan``; ``run``: :func:`run_loading` with its cache
    bound), fitted and chosen as micro's is: its form, critical accumulation and run count."""
    jobs = loading_jobs(scenario, plan, meso)
    samples = samples_from_runs(run(None, jobs=jobs), scenario.control_cycle_s)
    heldout = sorted({g for g in samples.group if int(g.split("/")[1]) in plan.heldout_seeds})
    best = choose_model(fit_all(samples, heldout))
    return {"form": best.form, "critical_accumulation_veh": best.critical_accumulation_veh, "runs": len(jobs)}


def _grid_point(
    scenario: Scenario,
    plan: MesoFitPlan,
    point: tuple[float, float, float, float],
    micro: dict[str, dict[int, float]],
    setpoint_veh: float,
    run: Any,
) -> dict[str, Any]:
    """The grid's ``point`` (free, jam, jam threshold, recheck) on the fitting data: its TTS errors, its
    MFD's critical accumulation and error, and the loss (the sum of the three squared errors)."""
    params = meso_parameters(*point)
    tts = tts_by_controller(run(None, jobs=episode_jobs(scenario, "meso", plan.fit_seeds, setpoint_veh, params)))
    errors = tts_errors(tts, micro)
    ncrit = meso_critical_accumulation(scenario, plan.loading, params, run)["critical_accumulation_veh"]
    errors["critical_accumulation"] = ncrit / setpoint_veh - 1.0
    return {
        **dict(zip(_FACTORS, point, strict=True)),
        "fit_errors": errors,
        "critical_accumulation_veh": ncrit,
        "loss": sum(e * e for e in errors.values()),
    }


def calibrate_meso(
    scenario: Scenario,
    plan: MesoFitPlan,
    *,
    builders: Builders,
    micro_critical_accumulation_veh: float,
    cache_dir: str | Path,
    workers: int = 2,
    timeout_s: float | None = None,
) -> dict[str, Any]:
    """Fit the meso parameters (module docstring); returns them, the grid, the held-out errors,
    the MFD check and the verdicts (``write_meso_file`` ships them).

    ``micro_critical_accumulation_veh``: micro's (the shipped calibration's MFD): PI's set-point
    on both plants and the MFD target.
    """
    run = partial(run_loading, scenario, builders=builders, cache_dir=cache_dir, workers=workers, timeout_s=timeout_s)
    setpoint = micro_critical_accumulation_veh
    micro = tts_by_controller(
        run(None, jobs=episode_jobs(scenario, "micro", (*plan.fit_seeds, *plan.heldout_seeds), setpoint, None))
    )
    grid = []
    for point in itertools.product(plan.free_factors, plan.jam_factors, plan.jam_thresholds, plan.rechecks_s):
        grid.append(_grid_point(scenario, plan, point, micro, setpoint, run))
    best = min(grid, key=lambda g: g["loss"])
    params = meso_parameters(*(best[name] for name in _FACTORS))
    heldout_meso = tts_by_controller(
        run(None, jobs=episode_jobs(scenario, "meso", plan.heldout_seeds, setpoint, params))
    )
    heldout_errors = tts_errors(heldout_meso, micro)
    mfd = meso_critical_accumulation(scenario, plan.check_loading, params, run)
    ncrit_error = mfd["critical_accumulation_veh"] / setpoint - 1.0
    verdicts = {
        **{f"heldout_tts_{c}": abs(e) <= MESO_TARGET_TTS_ERROR for c, e in heldout_errors.items()},
        "critical_accumulation": abs(ncrit_error) <= MESO_TARGET_NCRIT_ERROR,
    }
    return {
        "parameters": params.to_dict(),
        "factors": {name: best[name] for name in _FACTORS},
        "plan": {**asdict(plan), "loading": asdict(plan.loading), "check_loading": asdict(plan.check_loading)},
        "grid": grid,
        "micro_tts_h": {c: {str(s): v for s, v in sorted(d.items())} for c, d in micro.items()},
        "heldout_meso_tts_h": {c: {str(s): v for s, v in sorted(d.items())} for c, d in heldout_meso.items()},
        "heldout_tts_error": heldout_errors,
        "mfd": {**mfd, "micro_critical_accumulation_veh": setpoint, "error": ncrit_error},
        "verdicts": verdicts,
        "scenario": scenario.to_dict(),
        "scenario_fingerprint": scenario.fingerprint(),
    }


def write_meso_file(path: str | Path, result: dict[str, Any], versions: dict[str, Any]) -> Path:
    """The meso calibration file (read by :func:`micro.meso.read_meso_file`), written atomically."""
    return atomic_write_json(
        path, {"format": MESO_FILE_FORMAT, "format_version": MESO_FILE_VERSION, **result, "versions": versions}
    )


def meso_markdown(result: dict[str, Any]) -> str:
    """The calibration as tables: the held-out check and the MFD, then the grid."""
    f, e, m = result["factors"], result["heldout_tts_error"], result["mfd"]
    micro, meso = result["micro_tts_h"], result["heldout_meso_tts_h"]
    seeds_text = ", ".join(str(s) for s in result["plan"]["check_loading"]["seeds"])
    lines = [
        f"Meso parameters: headways x SUMO's own, free {f['free']:g} and jam {f['jam']:g}; "
        f"jam threshold {_threshold(f['jam_threshold'])}; recheck {f.get('recheck_s', 0.0):g} s.",
        "",
        "| held-out seeds | micro mean TTS [h] | meso mean TTS [h] | error | 95 % interval (paired by seed) | target |",
        "|---|---|---|---|---|---|",
    ]
    for c in _CONTROLLERS:
        seeds = sorted(meso[c], key=int)
        interval = format_interval(error_interval(meso[c], micro[c]))
        lines.append(
            f"| {c} ({', '.join(seeds)}) | {np.mean([micro[c][s] for s in seeds]):,.0f} | "
            f"{np.mean([meso[c][s] for s in seeds]):,.0f} | {e[c]:+.1%} | {interval} | "
            f"within {MESO_TARGET_TTS_ERROR:.0%} |"
        )
    lines += [
        f"| critical accumulation [veh], loading seeds {seeds_text} | {m['micro_critical_accumulation_veh']:,.0f} | "
        f"{m['critical_accumulation_veh']:,.0f} ({m['form']}, {m['runs']} loading runs) | {m['error']:+.1%} | - | "
        f"within {MESO_TARGET_NCRIT_ERROR:.0%} |",
        "",
        "Grid (fit seeds; the critical accumulation from the fitting loading runs):",
        "",
        "| free | jam | jam threshold | recheck [s] | NPC error | PI error | critical accumulation [veh] | error "
        "| loss |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for g in result["grid"]:
        e = g["fit_errors"]
        lines.append(
            f"| {g['free']:g} | {g['jam']:g} | {_threshold(g['jam_threshold'])} | {g.get('recheck_s', 0.0):g} | "
            f"{e['npc']:+.1%} | {e['pi']:+.1%} | "
            f"{g['critical_accumulation_veh']:,.0f} | {e['critical_accumulation']:+.1%} | {g['loss']:.4f} |"
        )
    return "\n".join(lines) + "\n"


def format_interval(bounds: tuple[float, float]) -> str:
    """An interval of relative errors (as :func:`error_interval` returns it) as text,
    ``[low, high]`` in percent with a sign; "-" when a bound is not finite (one seed)."""
    if not all(math.isfinite(b) for b in bounds):
        return "-"
    return f"[{bounds[0]:+.1%}, {bounds[1]:+.1%}]"


def _threshold(value: float) -> str:
    return "SUMO's speed rule (-1)" if value == -1 else f"{value:g}"
