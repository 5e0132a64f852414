"""`evaluate`, `compare`, `sweep` and `report`: episodes, comparisons and generalisation sweeps."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perimeter_dual.cli.options import (
    EXIT_FAILED,
    add_controller_options,
    add_executor_options,
    add_scenario_options,
    calibration_from,
    controller_options,
    episodes_exit_status,
    folder_to_write,
    output_folder,
    positive_float,
    print_table,
    registry_names,
    scenario_from,
    seed_number,
)

if TYPE_CHECKING:
    from perimeter_dual.core.records import EpisodeRecord


def add_evaluate(sub: Any) -> None:
    ev = sub.add_parser("evaluate", help="run controllers on a plant for some seeds")
    ev.add_argument("--plant", choices=registry_names("plant"), default="macro")
    ev.add_argument("--controller", choices=registry_names("controller"), nargs="+", default=["pi"], help="one or more")
    ev.add_argument("--seeds", type=seed_number, nargs="+", default=[1, 2, 3])
    add_controller_options(ev)
    add_executor_options(ev)
    ev.add_argument("--json", action="store_true", help="one JSON object per episode on stdout")
    ev.add_argument("--series", action="store_true", help="with --json: include the time series")
    add_scenario_options(ev)


def add_compare(sub: Any) -> None:
    cmp_ = sub.add_parser("compare", help="every controller on every plant: tables and figures in one folder")
    cmp_.add_argument("--out", type=Path, default=Path("results/compare"))
    cmp_.add_argument("--profile", choices=("quick", "full"), default="quick")
    cmp_.add_argument(
        "--plants", choices=registry_names("plant"), nargs="+", default=None, help="default: every one installed"
    )
    cmp_.add_argument(
        "--controllers",
        choices=registry_names("controller"),
        nargs="+",
        default=None,
        help="default: all; ppo uses --policy (a 6D policy), or trains a 6D policy on macro first (resumable)",
    )
    cmp_.add_argument(
        "--state-designs",
        choices=registry_names("state"),
        nargs="*",
        default=None,
        help=(
            "PPO state designs of Table I, each a policy trained on macro with the profile's budget into OUT/ppo "
            "(6D), OUT/ppo-1d, OUT/ppo-2d and run on the profile's state-design plants (default: the profile's; "
            "quick: 1d 6d on macro, full: 1d 2d 6d on macro and micro); the option alone: no Table I"
        ),
    )
    add_controller_options(cmp_)
    add_executor_options(cmp_)
    add_scenario_options(cmp_)


def add_sweep(sub: Any) -> None:
    sw = sub.add_parser("sweep", help="generalisation test: mean TTS vs demand scale or peakedness")
    sw.add_argument("parameter", choices=("demand_scale", "peakedness"))
    sw.add_argument("--values", type=positive_float("--values"), nargs="+", default=None, help="default: the study's")
    sw.add_argument("--plant", choices=registry_names("plant"), default="macro")
    sw.add_argument("--controllers", choices=registry_names("controller"), nargs="+", default=["npc", "pi"])
    add_controller_options(sw)
    sw.add_argument("--seeds", type=seed_number, nargs="+", default=list(range(1, 11)))
    sw.add_argument("--out", type=Path, default=Path("results/sweeps"))
    add_executor_options(sw)
    add_scenario_options(sw)


def add_report(sub: Any) -> None:
    rep = sub.add_parser("report", help="rewrite the tables and figures of a comparison folder from its stored results")
    rep.add_argument("folder", type=Path)


def evaluate(args: argparse.Namespace) -> int:
    from perimeter_dual.core.store import strict_json
    from perimeter_dual.experiments.executor import check_specs, run_specs
    from perimeter_dual.experiments.factory import RunSpec

    scenario = scenario_from(args)
    opts = controller_options(args)
    calibration = calibration_from(args, scenario)
    specs = [
        RunSpec(args.plant, c, seed, scenario.to_dict(), calibration, opts.get(c, {}))
        for c in args.controller
        for seed in args.seeds
    ]
    check_specs(specs)  # a plant or controller that cannot be built: one line, before any episode

    finished: list[EpisodeRecord] = []

    def progress(spec: RunSpec, record: EpisodeRecord, done: int, total: int) -> None:
        finished.append(record)
        print(
            f"[{done}/{total}] {spec.controller} seed {spec.seed}: TTS {record.tts_h:.0f} h ({record.status})",
            file=sys.stderr,
            flush=True,
        )

    def show(records: list[EpisodeRecord]) -> None:
        if args.json:
            for r in records:
                print(json.dumps(strict_json(r.to_json(with_series=args.series)), sort_keys=True, allow_nan=False))
        else:
            print_table(records)

    try:
        records = run_specs(specs, workers=args.workers, on_done=progress, executor=args.executor, address=args.address)
    except KeyboardInterrupt:  # the episodes finished before it are shown, then main says it stopped
        show(finished)
        raise
    show(records)
    return episodes_exit_status(records)


def compare(args: argparse.Namespace) -> int:
    from perimeter_dual.experiments.compare import PROFILES, available_plants, compare, table_i_designs
    from perimeter_dual.experiments.executor import check_specs
    from perimeter_dual.experiments.factory import RunSpec

    scenario = scenario_from(args)
    profile = PROFILES[args.profile]
    plants = args.plants or available_plants(profile)
    controllers = args.controllers or list(registry_names("controller"))
    state_designs = args.state_designs
    if args.site is not None:
        plants, controllers, state_designs = _site_comparison(args, profile)
    designs, _ = table_i_designs(profile, plants, state_designs)  # refused before the folder is made
    options = controller_options(args)
    trains_ppo = bool(designs) or ("ppo" in controllers and "policy" not in options.get("ppo", {}))
    calibration = calibration_from(args, scenario, plants=plants, controllers=controllers, trains_ppo=trains_ppo)
    # a plant that cannot be built on this scenario (a grid too small for SUMO): one line, before
    # any training or episode, and before the folder is made
    check_specs([RunSpec(plant, "npc", 1, scenario.to_dict(), calibration) for plant in plants])
    result = compare(
        output_folder(args.out),
        scenario=scenario,
        plants=plants,
        controllers=controllers,
        profile=profile,
        workers=args.workers,
        calibration=calibration,
        controller_options=options,
        executor=args.executor,
        address=args.address,
        state_designs=state_designs,
    )
    print(result["summary"])
    print(f"tables and figures in {args.out}", file=sys.stderr)
    records = result["records"]
    incomplete = incomplete_runs_note(records)
    if incomplete:  # the tables are written and say which; the exit says so too: 1 (failed) or 3, as evaluate
        print(f"perimeter-dual: {incomplete}", file=sys.stderr)
    return episodes_exit_status(records)


def incomplete_runs_note(records: list[EpisodeRecord]) -> str | None:
    """One line counting a comparison's runs that did not complete, by how they ended; None when all did."""
    from collections import Counter

    ended = Counter(str(r.status) for r in records if not r.is_complete)
    if not ended:
        return None
    how = ", ".join(f"{n} {status}" for status, n in sorted(ended.items()))
    return (
        f"{sum(ended.values())} of {len(records)} runs did not complete ({how}); the tables name them and "
        "their TTS enters no mean"
    )


