"""The `perimeter-dual` command line.

Progress goes to stderr; tables (or, with --json, one JSON object per episode) go to stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perimeter_dual.core.scenario import FEEDER_SIDES, Scenario

if TYPE_CHECKING:
    from perimeter_dual.core.records import EpisodeRecord

__all__ = ["build_parser", "main"]


def _bounded_float(name: str, *, zero_allowed: bool):
    """A parser of finite numbers > 0 (>= 0 where ``zero_allowed``) naming the option ``name``."""
    bound = ">= 0" if zero_allowed else "> 0"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number; got {text!r}") from None
        if not (math.isfinite(value) and (value > 0 or (zero_allowed and value == 0))):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number {bound}; got {text!r}")
        return value

    return parse


def _positive_float(name: str):
    return _bounded_float(name, zero_allowed=False)


def _non_negative_float(name: str):
    return _bounded_float(name, zero_allowed=True)


def _unit_interval(name: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not 0.0 <= value <= 1.0:
            raise argparse.ArgumentTypeError(f"{name} must be a number in [0, 1]; got {text!r}")
        return value

    return parse


def _jam_threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--jam-threshold must be a number; got {text!r}") from None
    from micro.meso import is_jam_threshold

    if not is_jam_threshold(value):
        raise argparse.ArgumentTypeError(f"--jam-threshold must be -1 (SUMO's speed rule) or in (0, 1); got {text!r}")
    return value


def _integer_at_least(low: int, message: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{message}; got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{message}; got {text!r}")
        return value

    return parse


_seed = _integer_at_least(0, "a seed must be a non-negative integer")
_workers = _integer_at_least(1, "--workers must be an integer >= 1")


def _add_scenario_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument(
        "--demand-scale",
        type=_positive_float("--demand-scale"),
        default=None,
        help="multiplies both demand totals (default: the scenario's)",
    )
    g.add_argument(
        "--peakedness",
        type=_positive_float("--peakedness"),
        default=None,
        help="r of the weights r^[0..4..0] (default 2)",
    )
    g.add_argument("--grid-blocks", type=int, default=None, help="blocks per side of the region (default 5)")
    g.add_argument(
        "--feeder-skew",
        type=_positive_float("--feeder-skew"),
        default=None,
        help="demand per feeder on --skewed-side over each other feeder's (default 1: uniform; total unchanged)",
    )
    g.add_argument(
        "--skewed-side",
        choices=FEEDER_SIDES,
        default=None,
        help="the side whose feeders carry --feeder-skew times the demand (default north)",
    )
    g.add_argument(
        "--calibration",
        type=str,
        default=None,
        help=(
            'calibration of the macro model, the MPC and PI\'s set-point: a file, "shipped" or "placeholder" '
            "(the uncalibrated model); default: the shipped calibration where it fits the network, else the placeholder"
        ),
    )


def _scenario_from(args: argparse.Namespace) -> Scenario:
    changes: dict[str, Any] = {}
    if args.demand_scale is not None:
        changes["demand_scale"] = args.demand_scale
    if args.peakedness is not None:
        changes["peakedness"] = args.peakedness
    if args.grid_blocks is not None:
        changes["grid_blocks"] = args.grid_blocks
    if args.feeder_skew is not None:
        changes["feeder_skew"] = args.feeder_skew
    if args.skewed_side is not None:
        changes["skewed_side"] = args.skewed_side
    return Scenario().replace(**changes)


def _add_executor_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=_workers, default=2, help="parallel worker processes (or local Ray CPUs)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local worker processes or Ray")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray instance)")


def _calibration_from(args: argparse.Namespace, scenario: Scenario) -> str | None:
    """--calibration as named; None: the default (the shipped calibration where it fits the network)."""
    return args.calibration


def _controller_options(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    opts: dict[str, dict[str, Any]] = {}
    if getattr(args, "rate", None) is not None:
        opts["fixed"] = {"rate_veh_h": args.rate}
    for option, key in (("horizon", "horizon_cycles"), ("accumulation_correction", "accumulation_correction")):
        if getattr(args, option, None) is not None:
            for mpc in ("mpc", "mpc-gates"):
                opts.setdefault(mpc, {})[key] = getattr(args, option)
    if getattr(args, "setpoint_fraction", None) is not None:
        opts["pi"] = opts["pi-balanced"] = {"setpoint_fraction": args.setpoint_fraction}
    if getattr(args, "policy", None) is not None:
        opts["ppo"] = {"policy": str(args.policy)}
    _refuse_unused_options(args, opts)
    return opts


#: Each controller option's flag, by the key the builders take.
_OPTION_FLAGS = {
    "rate_veh_h": "--rate",
    "horizon_cycles": "--horizon",
    "accumulation_correction": "--accumulation-correction",
    "setpoint_fraction": "--setpoint-fraction",
    "policy": "--policy",
}


def _refuse_unused_options(args: argparse.Namespace, opts: dict[str, dict[str, Any]]) -> None:
    """A controller option none of the command's controllers takes is refused, not ignored."""
    chosen = getattr(args, "controller", None) or getattr(args, "controllers", None)
    if not chosen:  # compare's default: every controller
        return
    for key, flag in _OPTION_FLAGS.items():
        takers = sorted(c for c, o in opts.items() if key in o)
        if takers and not set(takers) & set(chosen):
            raise ValueError(f"{flag} is an option of {' / '.join(takers)}; none of the controllers {chosen} takes it")


