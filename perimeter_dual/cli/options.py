"""The command line's shared options: argument types that name their option, the scenario,
executor and controller options, output folders, the episode table and the exit statuses."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perimeter_dual.core.scenario import FEEDER_SIDES, Scenario

if TYPE_CHECKING:
    from perimeter_dual.core.records import EpisodeRecord


def bounded_float(name: str, *, zero_allowed: bool):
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


def positive_float(name: str):
    return bounded_float(name, zero_allowed=False)


def non_negative_float(name: str):
    return bounded_float(name, zero_allowed=True)


def unit_interval(name: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not 0.0 <= value <= 1.0:
            raise argparse.ArgumentTypeError(f"{name} must be a number in [0, 1]; got {text!r}")
        return value

    return parse


def parse_jam_threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--jam-threshold must be a number; got {text!r}") from None
    from micro.meso import is_jam_threshold

    if not is_jam_threshold(value):
        raise argparse.ArgumentTypeError(f"--jam-threshold must be -1 (SUMO's speed rule) or in (0, 1); got {text!r}")
    return value


def integer_at_least(low: int, message: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{message}; got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{message}; got {text!r}")
        return value

    return parse


seed_number = integer_at_least(0, "a seed must be a non-negative integer")


worker_count = integer_at_least(1, "--workers must be an integer >= 1")


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument(
        "--site",
        type=Path,
        default=None,
        help="an imported site's folder (`perimeter-dual network import`); default: the study grid",
    )
    g.add_argument(
        "--demand-scale",
        type=positive_float("--demand-scale"),
        default=None,
        help="multiplies both demand totals (default: the scenario's)",
    )
    g.add_argument(
        "--peakedness",
        type=positive_float("--peakedness"),
        default=None,
        help="r of the weights r^[0..4..0] (default 2)",
    )
    g.add_argument("--grid-blocks", type=int, default=None, help="blocks per side of the region (default 5)")
    g.add_argument(
        "--feeder-skew",
        type=positive_float("--feeder-skew"),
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


def scenario_from(args: argparse.Namespace) -> Scenario:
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
    if getattr(args, "site", None) is not None:
        from perimeter_dual.core.imported_site import load_site

        site = load_site(args.site)
        return Scenario(name=site.name, site=site).replace(**changes)
    return Scenario().replace(**changes)


#: The commands that take --site (report reads a comparison's sites from its runs).
_SITE_COMMANDS = ("evaluate", "calibrate", "compare", "sweep", "train")


def refuse_idle_flags(args: argparse.Namespace) -> None:
    """A flag that only means something beside another is refused without it, not ignored."""
    if getattr(args, "address", None) is not None and getattr(args, "executor", "ray") != "ray":
        raise ValueError("--address names a Ray cluster: use it with --executor ray")
    if getattr(args, "series", False) and not getattr(args, "json", False):
        raise ValueError("--series adds the time series to --json's lines: use it with --json")
    if getattr(args, "skewed_side", None) is not None and getattr(args, "feeder_skew", None) is None:
        raise ValueError("--skewed-side names the side --feeder-skew weights: use it with --feeder-skew")
    if getattr(args, "command", None) == "sweep" and args.parameter == "peakedness" and args.peakedness is not None:
        raise ValueError("--peakedness is what `sweep peakedness` varies: give its points with --values")
    if getattr(args, "site", None) is not None and args.command not in _SITE_COMMANDS:
        raise ValueError(
            f"--site runs with evaluate, calibrate, compare, sweep and train: {args.command} takes no site"
        )
    _refuse_repeats(args)


#: List options whose entries must be distinct (a repeated seed or controller doubles a row).
_DISTINCT = {
    "seeds": "--seeds",
    "controller": "--controller",
    "controllers": "--controllers",
    "plants": "--plants",
    "values": "--values",
    "state_designs": "--state-designs",
    "eval_seeds": "--eval-seeds",
}


def _refuse_repeats(args: argparse.Namespace) -> None:
    for dest, flag in _DISTINCT.items():
        value = getattr(args, dest, None)
        if isinstance(value, list) and len(set(value)) != len(value):
            twice = sorted({v for v in value if value.count(v) > 1}, key=str)
            raise ValueError(f"{flag} names {', '.join(map(str, twice))} more than once; name each once")


def add_executor_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=worker_count, default=2, help="parallel worker processes (or local Ray CPUs)")
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="local worker processes or Ray")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray instance)")


def calibration_from(
    args: argparse.Namespace,
    scenario: Scenario,
    *,
    plants: Sequence[str] = (),
    controllers: Sequence[str] = (),
    trains_ppo: bool = False,
) -> str | None:
    """--calibration as named; None: the default (the shipped calibration where it fits the network).
    Refused where no run of ``evaluate``, ``sweep``, ``train`` or ``compare`` would read it (SUMO
    plants with controllers that read none: it would be recorded, not used). ``compare`` gives
    its ``plants``, its ``controllers`` and whether it trains PPO on macro (``trains_ppo``: that
    training reads it)."""
    command = getattr(args, "command", None)
    if args.calibration is None or command not in ("evaluate", "sweep", "train", "compare"):
        return args.calibration
    from perimeter_dual.core.registry import REGISTRY

    if command != "compare":
        controllers = getattr(args, "controller", None) or getattr(args, "controllers", None) or []
    readers = [c for c in controllers if REGISTRY.entry("controller", c).calibrated]
    if command == "train":  # the plant trained on reads it, and a pi-residual policy's PI law
        readers = ["pi"] if str(getattr(args, "action", "")).startswith("pi-residual") else []
    plants = list(plants) if command == "compare" else [args.plant]
    if trains_ppo or readers or any(REGISTRY.entry("plant", p).calibrated for p in plants):
        return args.calibration
    takes = f"plant {plants[0]} takes none" if len(plants) == 1 else f"plants {', '.join(plants)} take none"
    what = f" and controller(s) {', '.join(controllers)} read none" if controllers else ""
    what = ", nor does its action" if command == "train" else what
    what += ", and ppo runs the --policy given (no training)" if command == "compare" and "ppo" in controllers else ""
    raise ValueError(
        f"--calibration {args.calibration}: no run here reads it ({takes}{what}); "
        "it is for the macro plant, PI's set-point and the MPC's and bang-bang's model: leave it out"
    )


def controller_options(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    opts: dict[str, dict[str, Any]] = {}
    if getattr(args, "rate", None) is not None:
        opts["fixed"] = {"rate_veh_h": args.rate}
    for option, key in (("horizon", "horizon_cycles"), ("accumulation_correction", "accumulation_correction")):
        if getattr(args, option, None) is not None:
            for mpc in ("mpc", "mpc-gates"):
                opts.setdefault(mpc, {})[key] = getattr(args, option)
    for option, key in (("setpoint_fraction", "setpoint_fraction"), ("setpoint_veh", "setpoint_veh")):
        if getattr(args, option, None) is not None:
            for pi in ("pi", "pi-balanced"):
                opts.setdefault(pi, {})[key] = getattr(args, option)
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
    "setpoint_veh": "--setpoint-veh",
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


def add_controller_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("controller options")
    g.add_argument("--rate", type=positive_float("--rate"), default=None, help="fixed: rate [veh/h per meter]")
    g.add_argument("--horizon", type=int, default=None, help="mpc: prediction horizon [control cycles] (default 20)")
    g.add_argument(
        "--accumulation-correction",
        type=unit_interval("--accumulation-correction"),
        default=None,
        help="mpc, mpc-gates: offset-free prediction, the weight in [0, 1] of the last cycle's prediction error "
        "of N in the disturbance the prediction adds each cycle (default 0: none)",
    )
    g.add_argument(
        "--setpoint-fraction",
        type=positive_float("--setpoint-fraction"),
        default=None,
        help="pi: set-point as a fraction of the critical accumulation (default 1)",
    )
    g.add_argument(
        "--setpoint-veh",
        type=positive_float("--setpoint-veh"),
        default=None,
        help="pi, pi-balanced: the set-point accumulation [veh] instead of the calibration's critical one "
        "(on an imported site: from `network mfd`); --setpoint-fraction multiplies it",
    )
    g.add_argument("--policy", type=Path, default=None, help="ppo: a policy .zip saved by `perimeter-dual train`")


def registry_names(kind: str) -> tuple[str, ...]:
    """The registry's names of ``kind``: every choice list of the CLI."""
    from perimeter_dual.core.registry import REGISTRY

    return REGISTRY.names(kind)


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
#: Ctrl-C (SIGINT): the shell's 128 + 2.
EXIT_INTERRUPTED = 130


