"""The calibration of an imported site: its loading runs -> the region model and trip table the
macro plant, the MPC and PI read (``perimeter-dual calibrate --site``).

1. Loading runs on SUMO at several demand scales and seeds (:func:`calibration.site_mfd.measure_site_mfd`,
   cached and resumable): Edie's accumulation and production of the region every cycle, and the
   trips leaving it (its trip completion).
2. The MFD: each form of :data:`SITE_FORMS` fitted to (accumulation, completion) on the
   loading branch of the fitting seeds' runs (each run up to its peak accumulation) and scored on
   the held-out seeds' loading branch; the lowest held-out RMSE is chosen. The unloading branch
   (a gridlocked network drains far below it) is reported, not fitted: the region model has none,
   and the outside factor (5.) takes up what it costs. The trip length is production over completion.
3. The trip table: one uncontrolled SUMO run at the site's own demand
   (:func:`micro.site_loading.measure_trip_table`).
4. The region's receiving side: a feeder's entry capacity is the most any metered gate passed in
   a cycle of the runs, the inner origins' half as much again as the most that entered other ways.
   The jam accumulation (where the region accepts no more) and the onset of its receiving limit
   are chosen among candidates (the runs' peak accumulation times 1 to 2, and the region's lane
   storage; the onset at the critical accumulation or half the jam) by how closely the macro plant
   without control follows the fitting seeds' mean accumulation, cycle by cycle, at every scale
   (the outside factor at 1). A real network gridlocks at intersections long before its lanes are
   full: on ingolstadt21 the region never held more than a third of its storage.
5. The outside factor at each scale: the factor on the trips' outside times for which the macro
   plant without control gives the fitting seeds' mean TTS (bisection; the plant's TTS rises with it).
6. Held out: the macro plant without control against each held-out seed's SUMO TTS.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.fit import MFDSamples, choose_model, fit_all, forms_table_lines
from calibration.site_mfd import measure_site_mfd, summarise_mfd
from macro.calibration_file import SiteTrips, write_calibration
from macro.ntm import RegionModel
from macro.site_plant import SiteBatchMacroPlant
from micro.site_loading import LoadingRun, measure_trip_table, run_key
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site_trips import OutsideFactor, SiteTripTable
from perimeter_dual.core.versions import versions

__all__ = ["SITE_FORMS", "SitePlan", "calibrate_site", "site_fit_markdown"]

#: The MFD forms a site's calibration fits: the parametric ones (a piecewise-linear MFD fitted to a
#: loading branch alone leaves its knots past the data free, and one such knot at zero gridlocks the plant).
SITE_FORMS = ("cubic", "trapezoid")
#: The outside factors the bisection searches between.
_FACTOR_RANGE = (0.2, 20.0)
#: The jam accumulations the receiving side is chosen among, as multiples of the runs' peak
#: accumulation (the region's lane storage is a candidate too).
_JAM_MULTIPLES = (1.0, 1.1, 1.25, 1.5, 2.0)


@dataclass(frozen=True)
class SitePlan:
    """The loading runs of a site's calibration: every scale with every seed, ``heldout_seeds``
    kept out of every fit. The default (quick) plan runs 4 scales x 8 seeds, 7 fitted and 1 held out:
    SUMO's TTS at a congesting demand varies by about 20 % between seeds, so the outside factor is
    fitted to the mean of several. Its seeds (101-108) are not the seeds an evaluation runs (1-10 by
    default), so every seed `compare` runs is held out of the calibration."""

    scales: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0)
    seeds: tuple[int, ...] = tuple(range(101, 109))
    heldout_seeds: tuple[int, ...] = (108,)
    cycle_s: float = 96.0

    def __post_init__(self) -> None:
        if not self.scales or not all(math.isfinite(s) and s > 0 for s in self.scales):
            raise ValueError(f"SitePlan.scales must be finite numbers > 0; got {list(self.scales)}")
        if len(set(self.scales)) != len(self.scales) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError("SitePlan: each scale and each seed once")
        if not set(self.heldout_seeds) <= set(self.seeds):
            raise ValueError(
                f"SitePlan.heldout_seeds {list(self.heldout_seeds)} must be among seeds {list(self.seeds)}"
            )
        if not self.heldout_seeds or set(self.heldout_seeds) == set(self.seeds):
            raise ValueError("SitePlan: hold out at least one seed and fit on at least one")
        if 1.0 not in self.scales:
            raise ValueError("SitePlan.scales must include 1 (the site's own demand, which the trip table is run at)")

    @property
    def fit_seeds(self) -> tuple[int, ...]:
        return tuple(s for s in self.seeds if s not in self.heldout_seeds)


@dataclass
class _Fit:
    """What the calibration records of its fit (JSON: :meth:`to_dict`)."""

    plan: dict[str, Any]
    forms: list[dict[str, Any]]
    chosen_form: str
    mfd_summary: dict[str, Any]
    outside_factor: dict[str, list[float]]
    outside_factor_at_bound: list[float]
    heldout: list[dict[str, Any]] = field(default_factory=list)
    receiving: list[dict[str, Any]] = field(default_factory=list)
    loading_runs: list[dict[str, Any]] = field(default_factory=list)
    trip_entries: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _samples(runs: Sequence[LoadingRun]) -> MFDSamples:
    """Every cycle of every run: (accumulation, trips leaving the region, production)."""
    parts = []
    for run in runs:
        n = np.asarray(run.accumulation_veh)
        peak = int(np.argmax(n))
        parts.append(
            (
                n,
                np.asarray(run.outflow_veh_h),
                np.asarray(run.production_veh_km_h),
                np.full(n.size, f"{run.scale:g}/{run.seed}"),
                np.arange(n.size) > peak,
            )
        )
    return MFDSamples(*(np.concatenate([p[k] for p in parts]) for k in range(5)))


def _region_model(best: Any, train: MFDSamples, runs: Sequence[LoadingRun], scenario: Scenario) -> RegionModel:
    site = scenario.site
    gate_peak = max((max(map(max, r.gate_inflow_veh_h), default=0.0) for r in runs), default=0.0)
    other = [inflow - sum(gates) for r in runs for inflow, gates in zip(r.inflow_veh_h, r.gate_inflow_veh_h)]
    storage = site.region_storage_veh
    return RegionModel(
        mfd=best.mfd,
        trip_length_km=train.trip_length_km,
        jam_accumulation_veh=storage,
        receiving_onset_veh=0.5 * storage,
        entry_capacity_veh_h=max(gate_peak, 600.0),
        inner_entry_capacity_veh_h=max(1.5 * max(other, default=0.0), 1000.0),
        provenance="",
    )


def _receiving_candidates(model: RegionModel, runs: Sequence[LoadingRun], storage_veh: float) -> list[RegionModel]:
    """The region model with each candidate jam accumulation and receiving onset (see step 4)."""
    peak = max(max(r.accumulation_veh) for r in runs)
    jams = sorted({min(storage_veh, q * peak) for q in _JAM_MULTIPLES} | {storage_veh})
    critical = model.critical_accumulation_veh
    candidates = []
    for jam in jams:
        for onset in sorted({critical, 0.5 * jam}):
            if 0 < onset < jam:
                candidates.append(
                    RegionModel(**{**model.__dict__, "jam_accumulation_veh": jam, "receiving_onset_veh": onset})
                )
    return candidates


def _accumulation_rmse(
    scenario: Scenario, model: RegionModel, table: SiteTripTable, runs: Sequence[LoadingRun], seeds: Sequence[int]
) -> float:
    """RMSE [veh] of the macro plant's mean accumulation without control (outside factor 1) against
    the runs' mean, cycle by cycle (the shorter padded with zeros), over every scale of ``runs``."""
    errors = []
    for scale in sorted({r.scale for r in runs}):
        sumo = [np.asarray(r.accumulation_veh) for r in runs if r.scale == scale]
        plant = SiteBatchMacroPlant(scenario.replace(demand_scale=scale), model, table, OutsideFactor((scale,), (1.0,)))
        obs, macro = plant.reset(list(seeds)), []
        for _ in range(scenario.replace(demand_scale=scale).n_control_cycles):
            if bool(np.all(obs.done | obs.truncated)):
                break
            obs = plant.step(None)
            macro.append(float(np.mean(obs.accumulation_veh)))
        length = max(len(macro), *(len(x) for x in sumo))
        mean = np.mean([np.pad(x, (0, length - len(x))) for x in sumo], axis=0)
        errors.append(np.pad(np.asarray(macro), (0, length - len(macro))) - mean)
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def _receiving_side(
    scenario: Scenario, model: RegionModel, table: SiteTripTable, runs: Sequence[LoadingRun], seeds: Sequence[int]
) -> tuple[RegionModel, list[dict[str, Any]]]:
    """The candidate receiving side whose accumulation follows the runs' best, and every candidate's score."""
    scored = [
        (_accumulation_rmse(scenario, m, table, runs, seeds), m)
        for m in _receiving_candidates(model, runs, scenario.site.region_storage_veh)
    ]
    best = min(scored, key=lambda pair: pair[0])[1]
    rows = [
        {
            "jam_accumulation_veh": m.jam_accumulation_veh,
            "receiving_onset_veh": m.receiving_onset_veh,
            "accumulation_rmse_veh": rmse,
            "chosen": m is best,
        }
        for rmse, m in scored
    ]
    return best, rows