def _add_controller_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("controller options")
    g.add_argument("--rate", type=_positive_float("--rate"), default=None, help="fixed: rate [veh/h per meter]")
    g.add_argument("--horizon", type=int, default=None, help="mpc: prediction horizon [control cycles] (default 20)")
    g.add_argument(
        "--accumulation-correction",
        type=_unit_interval("--accumulation-correction"),
        default=None,
        help="mpc, mpc-gates: offset-free prediction, the weight in [0, 1] of the last cycle's prediction error "
        "of N in the disturbance the prediction adds each cycle (default 0: none)",
    )
    g.add_argument(
        "--setpoint-fraction",
        type=_positive_float("--setpoint-fraction"),
        default=None,
        help="pi: set-point as a fraction of the critical accumulation (default 1)",
    )
    g.add_argument("--policy", type=Path, default=None, help="ppo: a policy .zip saved by `perimeter-dual train`")


def _names(kind: str) -> tuple[str, ...]:
    """The registry's names of ``kind``: every choice list of the CLI."""
    from perimeter_dual.core.registry import REGISTRY

    return REGISTRY.names(kind)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="perimeter-dual", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_evaluate, _add_compare, _add_calibrate, _add_calibrate_meso, _add_sweep, _add_train, _add_report):
        add(sub)
    return parser


def _add_evaluate(sub: Any) -> None:
    ev = sub.add_parser("evaluate", help="run controllers on a plant for some seeds")
    ev.add_argument("--plant", choices=_names("plant"), default="macro")
    ev.add_argument("--controller", choices=_names("controller"), nargs="+", default=["pi"], help="one or more")
    ev.add_argument("--seeds", type=_seed, nargs="+", default=[1, 2, 3])
    _add_controller_options(ev)
    _add_executor_options(ev)
    ev.add_argument("--json", action="store_true", help="one JSON object per episode on stdout")
    ev.add_argument("--series", action="store_true", help="with --json: include the time series")
    _add_scenario_options(ev)


