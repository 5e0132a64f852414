"""Every point of the meso retry-interval grid on the held-out seeds (issue 17).

``docs/research/meso_recheck.json`` (``perimeter-dual calibrate-meso --recheck ...``) chose one
point of its grid on fitting seeds 1-5 and checked only that one on held-out seeds 6-10. This runs
every point of that grid with no control and PI on the held-out seeds too, so that the fit and the
held-out errors of each can be set side by side, with the spread of meso's no-control TTS across
seeds (the retry makes it wander). Micro's TTS is the calibration file's own (the same trips); the
meso episodes come from the calibration's cache where they are there. The scenario is the
calibration file's own (the committed files': the default scenario)::

    python -m research.meso_recheck --cache CACHE --out docs/research/meso_recheck_heldout

``--calibration FILE`` judges another calibration's grid the same way (its own fitting and
held-out seeds); ``--chosen-only`` only its chosen point (from the cache: no new runs). Each
held-out error comes with its 95 % interval (meso's difference from micro paired by seed, as a
share of micro's mean). It writes ``OUT.json`` and ``OUT.md`` atomically (about 5 minutes on one
core from an empty cache).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from calibration.loading import run_loading
from calibration.meso import (
    episode_jobs,
    error_interval,
    format_interval,
    meso_parameters,
    tts_by_controller,
    tts_errors,
)
from perimeter_dual.core import Scenario
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.factory import BUILDERS
from research import RESULTS_DIR
from research.paired_runs import seed_text

CALIBRATION = RESULTS_DIR / "meso_recheck.json"
FACTORS = ("free", "jam", "jam_threshold", "recheck_s")
#: A no-control run this far over micro's on its seed counts as one of meso's outliers (a run that locks up).
GRIDLOCK_RATIO = 1.5


def _meso_tts(doc: dict[str, Any], params: Any, seeds: tuple[int, ...], cache: Path, workers: int) -> Any:
    """Meso's TTS per controller and seed on the calibration's scenario (from the cache where the
    calibration ran them)."""
    scenario = Scenario.from_dict(doc["scenario"])
    jobs = episode_jobs(scenario, "meso", seeds, doc["mfd"]["micro_critical_accumulation_veh"], params)
    return tts_by_controller(
        run_loading(scenario, None, builders=BUILDERS, cache_dir=cache, workers=workers, jobs=jobs)
    )


def grid_point_heldout(doc: dict[str, Any], grid_point: dict[str, Any], cache: Path, workers: int) -> dict[str, Any]:
    """One grid point of calibration ``doc`` (a ``calibrate-meso`` file) on its held-out seeds: its
    errors against micro and meso's per-seed TTS, and without control meso's ratio to micro on
    every seed (fitting and held out)."""
    seeds = tuple(doc["plan"]["heldout_seeds"])
    params = meso_parameters(*(grid_point[name] for name in FACTORS))
    meso = _meso_tts(doc, params, seeds, cache, workers)
    micro = {c: {int(s): v for s, v in per_seed.items()} for c, per_seed in doc["micro_tts_h"].items()}
    fit = _meso_tts(doc, params, tuple(doc["plan"]["fit_seeds"]), cache, workers)
    npc_by_seed = [[plant["npc"][s] for s in seeds] for plant in (meso, micro)]
    ratios = {s: v / micro["npc"][s] for s, v in {**fit["npc"], **meso["npc"]}.items()}
    return {
        **{name: grid_point[name] for name in FACTORS},
        "fit_errors": grid_point["fit_errors"],
        "heldout_errors": tts_errors(meso, micro),
        "heldout_errors_ci95": {c: list(error_interval(meso[c], micro[c])) for c in meso},
        "heldout_meso_tts_h": {c: [meso[c][s] for s in seeds] for c in meso},
        "heldout_npc_sd_h": float(np.std([meso["npc"][s] for s in seeds], ddof=1)),
        "heldout_npc_correlation": float(np.corrcoef(*npc_by_seed)[0, 1]),
        "npc_ratio_by_seed": {str(s): r for s, r in sorted(ratios.items())},
    }


def _ratio_cells(p: dict[str, Any]) -> str:
    """The median of meso's no-control ratio to micro over the seeds, and the seeds far over micro."""
    ratios = p["npc_ratio_by_seed"]
    over = [s for s, r in ratios.items() if r > GRIDLOCK_RATIO]
    return f"{np.median(list(ratios.values())):.2f} | {len(over)} of {len(ratios)} ({', '.join(over) or 'none'})"


def _held_out(p: dict[str, Any], controller: str) -> str:
    """The held-out error with its 95 % interval."""
    return f"{p['heldout_errors'][controller]:+.1%} {format_interval(p['heldout_errors_ci95'][controller])}"


def _markdown(points: list[dict[str, Any]], micro_npc_sd_h: float, plan: dict[str, Any]) -> str:
    which = "Each point" if len(points) > 1 else "The chosen point"
    lines = [
        f"{which} of the grid, fitting seeds {seed_text(plan['fit_seeds'])} and held-out seeds "
        f"{seed_text(plan['heldout_seeds'])} (micro's no-control standard deviation on the held-out seeds: "
        f"{micro_npc_sd_h:,.0f} h). Held out: the error and its 95 % interval, paired by seed.",
        "",
        "| free | jam | jam threshold | recheck [s] | no control, fit | no control, held out | PI, fit | "
        "PI, held out | held-out no-control sd [h] | no control: meso's and micro's correlation by seed | "
        f"no control, meso / micro by seed: median (all seeds) | seeds with meso over {GRIDLOCK_RATIO:g}x micro |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in points:
        f = p["fit_errors"]
        lines.append(
            f"| {p['free']:g} | {p['jam']:g} | {p['jam_threshold']:g} | {p['recheck_s']:g} | {f['npc']:+.1%} | "
            f"{_held_out(p, 'npc')} | {f['pi']:+.1%} | {_held_out(p, 'pi')} | {p['heldout_npc_sd_h']:,.0f} | "
            f"{p['heldout_npc_correlation']:+.2f} | {_ratio_cells(p)} |"
        )
    return "\n".join(lines) + "\n"


def calibration_parser(description: str, calibration: Path) -> argparse.ArgumentParser:
    """The options every script that judges meso against a calibration file takes: its run cache,
    the output stem, the worker count and the file (``calibration`` by default)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--cache", type=Path, required=True, help="a run cache (finished runs read, not rerun)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--calibration", type=Path, default=calibration, help="a calibrate-meso file")
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = calibration_parser(__doc__.splitlines()[0], CALIBRATION)
    parser.add_argument(
        "--chosen-only", action="store_true", help="only the calibration's chosen point (its held-out runs are cached)"
    )
    args = parser.parse_args(argv)
    doc = json.loads(args.calibration.read_text())
    grid = [g for g in doc["grid"] if not args.chosen_only or all(g[n] == doc["factors"][n] for n in FACTORS)]
    points = [grid_point_heldout(doc, g, args.cache, args.workers) for g in grid]
    heldout = [str(s) for s in doc["plan"]["heldout_seeds"]]
    micro_sd = float(np.std([doc["micro_tts_h"]["npc"][s] for s in heldout], ddof=1))
    out = {
        "calibration": str(args.calibration.name),
        "points": points,
        "micro_heldout_npc_sd_h": micro_sd,
        "versions": versions(),
    }
    atomic_write_json(args.out.with_suffix(".json"), out)
    markdown = _markdown(points, micro_sd, doc["plan"])
    atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())
    print(markdown)


if __name__ == "__main__":
    main()
