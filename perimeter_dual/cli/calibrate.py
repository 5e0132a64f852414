"""`calibrate` and `calibrate-meso`: the macro model and the meso plant fitted to SUMO."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perimeter_dual.cli.options import (
    EXIT_INCOMPLETE,
    EXIT_OK,
    add_scenario_options,
    cache_folder,
    integer_at_least,
    non_negative_float,
    output_file,
    output_folder,
    parse_jam_threshold,
    positive_float,
    scenario_from,
    seed_number,
    worker_count,
)

if TYPE_CHECKING:
    from perimeter_dual.core.scenario import Scenario


def add_calibrate(sub: Any) -> None:
    cal = sub.add_parser("calibrate", help="loading runs on SUMO -> fitted MFD/NTM -> a calibration file")
    cal.add_argument("--mode", choices=("micro", "meso", "macro"), default="micro", help="plant of the loading runs")
    cal.add_argument(
        "--scales",
        type=positive_float("--scales"),
        nargs="+",
        default=None,
        help="demand scales of the loading runs (default 0.6 0.8 1; with --site 0.5 1 1.5 2)",
    )
    cal.add_argument(
        "--seeds",
        type=seed_number,
        nargs="+",
        default=None,
        help="default 1 2 3; with --site 101-108 (not the seeds an evaluation runs)",
    )
    cal.add_argument(
        "--heldout-seeds", type=seed_number, nargs="+", default=None, help="kept out of the fit (default: the last)"
    )
    cal.add_argument(
        "--rates", type=positive_float("--rates"), nargs="*", default=[150.0], help="fixed-rate runs [veh/h]"
    )
    cal.add_argument("--workers", type=worker_count, default=2)
    cal.add_argument("--out", type=Path, required=True, help="the calibration file to write (JSON)")
    cal.add_argument("--cache", type=Path, default=None, help="loading-run cache (default: next to --out)")
    cal.add_argument("--figures", type=Path, default=None, help="folder for the calibration figure")
    cal.add_argument("--timeout", type=positive_float("--timeout"), default=None, help="wall-time limit per run [s]")
    cal.add_argument(
        "--no-validate", action="store_true", help="skip the macro-vs-SUMO validation on the held-out seeds"
    )
    cal.add_argument(
        "--receiving-evaluations",
        type=integer_at_least(1, "--receiving-evaluations must be an integer >= 1"),
        default=300,
        help="macro replays of the fitting runs per receiving structure (default 300; members: a third)",
    )
    cal.add_argument(
        "--hysteresis",
        nargs="?",
        const="peak",
        choices=("peak", "fading"),
        help="also fit an unloading branch as a third receiving structure, remembering the episode's running "
        "peak ('peak', the default) or a peak that fades ('fading'); the held-out replay loss chooses (the "
        "shipped calibration was made without it)",
    )
    cal.add_argument(
        "--ensemble-members",
        type=integer_at_least(0, "--ensemble-members must be an integer >= 0"),
        default=8,
        help="region models refitted on bootstrap resamples of the fitting seeds (default 8; 0: none)",
    )
    add_scenario_options(cal)


def add_calibrate_meso(sub: Any) -> None:
    from calibration.meso import MesoFitPlan

    plan = MesoFitPlan()
    cm = sub.add_parser(
        "calibrate-meso",
        help="fit SUMO meso's headways and jam threshold so meso's TTS (no control, PI) and critical "
        "accumulation match micro's; writes a meso calibration file",
    )
    cm.add_argument("--out", type=Path, required=True, help="the meso calibration file to write (JSON)")
    cm.add_argument("--cache", type=Path, default=None, help="episode cache (default: next to --out)")
    cm.add_argument("--fit-seeds", type=seed_number, nargs="+", default=list(plan.fit_seeds))
    cm.add_argument("--heldout-seeds", type=seed_number, nargs="+", default=list(plan.heldout_seeds))
    cm.add_argument("--free", type=positive_float("--free"), nargs="+", default=list(plan.free_factors),
                    help="factors on SUMO's free-flow headways (tau_ff, tau_fj) to try")  # fmt: skip
    cm.add_argument("--jam", type=positive_float("--jam"), nargs="+", default=list(plan.jam_factors),
                    help="factors on SUMO's jam headways (tau_jf, tau_jj) to try")  # fmt: skip
    cm.add_argument("--jam-threshold", type=parse_jam_threshold, nargs="+", default=list(plan.jam_thresholds),
                    help="segment occupancies above which a segment is jammed, to try (-1: SUMO's rule)")  # fmt: skip
    cm.add_argument("--recheck", type=non_negative_float("--recheck"), nargs="+", default=list(plan.rechecks_s),
                    help="meso's retry intervals after a full segment [s] to try (0: SUMO's default)")  # fmt: skip
    cm.add_argument("--workers", type=worker_count, default=2)
    cm.add_argument("--timeout", type=positive_float("--timeout"), default=None, help="wall-time limit per run [s]")
    add_scenario_options(cm)


def calibrate(args: argparse.Namespace) -> int:
    from calibration.calibrate import calibrate, check_calibratable, ensemble_markdown, fit_markdown
    from calibration.loading import LoadingPlan
    from calibration.targets import targets_markdown
    from perimeter_dual.experiments.factory import BUILDERS

    scenario = scenario_from(args)
    if args.site is not None:
        return _calibrate_site(args, scenario)
    plan = LoadingPlan(
        scales=tuple(args.scales or (0.6, 0.8, 1.0)),
        seeds=tuple(args.seeds or (1, 2, 3)),
        fixed_rates_veh_h=tuple(args.rates),
        heldout_seeds=tuple(args.heldout_seeds or (3,)),
        mode=args.mode,
    )
    check_calibratable(plan)
    out = output_file(args.out)
    cache = cache_folder(args.cache, out)
    figures = output_folder(args.figures or out.parent, "--figures")
    result = calibrate(
        scenario,
        plan,
        builders=BUILDERS,
        out=out,
        cache_dir=cache,
        workers=args.workers,
        timeout_s=args.timeout,
        figures_dir=figures,
        ensemble_members=args.ensemble_members,
        receiving_evaluations=args.receiving_evaluations,
        hysteresis=args.hysteresis,
    )
    print(f"calibration written to {result['path']} (figure {result['figure']})")
    print(fit_markdown(result["fit"], args.mode))
    print("\nHeld-out TTS error of the point model and of each ensemble member (macro mean / SUMO mean - 1):\n")
    print(ensemble_markdown(result["model"], result["fit"]["heldout_tts_error"], result["ensemble"]))
    print("\nThe point model against the sim-to-sim targets on the held-out seeds:\n")
    print(targets_markdown(result["fit"]["heldout_targets"]))
    if not args.no_validate:
        from calibration.validate import validate, validation_markdown
        from perimeter_dual.core.store import atomic_write_json

        validation = validate(
            scenario,
            result["path"],
            builders=BUILDERS,
            seeds=list(plan.heldout_seeds),
            mode=args.mode,
            cache_dir=cache,
            workers=args.workers,
            timeout_s=args.timeout,
            figures_dir=figures,
        )
        atomic_write_json(out.with_name(out.stem + "-validation.json"), validation)
        print("\nValidation on the held-out seeds (the sim-to-sim gap):\n")
        print(validation_markdown(validation))
    return EXIT_OK


#: calibrate's options that a site's calibration does not read, with the value that leaves them unsaid.
_GRID_ONLY = {
    "mode": ("--mode", "micro"),
    "rates": ("--rates", [150.0]),
    "figures": ("--figures", None),
    "timeout": ("--timeout", None),
    "no_validate": ("--no-validate", False),
    "receiving_evaluations": ("--receiving-evaluations", 300),
    "hysteresis": ("--hysteresis", None),
    "ensemble_members": ("--ensemble-members", 8),
}


def _calibrate_site(args: argparse.Namespace, scenario: Scenario) -> int:
    """`calibrate --site`: loading runs, the MFD, the trip table and the outside factor of an
    imported site (:func:`calibration.site_calibrate.calibrate_site`)."""
    from calibration.site_calibrate import SitePlan, calibrate_site, site_fit_markdown

    for attr, (flag, unsaid) in _GRID_ONLY.items():
        if getattr(args, attr) != unsaid:
            raise ValueError(
                f"{flag} is an option of the grid's calibration; `calibrate --site` takes --scales, --seeds, "
                "--heldout-seeds, --workers, --out and --cache"
            )
    seeds = tuple(args.seeds or SitePlan().seeds)
    plan = SitePlan(
        scales=tuple(args.scales or SitePlan().scales),
        seeds=seeds,
        heldout_seeds=tuple(args.heldout_seeds or seeds[-1:]),
        cycle_s=scenario.control_cycle_s,
    )
    out = output_file(args.out)
    cache = cache_folder(args.cache, out)
    result = calibrate_site(scenario, plan, out=out, cache=cache, workers=args.workers, progress=print)
    print(f"calibration of site {scenario.site.name} written to {result['path']}")
    print(site_fit_markdown(result["fit"]))
    return EXIT_OK


def calibrate_meso(args: argparse.Namespace) -> int:
    from calibration.meso import MesoFitPlan, calibrate_meso, meso_markdown, write_meso_file
    from macro.builders import resolve_calibration
    from perimeter_dual.core.versions import versions
    from perimeter_dual.experiments.factory import BUILDERS

    scenario = scenario_from(args)
    plan = MesoFitPlan(
        fit_seeds=tuple(args.fit_seeds),
        heldout_seeds=tuple(args.heldout_seeds),
        free_factors=tuple(args.free),
        jam_factors=tuple(args.jam),
        jam_thresholds=tuple(args.jam_threshold),
        rechecks_s=tuple(args.recheck),
    )
    out = output_file(args.out)
    cache = cache_folder(args.cache, out)
    micro_ncrit = resolve_calibration(None, scenario).model.mfd.critical_accumulation_veh
    result = calibrate_meso(
        scenario,
        plan,
        builders=BUILDERS,
        micro_critical_accumulation_veh=micro_ncrit,
        cache_dir=cache,
        workers=args.workers,
        timeout_s=args.timeout,
    )
    path = write_meso_file(out, result, versions())
    print(f"meso calibration written to {path} (ship it as micro/data/meso_default.json)")
    print(meso_markdown(result))
    return EXIT_OK if all(result["verdicts"].values()) else EXIT_INCOMPLETE