def _add_compare(sub: Any) -> None:
    cmp_ = sub.add_parser("compare", help="every controller on every plant: tables and figures in one folder")
    cmp_.add_argument("--out", type=Path, default=Path("results/compare"))
    cmp_.add_argument("--profile", choices=("quick", "full"), default="quick")
    cmp_.add_argument("--plants", choices=_names("plant"), nargs="+", default=None, help="default: every one installed")
    cmp_.add_argument(
        "--controllers",
        choices=_names("controller"),
        nargs="+",
        default=None,
        help="default: all; ppo uses --policy (a 6D policy), or trains a 6D policy on macro first (resumable)",
    )
    cmp_.add_argument(
        "--state-designs",
        choices=_names("state"),
        nargs="*",
        default=None,
        help=(
            "PPO state designs of Table I, each a policy trained on macro with the profile's budget into OUT/ppo "
            "(6D), OUT/ppo-1d, OUT/ppo-2d and run on the profile's state-design plants (default: the profile's; "
            "quick: 1d 6d on macro, full: 1d 2d 6d on macro and micro); the option alone: no Table I"
        ),
    )
    _add_controller_options(cmp_)
    _add_executor_options(cmp_)
    _add_scenario_options(cmp_)


def _add_calibrate(sub: Any) -> None:
    cal = sub.add_parser("calibrate", help="loading runs on SUMO -> fitted MFD/NTM -> a calibration file")
    cal.add_argument("--mode", choices=("micro", "meso", "macro"), default="micro", help="plant of the loading runs")
    cal.add_argument("--scales", type=_positive_float("--scales"), nargs="+", default=[0.6, 0.8, 1.0])
    cal.add_argument("--seeds", type=_seed, nargs="+", default=[1, 2, 3])
    cal.add_argument("--heldout-seeds", type=_seed, nargs="+", default=[3], help="seeds kept out of the fit")
    cal.add_argument(
        "--rates", type=_positive_float("--rates"), nargs="*", default=[150.0], help="fixed-rate runs [veh/h]"
    )
    cal.add_argument("--workers", type=_workers, default=2)
    cal.add_argument("--out", type=Path, required=True, help="the calibration file to write (JSON)")
    cal.add_argument("--cache", type=Path, default=None, help="loading-run cache (default: next to --out)")
    cal.add_argument("--figures", type=Path, default=None, help="folder for the calibration figure")
    cal.add_argument("--timeout", type=_positive_float("--timeout"), default=None, help="wall-time limit per run [s]")
    cal.add_argument(
        "--no-validate", action="store_true", help="skip the macro-vs-SUMO validation on the held-out seeds"
    )
    cal.add_argument(
        "--receiving-evaluations",
        type=_integer_at_least(1, "--receiving-evaluations must be an integer >= 1"),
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
        type=_integer_at_least(0, "--ensemble-members must be an integer >= 0"),
        default=8,
        help="region models refitted on bootstrap resamples of the fitting seeds (default 8; 0: none)",
    )
    _add_scenario_options(cal)


def _add_calibrate_meso(sub: Any) -> None:
    from calibration.meso import MesoFitPlan

    plan = MesoFitPlan()
    cm = sub.add_parser(
        "calibrate-meso",
        help="fit SUMO meso's headways and jam threshold so meso's TTS (no control, PI) and critical "
        "accumulation match micro's; writes a meso calibration file",
    )
    cm.add_argument("--out", type=Path, required=True, help="the meso calibration file to write (JSON)")
    cm.add_argument("--cache", type=Path, default=None, help="episode cache (default: next to --out)")
    cm.add_argument("--fit-seeds", type=_seed, nargs="+", default=list(plan.fit_seeds))
    cm.add_argument("--heldout-seeds", type=_seed, nargs="+", default=list(plan.heldout_seeds))
    cm.add_argument("--free", type=_positive_float("--free"), nargs="+", default=list(plan.free_factors),
                    help="factors on SUMO's free-flow headways (tau_ff, tau_fj) to try")  # fmt: skip
    cm.add_argument("--jam", type=_positive_float("--jam"), nargs="+", default=list(plan.jam_factors),
                    help="factors on SUMO's jam headways (tau_jf, tau_jj) to try")  # fmt: skip
    cm.add_argument("--jam-threshold", type=_jam_threshold, nargs="+", default=list(plan.jam_thresholds),
                    help="segment occupancies above which a segment is jammed, to try (-1: SUMO's rule)")  # fmt: skip
    cm.add_argument("--recheck", type=_non_negative_float("--recheck"), nargs="+", default=list(plan.rechecks_s),
                    help="meso's retry intervals after a full segment [s] to try (0: SUMO's default)")  # fmt: skip
    cm.add_argument("--workers", type=_workers, default=2)
    cm.add_argument("--timeout", type=_positive_float("--timeout"), default=None, help="wall-time limit per run [s]")
    _add_scenario_options(cm)


