"""The `perimeter-dual` command line.

Progress goes to stderr; tables (or, with --json, one JSON object per episode) go to stdout.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from perimeter_dual.cli.calibrate import add_calibrate, add_calibrate_meso, calibrate, calibrate_meso
from perimeter_dual.cli.network import add_network, network
from perimeter_dual.cli.options import (
    EXIT_ERROR,
    EXIT_FAILED,
    EXIT_INCOMPLETE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    refuse_idle_flags,
)
from perimeter_dual.cli.regions import add_regions, regions
from perimeter_dual.cli.runs import add_compare, add_evaluate, add_report, add_sweep, compare, evaluate, report, sweep
from perimeter_dual.cli.train import add_train, train

__all__ = ["EXIT_ERROR", "EXIT_FAILED", "EXIT_INCOMPLETE", "EXIT_INTERRUPTED", "EXIT_OK", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="perimeter-dual", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (
        add_evaluate,
        add_compare,
        add_calibrate,
        add_calibrate_meso,
        add_sweep,
        add_train,
        add_report,
        add_network,
        add_regions,
    ):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; exit status 0 on success, 2 (one line on stderr) on bad input, and
    for evaluate, compare and sweep 1 when an episode failed or 3 when one was truncated or
    stalled (compare and sweep write their tables first, which say which)."""
    from perimeter_dual.core.registry import REGISTRY

    REGISTRY.load_installed()  # plants and controllers other installed packages declare
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        refuse_idle_flags(args)
        return _HANDLERS[args.command](args)
    except (ValueError, RuntimeError) as exc:
        print(f"perimeter-dual: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except MemoryError:
        print("perimeter-dual: error: out of memory (is the demand scale or the grid far too large?)", file=sys.stderr)
        return EXIT_ERROR
    except OSError as exc:  # a disk full, a folder that is read-only: one line naming the path
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"perimeter-dual: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"perimeter-dual: {args.command} interrupted; {_KEPT[args.command]}", file=sys.stderr)
        return EXIT_INTERRUPTED


#: What an interrupted command kept, in the line Ctrl-C ends it with.
_KEPT = {
    "evaluate": "the episodes that finished are shown above (evaluate stores nothing)",
    "compare": "its finished runs are stored: the same command again runs only the rest",
    "sweep": "its finished runs are stored: the same command again runs only the rest",
    "calibrate": "its finished loading runs are cached: the same command again runs only the rest",
    "calibrate-meso": "its finished runs are cached: the same command again runs only the rest",
    "train": "its last checkpoint is kept: the same command again goes on from there",
    "report": "nothing was changed",
    "network": "an import writes its site folder whole or not at all; mfd keeps its finished loading runs: "
    "the same command again runs only the rest",
    "regions": "known-answer and partition write their files whole or not at all; mfd keeps its finished "
    "loading runs: the same command again runs only the rest",
}

_HANDLERS = {
    "evaluate": evaluate,
    "compare": compare,
    "calibrate": calibrate,
    "calibrate-meso": calibrate_meso,
    "sweep": sweep,
    "train": train,
    "report": report,
    "network": network,
    "regions": regions,
}