def _npc_tts(
    scenario: Scenario, model: RegionModel, table: SiteTripTable, factor: float, seeds: Sequence[int]
) -> list[float]:
    """The macro plant's TTS without control [h] for each seed, the outside factor ``factor``."""
    plant = SiteBatchMacroPlant(scenario, model, table, OutsideFactor((scenario.demand_scale,), (factor,)))
    obs = plant.reset(list(seeds))
    for _ in range(scenario.n_control_cycles):
        if bool(np.all(obs.done | obs.truncated)):
            break
        obs = plant.step(None)
    return [s.tts_h for s in plant.summaries()]


def _outside_factor(
    scenario: Scenario, model: RegionModel, table: SiteTripTable, seeds: Sequence[int], tts_h: float
) -> float:
    """The factor for which the macro plant's mean TTS without control is ``tts_h`` (bisection on
    its logarithm, 30 steps; a bound where the target lies beyond it)."""
    low, high = (math.log(x) for x in _FACTOR_RANGE)
    for _ in range(30):
        middle = 0.5 * (low + high)
        if float(np.mean(_npc_tts(scenario, model, table, math.exp(middle), seeds))) < tts_h:
            low = middle
        else:
            high = middle
    return math.exp(0.5 * (low + high))


def _trip_table(scenario: Scenario, seed: int, cache: Path, say: Callable[[str], None]) -> SiteTripTable:
    """The trip table from the cache, or from one SUMO run (then cached)."""
    site = scenario.site
    path = cache / f"trips-{run_key(site, 1.0, seed, 0.0)}.json"
    if path.is_file():
        try:
            return SiteTripTable.from_dict(json.loads(path.read_text()))
        except (ValueError, json.JSONDecodeError):
            say(f"trip-table cache {path} is not a trip table: running it again")
    say(f"trip table: one SUMO run of the site's demand (seed {seed})")
    table = measure_trip_table(site, seed)
    fd, tmp = tempfile.mkstemp(prefix=".trips-", dir=cache)
    with os.fdopen(fd, "w") as fh:
        json.dump(table.to_dict(), fh)
    os.replace(tmp, path)
    return table