def _add_sweep(sub: Any) -> None:
    sw = sub.add_parser("sweep", help="generalisation test: mean TTS vs demand scale or peakedness")
    sw.add_argument("parameter", choices=("demand_scale", "peakedness"))
    sw.add_argument("--values", type=_positive_float("--values"), nargs="+", default=None, help="default: the study's")
    sw.add_argument("--plant", choices=_names("plant"), default="macro")
    sw.add_argument("--controllers", choices=_names("controller"), nargs="+", default=["npc", "pi"])
    _add_controller_options(sw)
    sw.add_argument("--seeds", type=_seed, nargs="+", default=list(range(1, 11)))
    sw.add_argument("--out", type=Path, default=Path("results/sweeps"))
    _add_executor_options(sw)
    _add_scenario_options(sw)


#: train's pi-residual action designs (rl.spaces.PI_RESIDUAL_ACTIONS, named here so the CLI starts
#: without importing torch; a test keeps the two equal).
_PI_RESIDUAL_ACTIONS = ("pi-residual", "pi-residual-homogeneous")


def _add_train(sub: Any) -> None:
    tr = sub.add_parser(
        "train",
        help="train PPO (stable-baselines3) on a plant (macro: the calibrated model by default); saves DIR/policy.zip",
    )
    tr.add_argument("--plant", choices=_names("plant"), default="macro")
    tr.add_argument("--state", choices=_names("state"), default="6d", help="state design of the study")
    tr.add_argument(
        "--episodes", type=int, default=None, help="training episodes in total (default: 2400, twice the study's 1200)"
    )
    tr.add_argument(
        "--init",
        dest="init_policy",
        type=Path,
        default=None,
        help="fine-tune a saved policy (transfer; e.g. a macro policy on --plant micro) with the fine-tuning "
        "recipe: 24 episodes by default in batches of 4 (--plant meso: 240 in batches of 8), the best policy "
        "on --eval-seeds kept as DIR/best.zip",
    )
    tr.add_argument(
        "--stop-after",
        dest="stop_after_episodes",
        type=int,
        default=None,
        metavar="N",
        help="run in pieces: stop at the first update after N episodes in total and save the partial policy; "
        "the same command again (with a larger N, or without it) goes on to --episodes",
    )
    tr.add_argument(
        "--eval-seeds",
        type=_seed,
        nargs="+",
        default=None,
        help="validation seeds evaluated during training (with --init: default 4 5 6, the best policy is kept)",
    )
    tr.add_argument(
        "--out", dest="out_dir", type=Path, required=True, help="output folder (checkpoints, logs, policy.zip)"
    )
    tr.add_argument("--seed", type=_seed, default=1, help="seed of PPO and of the training replications")
    tr.add_argument(
        "--gamma",
        type=_positive_float("--gamma"),
        default=None,
        help="discount (default 0.9; the study: 0.95, 0.9, 0.85)",
    )
    _add_train_designs(tr)
    tr.add_argument(
        "--envs",
        dest="n_envs",
        type=_workers,
        default=None,
        help="parallel envs (default: 2 SUMO worker processes or Ray actors; on macro the batch of 25)",
    )
    tr.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: SUMO envs in worker processes (macro: one batched plant); ray: each env a Ray actor that "
        "owns one SUMO process (a dead or hung worker is replaced and its episode replayed)",
    )
    tr.add_argument(
        "--address", dest="ray_address", default=None, help="with --executor ray: the cluster (default: a local Ray)"
    )
    tr.add_argument("--no-progress", dest="progress_bar", action="store_false", help="no progress bar")
    _add_scenario_options(tr)