#: The controllers a comparison on an imported site runs when none are named: those that run there
#: (the MPCs read the grid's demand profile; PPO is trained on the grid's macro plant).
SITE_CONTROLLERS = ("npc", "fixed", "pi", "pi-balanced", "bang-bang")


def _site_comparison(args: argparse.Namespace, profile: Any) -> tuple[list[str], list[str], list[str]]:
    """The plants, controllers and state designs of `compare --site` (macro and micro, the
    controllers that run on a site, no Table I); a plant, controller or design named that does not
    run there is refused in one line."""
    if args.state_designs:
        raise ValueError("--state-designs trains PPO, which does not run on an imported site yet")
    plants = args.plants or [p for p in ("macro", "micro") if p == "macro" or p in profile.sumo_plants]
    for plant in plants:
        if plant not in ("macro", "micro"):
            raise ValueError(f"--plants {plant}: on an imported site, compare runs macro and micro")
    controllers = args.controllers or list(SITE_CONTROLLERS)
    for controller in controllers:
        if controller not in SITE_CONTROLLERS:
            raise ValueError(
                f"--controllers {controller}: does not run on an imported site yet; allowed: "
                f"{', '.join(SITE_CONTROLLERS)}"
            )
    return list(plants), list(controllers), []


def sweep(args: argparse.Namespace) -> int:
    from perimeter_dual.experiments.sweeps import sweep

    scenario = scenario_from(args)
    result = sweep(
        folder_to_write(args.out),
        scenario=scenario,
        plant=args.plant,
        parameter=args.parameter,
        values=args.values,
        controllers=args.controllers,
        seeds=args.seeds,
        workers=args.workers,
        calibration=calibration_from(args, scenario),
        controller_options=controller_options(args),
        executor=args.executor,
        address=args.address,
    )
    print(result["markdown"])
    print(f"figure: {result['figure']}", file=sys.stderr)
    if result["incomplete"]:  # exit 1 (one failed) or 3 (truncated or stalled), as evaluate
        print(f"perimeter-dual: {result['incomplete']}", file=sys.stderr)
    return episodes_exit_status(result["records"])


def report(args: argparse.Namespace) -> int:
    """Rebuild a comparison's tables from the runs its manifest lists; 1 when some are left out."""
    from perimeter_dual.experiments.compare import MANIFEST, load_comparison, write_report

    if not (args.folder / MANIFEST).is_file():
        raise ValueError(
            f"{args.folder}: no {MANIFEST} (not a comparison folder, or one written before version 0.2); "
            f"run `perimeter-dual compare --out {args.folder}` (it reuses what is stored)"
        )
    stored = load_comparison(args.folder)
    result = write_report(args.folder, stored.records, notes=stored.notes, **stored.layout)
    print(result["summary"])
    for note in stored.notes:
        print(f"perimeter-dual: {note}", file=sys.stderr)
    if stored.left_out:
        return EXIT_FAILED
    return episodes_exit_status(stored.records)  # as `compare`: 1 with a failed run, 3 with a cut-short one