def calibrate_site(
    scenario: Scenario,
    plan: SitePlan,
    *,
    out: Path,
    cache: Path,
    workers: int = 2,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run (or reuse) the loading runs and the trip-table run, fit, and write the calibration file
    ``out`` for ``scenario``'s imported site (see the module's docstring); returns its path, the
    region model and the fit record."""
    say = progress or (lambda _msg: None)
    site = scenario.site
    mfd = measure_site_mfd(
        site, list(plan.scales), list(plan.seeds), cache=cache, cycle_s=plan.cycle_s, workers=workers, progress=say
    )
    runs = mfd.runs
    samples = _samples(runs)
    samples = samples.select(~samples.unloading)
    heldout_groups = sorted({g for g in samples.group.tolist() if int(g.split("/")[1]) in plan.heldout_seeds})
    results = fit_all(samples, heldout_groups, forms=SITE_FORMS)
    best = choose_model(results)
    train = samples.select(~np.isin(samples.group, heldout_groups))
    calibrated = scenario.replace(control_cycle_s=plan.cycle_s)
    fitting = [r for r in runs if r.seed in plan.fit_seeds]
    table = _trip_table(calibrated, plan.fit_seeds[0], cache, say)
    model, receiving = _receiving_side(
        calibrated, _region_model(best, train, fitting, calibrated), table, fitting, plan.fit_seeds
    )
    say(f"receiving side: jam {model.jam_accumulation_veh:,.0f} veh, onset {model.receiving_onset_veh:,.0f} veh")
    factors = []
    for scale in plan.scales:
        target = float(np.mean([r.tts_h for r in runs if r.scale == scale and r.seed in plan.fit_seeds]))
        factors.append(_outside_factor(calibrated.replace(demand_scale=scale), model, table, plan.fit_seeds, target))
        say(f"outside factor at x{scale:g}: {factors[-1]:.3f} (SUMO's mean TTS without control {target:,.0f} h)")
    outside = OutsideFactor(tuple(plan.scales), tuple(factors))
    model = RegionModel(**{**model.__dict__, "provenance": _provenance(plan, best.form)})
    fit = _Fit(
        plan=asdict(plan),
        forms=[r.to_dict() for r in results],
        chosen_form=best.form,
        mfd_summary={k: v for k, v in summarise_mfd(site, runs).items() if not k.endswith("_bins")},
        outside_factor=outside.to_dict(),
        outside_factor_at_bound=[
            scale for scale, f in zip(plan.scales, factors) if min(abs(math.log(f / b)) for b in _FACTOR_RANGE) < 1e-3
        ],
        heldout=_heldout(calibrated, model, table, outside, runs, plan),
        receiving=receiving,
        loading_runs=[
            {"scale": r.scale, "seed": r.seed, "tts_h": r.tts_h, "teleports": r.teleports, "vehicles": r.vehicles}
            for r in runs
        ],
        trip_entries=_entry_counts(table),
    )
    path = write_calibration(
        out, calibrated, model, fit=fit.to_dict(), versions=versions(), site_trips=SiteTrips(table, outside)
    )
    return {"path": str(path), "model": model, "fit": fit.to_dict()}


def _heldout(
    scenario: Scenario,
    model: RegionModel,
    table: SiteTripTable,
    outside: OutsideFactor,
    runs: Sequence[LoadingRun],
    plan: SitePlan,
) -> list[dict[str, Any]]:
    """The macro plant without control against SUMO on each held-out (scale, seed)."""
    rows = []
    for scale in plan.scales:
        seeds = [s for s in plan.heldout_seeds]
        macro = _npc_tts(scenario.replace(demand_scale=scale), model, table, outside.at(scale), seeds)
        for seed, predicted in zip(seeds, macro):
            [run] = [r for r in runs if r.scale == scale and r.seed == seed]
            rows.append(
                {
                    "scale": scale,
                    "seed": seed,
                    "sumo_tts_h": run.tts_h,
                    "macro_tts_h": predicted,
                    "relative_error": predicted / run.tts_h - 1.0,
                }
            )
    return rows


def _entry_counts(table: SiteTripTable) -> dict[str, int]:
    names = {-1: "departs_inside", -2: "open_gate", -3: "never_enters"}
    codes, counts = np.unique(table.entry, return_counts=True)
    out: dict[str, int] = {}
    for code, count in zip(codes.tolist(), counts.tolist()):
        key = names.get(code, "metered_gate")
        out[key] = out.get(key, 0) + count
    return out


def _provenance(plan: SitePlan, form: str) -> str:
    return (
        f"calibrated on an imported site from SUMO loading runs (scales {list(plan.scales)}, seeds "
        f"{list(plan.seeds)}, held out {list(plan.heldout_seeds)}); MFD form {form} chosen by held-out RMSE; "
        "entry capacities from the runs' gate flows; jam and receiving onset chosen by the accumulation's RMSE "
        "without control; outside factor by the macro plant's TTS without control"
    )


def site_fit_markdown(fit: dict[str, Any]) -> str:
    """The site calibration's fit as Markdown: the MFD forms and the held-out TTS errors."""
    lines = forms_table_lines(fit)
    if fit.get("receiving"):
        lines += ["", "| jam [veh] | receiving onset [veh] | accumulation RMSE [veh] |", "|---|---|---|"]
        for row in fit["receiving"]:
            chosen = " (chosen)" if row["chosen"] else ""
            lines.append(
                f"| {row['jam_accumulation_veh']:,.0f}{chosen} | {row['receiving_onset_veh']:,.0f} "
                f"| {row['accumulation_rmse_veh']:,.0f} |"
            )
    lines += [
        "",
        "| demand scale | outside factor | held-out seed | SUMO TTS [h] | macro TTS [h] | error |",
        "|---|---|---|---|---|---|",
    ]
    factors = dict(zip(fit["outside_factor"]["scales"], fit["outside_factor"]["factors"]))
    bound = set(fit.get("outside_factor_at_bound", []))
    for row in fit["heldout"]:
        lines.append(
            f"| {row['scale']:g} | {factors[row['scale']]:.3f}{' (at its bound)' if row['scale'] in bound else ''} "
            f"| {row['seed']} | {row['sumo_tts_h']:,.1f} "
            f"| {row['macro_tts_h']:,.1f} | {100 * row['relative_error']:+.1f}% |"
        )
    return "\n".join(lines) + "\n"