def _add_train_designs(tr: Any) -> None:
    """train's choices of what a policy is trained across and what its actions set."""
    tr.add_argument(
        "--randomise",
        choices=("none", "calibration", "demand", "both"),
        default="none",
        help="macro: what each training episode draws: a member of the calibration's ensemble, a demand "
        "(factor 0.8..1.2 of --demand-scale, peakedness 1..3), or both (default none)",
    )
    tr.add_argument(
        "--action",
        choices=_names("action"),
        default="homogeneous",
        help="one rate for every meter (the study's); one rate whose total is split over the gates by "
        "queue balancing; one per class of gates of equal demand share (see --feeder-skew); one per gate; "
        "a correction of PI's rate (up to +-100 veh/h per gate, --residual-reach), split by queue balancing "
        "as pi-balanced; the same correction with every gate at the corrected rate (a = 0 is PI)",
    )
    tr.add_argument(
        "--residual-reach",
        dest="residual_veh_h",
        type=_positive_float("--residual-reach"),
        default=None,
        metavar="VEH_H",
        help="pi-residual actions: how far a = +-1 moves PI's rate [veh/h per gate] (default 100); a smaller "
        "reach keeps the policy near PI",
    )


def _add_report(sub: Any) -> None:
    rep = sub.add_parser("report", help="rewrite the tables and figures of a comparison folder from its stored results")
    rep.add_argument("folder", type=Path)


_TABLE_COLUMNS = (
    "plant",
    "controller",
    "seed",
    "tts_h",
    "tts_inside_h",
    "tts_outside_h",
    "trips_generated",
    "trips_completed",
    "teleports",
    "status",
)

#: evaluate's exit status: every episode completed / one failed / usage or input error / none
#: failed but one was truncated or stalled (its TTS a lower bound).
EXIT_OK, EXIT_FAILED, EXIT_ERROR, EXIT_INCOMPLETE = 0, 1, 2, 3


def _print_table(records: Sequence[EpisodeRecord]) -> None:
    print(" ".join(f"{c:>15s}" for c in _TABLE_COLUMNS))
    for r in records:
        cells = []
        for c in _TABLE_COLUMNS:
            v = getattr(r, c)
            cells.append(f"{v:15.1f}" if isinstance(v, float) else f"{v!s:>15s}")
        print(" ".join(cells))


def _episodes_exit_status(records: Sequence[EpisodeRecord]) -> int:
    if any(r.status == "failed" for r in records):
        return EXIT_FAILED
    return EXIT_OK if all(r.is_complete for r in records) else EXIT_INCOMPLETE


def _output_folder(path: Path, option: str = "--out") -> Path:
    """``path`` as a folder to write into, created now; one clear line when it cannot be."""
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: is a file; name a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot be created ({exc.strerror})") from None
    return path


def _cache_folder(cache: Path | None, out: Path) -> Path:
    """--cache as given, or the folder next to the output file ``out`` (``<stem>-runs``)."""
    return _output_folder(cache or out.with_name(out.stem + "-runs"), "--cache")


