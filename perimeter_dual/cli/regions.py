"""`regions`: several regions. ``regions known-answer`` runs the 2013 two-region system
(Geroliminis, Haddad and Ramezani) under no control, the greedy feedback, multi-region PI and
the multi-region MPC and writes its table, JSON and figure."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from perimeter_dual.cli.options import EXIT_OK, non_negative_float, output_folder, seed_number

__all__ = ["add_regions", "regions"]


def add_regions(sub: Any) -> None:
    reg = sub.add_parser("regions", help="several regions: the multi-region model's known answer")
    inner = reg.add_subparsers(dest="regions_command", required=True)
    ka = inner.add_parser(
        "known-answer",
        help="the 2013 two-region system: no control, greedy, multi-region PI and MPC, paired over seeds",
    )
    from perimeter_dual.experiments.regions import KNOWN_ANSWER_CONTROLLERS

    ka.add_argument("--out", type=Path, required=True, help="folder for known_answer.{json,md} and accumulation.png")
    ka.add_argument("--seeds", type=seed_number, nargs="+", default=list(range(1, 11)))
    ka.add_argument(
        "--noise-sigma",
        type=non_negative_float("--noise-sigma"),
        default=0.1,
        help="lognormal demand factor per cycle and OD flow (0: the paper's deterministic demand)",
    )
    ka.add_argument("--controllers", nargs="+", choices=list(KNOWN_ANSWER_CONTROLLERS), default=None)


def regions(args: Any) -> int:
    from perimeter_dual.experiments.regions import KNOWN_ANSWER_CONTROLLERS, run_known_answer

    out = output_folder(args.out)
    controllers = args.controllers or list(KNOWN_ANSWER_CONTROLLERS)
    run_known_answer(out, seeds=args.seeds, noise_sigma=args.noise_sigma, controllers=controllers)
    sys.stdout.write((out / "known_answer.md").read_text())
    return EXIT_OK