def print_table(records: Sequence[EpisodeRecord]) -> None:
    print(" ".join(f"{c:>15s}" for c in _TABLE_COLUMNS))
    for r in records:
        cells = []
        for c in _TABLE_COLUMNS:
            v = getattr(r, c)
            cells.append(f"{v:15.1f}" if isinstance(v, float) else f"{v!s:>15s}")
        print(" ".join(cells))


def episodes_exit_status(records: Sequence[EpisodeRecord]) -> int:
    if any(r.status == "failed" for r in records):
        return EXIT_FAILED
    return EXIT_OK if all(r.is_complete for r in records) else EXIT_INCOMPLETE


def output_folder(path: Path, option: str = "--out") -> Path:
    """``path`` as a folder to write into, created now; one clear line when it cannot be."""
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: is a file; name a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{option} {path}: cannot be created ({exc.strerror})") from None
    return path


def folder_to_write(path: Path, option: str = "--out") -> Path:
    """``path`` as a folder its command makes when it starts writing (nothing is made now, so a
    command refused before then leaves nothing behind); one clear line when it cannot be made."""
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: is a file; name a folder")
    existing = next(p for p in (path, *path.absolute().parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"{option} {path}: cannot be created ({existing} is a file)")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {path}: cannot be created ({existing} is not writable)")
    return path


def cache_folder(cache: Path | None, out: Path) -> Path:
    """--cache as given, or the folder next to the output file ``out`` (``<stem>-runs``)."""
    return output_folder(cache or out.with_name(out.stem + "-runs"), "--cache")


def output_file(path: Path, option: str = "--out") -> Path:
    """``path`` as a file to write, its folder created now; one clear line when it cannot be."""
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; name the file to write")
    output_folder(path.parent, f"{option} {path}: its folder")
    return path