def _output_file(path: Path, option: str = "--out") -> Path:
    """``path`` as a file to write, its folder created now; one clear line when it cannot be."""
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; name the file to write")
    _output_folder(path.parent, f"{option} {path}: its folder")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; exit status 0 on success, 2 (one line on stderr) on bad input, and
    for evaluate 1 when an episode failed or 3 when one was truncated or stalled."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _HANDLERS[args.command](args)
    except (ValueError, RuntimeError) as exc:
        print(f"perimeter-dual: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except MemoryError:
        print("perimeter-dual: error: out of memory (is the demand scale or the grid far too large?)", file=sys.stderr)
        return EXIT_ERROR


def _evaluate(args: argparse.Namespace) -> int:
    from perimeter_dual.core.store import strict_json
    from perimeter_dual.experiments.executor import run_specs
    from perimeter_dual.experiments.factory import RunSpec

    scenario = _scenario_from(args)
    opts = _controller_options(args)
    calibration = _calibration_from(args, scenario)
    specs = [
        RunSpec(args.plant, c, seed, scenario.to_dict(), calibration, opts.get(c, {}))
        for c in args.controller
        for seed in args.seeds
    ]

    def progress(spec: RunSpec, record: EpisodeRecord, done: int, total: int) -> None:
        print(
            f"[{done}/{total}] {spec.controller} seed {spec.seed}: TTS {record.tts_h:.0f} h ({record.status})",
            file=sys.stderr,
            flush=True,
        )

    records = run_specs(specs, workers=args.workers, on_done=progress, executor=args.executor, address=args.address)
    if args.json:
        for r in records:
            print(json.dumps(strict_json(r.to_json(with_series=args.series)), sort_keys=True, allow_nan=False))
    else:
        _print_table(records)
    return _episodes_exit_status(records)


def _compare(args: argparse.Namespace) -> int:
    from perimeter_dual.experiments.compare import PROFILES, available_plants, compare

    scenario = _scenario_from(args)
    profile = PROFILES[args.profile]
    result = compare(
        _output_folder(args.out),
        scenario=scenario,
        plants=args.plants or available_plants(profile),
        controllers=args.controllers or list(_names("controller")),
        profile=profile,
        workers=args.workers,
        calibration=_calibration_from(args, scenario),
        controller_options=_controller_options(args),
        executor=args.executor,
        address=args.address,
        state_designs=args.state_designs,
    )
    print(result["summary"])
    print(f"tables and figures in {args.out}", file=sys.stderr)
    return EXIT_OK


def _calibrate(args: argparse.Namespace) -> int:
    from calibration.calibrate import calibrate, check_calibratable, ensemble_markdown, fit_markdown
    from calibration.loading import LoadingPlan
    from calibration.targets import targets_markdown
    from perimeter_dual.experiments.factory import BUILDERS

    scenario = _scenario_from(args)
    plan = LoadingPlan(
        scales=tuple(args.scales),
        seeds=tuple(args.seeds),
        fixed_rates_veh_h=tuple(args.rates),
        heldout_seeds=tuple(args.heldout_seeds),
        mode=args.mode,
    )
    check_calibratable(plan)
    out = _output_file(args.out)
    cache = _cache_folder(args.cache, out)
    figures = _output_folder(args.figures or out.parent, "--figures")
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
            seeds=args.heldout_seeds,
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


def _sweep(args: argparse.Namespace) -> int:
    from perimeter_dual.experiments.sweeps import sweep

    scenario = _scenario_from(args)
    result = sweep(
        _output_folder(args.out),
        scenario=scenario,
        plant=args.plant,
        parameter=args.parameter,
        values=args.values,
        controllers=args.controllers,
        seeds=args.seeds,
        workers=args.workers,
        calibration=_calibration_from(args, scenario),
        controller_options=_controller_options(args),
        executor=args.executor,
        address=args.address,
    )
    print(result["markdown"])
    print(f"figure: {result['figure']}", file=sys.stderr)
    return EXIT_OK


def _calibrate_meso(args: argparse.Namespace) -> int:
    from calibration.meso import MesoFitPlan, calibrate_meso, meso_markdown, write_meso_file
    from macro.builders import resolve_calibration
    from perimeter_dual.core.versions import versions
    from perimeter_dual.experiments.factory import BUILDERS

    scenario = _scenario_from(args)
    plan = MesoFitPlan(
        fit_seeds=tuple(args.fit_seeds),
        heldout_seeds=tuple(args.heldout_seeds),
        free_factors=tuple(args.free),
        jam_factors=tuple(args.jam),
        jam_thresholds=tuple(args.jam_threshold),
        rechecks_s=tuple(args.recheck),
    )
    out = _output_file(args.out)
    cache = _cache_folder(args.cache, out)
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


#: How train's errors name what is not one flag (the flags themselves are read from the parser).
_TRAIN_PHRASES = {
    "vectorisation": "--executor",
    "vectorisation=ray": "--executor ray",
    "the batched macro plant": "--plant macro",
    "a pi-residual action": f"new {' or '.join(_PI_RESIDUAL_ACTIONS)} policy (--action)",
}


def _train_flags() -> dict[str, str]:
    """The flag of each TrainConfig (or Recipe) field the train command sets, by the field's name
    (each flag's ``dest`` is its field), for TrainConfigError.render."""
    train_parser = build_parser()._subparsers._group_actions[0].choices["train"]  # type: ignore[union-attr]
    flags = {a.dest: a.option_strings[0] for a in train_parser._actions if a.option_strings}
    return {**flags, **_TRAIN_PHRASES}


def _train_config(args: argparse.Namespace) -> Any:
    """The parsed train options as a TrainConfig, which validates them. Every flag whose ``dest``
    is a field of TrainConfig or of its Recipe goes there as given (a new training option is a
    field and its flag, nothing here); with --init the fine-tuning recipe and validation seeds
    are the defaults; --executor names the vectorisation."""
    from dataclasses import fields

    from perimeter_dual.rl.training import (
        DEFAULT_RECIPE,
        MESO_FINE_TUNING,
        MICRO_FINE_TUNING,
        VALIDATION_SEEDS,
        Recipe,
        TrainConfig,
    )

    given = {k: v for k, v in vars(args).items() if v is not None}
    special = {"out_dir", "scenario", "recipe", "calibration", "vectorisation", "eval_seeds"}
    options = {k: v for k, v in given.items() if k in {f.name for f in fields(TrainConfig)} - special}
    fine_tuning = args.init_policy is not None
    base = DEFAULT_RECIPE if not fine_tuning else (MESO_FINE_TUNING if args.plant == "meso" else MICRO_FINE_TUNING)
    recipe = base.replace(**{k: v for k, v in given.items() if k in {f.name for f in fields(Recipe)}})
    scenario = _scenario_from(args)
    eval_seeds = args.eval_seeds if args.eval_seeds is not None else (VALIDATION_SEEDS if fine_tuning else ())
    return TrainConfig(
        **options,
        out_dir=_output_folder(args.out_dir),
        scenario=scenario,
        recipe=recipe,
        calibration=_calibration_from(args, scenario) if args.plant == "macro" else None,
        vectorisation="ray" if args.executor == "ray" else "auto",
        eval_seeds=tuple(eval_seeds),
    )


def _train(args: argparse.Namespace) -> int:
    from perimeter_dual.rl.training import TrainConfigError, Trainer

    try:
        result = Trainer(_train_config(args)).train()
    except TrainConfigError as exc:
        raise ValueError(exc.render(_train_flags())) from None
    print(
        f"policy: {result.policy_path} ({result.episodes} episodes, {result.updates} updates, "
        f"{result.wall_s_total:.0f} s of training)"
    )
    if not result.complete:
        print(
            f"partial: {result.episodes} of {result.budget_episodes} episodes; the same command again goes on "
            "(with a larger --stop-after, or without it to finish)"
        )
    if result.best_evaluation is not None:
        best = result.best_evaluation
        print(
            f"best on seeds {best['seeds']}: {result.best_policy_path} (after {best['episodes']} episodes, "
            f"mean TTS {best['mean_tts_h']:.1f} h)"
        )
    return EXIT_OK


def _report(args: argparse.Namespace) -> int:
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
    return EXIT_FAILED if stored.left_out else EXIT_OK


_HANDLERS = {
    "evaluate": _evaluate,
    "compare": _compare,
    "calibrate": _calibrate,
    "calibrate-meso": _calibrate_meso,
    "sweep": _sweep,
    "train": _train,
    "report": _report,
}


if __name__ == "__main__":
    raise SystemExit(main())
