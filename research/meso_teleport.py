"""Meso with its own teleport time: do its runs that lock up clear themselves (issue 17)?

At the ten-seed calibration's point (``docs/research/meso_recheck_20.json``: free 1.0, jam 2.1,
threshold 0.4, retry 2 s) two of meso's twenty no-control runs lock up (1.8x and 2.4x micro's TTS)
while the rest run light (median 0.82x). A vehicle stuck for the plant's ``time_to_teleport_s``
(300 s) jumps ahead in micro and meso alike; a shorter time in meso only
(:attr:`micro.meso.MesoParameters.time_to_teleport_s`) may clear the locked runs, so that the grid
can raise the light ones. Each ``--point FREE JAM THRESHOLD RECHECK TELEPORT`` (TELEPORT 0: the
plant's) runs with no control and PI on the calibration's fitting and held-out seeds; micro's TTS
is the calibration file's (the same trips, not rerun; the scenario is the file's too)::

    python -m research.meso_teleport --cache CACHE --out docs/research/meso_teleport \\
        --point 1.0 2.1 0.4 2 0 --point 1.0 2.1 0.4 2 120

It writes ``OUT.json`` and ``OUT.md`` atomically after every point (a rerun reads the finished
runs from the cache). The critical accumulation is not judged here: the teleport times tried
already fail the no-control target (see the research log).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration.loading import run_loading
from calibration.meso import episode_jobs, error_interval, format_interval, meso_parameters, tts_errors
from perimeter_dual.core import Scenario
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.factory import BUILDERS
from research import RESULTS_DIR, meso_recheck
from research.paired_runs import seed_text

CALIBRATION = RESULTS_DIR / "meso_recheck_20.json"
GRIDLOCK_RATIO = meso_recheck.GRIDLOCK_RATIO
CONTROLLERS = ("npc", "pi")


def _runs(
    scenario: Scenario, jobs: list[dict[str, Any]], cache: Path, workers: int
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    return run_loading(scenario, None, builders=BUILDERS, cache_dir=cache, workers=workers, jobs=jobs)


def _by_seed(runs: list[tuple[dict[str, Any], dict[str, Any]]], field: str) -> dict[str, dict[int, float]]:
    """``field`` of each run's record, per controller and seed."""
    out: dict[str, dict[int, float]] = {c: {} for c in CONTROLLERS}
    for job, record in runs:
        out[job["controller"]][int(job["seed"])] = float(record[field])
    return out


def teleport_point(doc: dict[str, Any], point: list[float], cache: Path, workers: int) -> dict[str, Any]:
    """One meso ``point`` (free, jam, threshold, recheck [s], teleport [s]; 0: the plant's) with no
    control and PI on the fitting and held-out seeds of calibration ``doc`` (a ``calibrate-meso``
    file, on its scenario): each error against micro's TTS in the file with its 95 % interval,
    meso's TTS and teleports per seed, and without control meso's ratio to micro by seed."""
    free, jam, threshold, recheck, teleport = point
    scenario = Scenario.from_dict(doc["scenario"])
    params = replace(meso_parameters(free, jam, threshold, recheck), time_to_teleport_s=teleport or None)
    setpoint = doc["mfd"]["micro_critical_accumulation_veh"]
    micro = {c: {int(s): v for s, v in per_seed.items()} for c, per_seed in doc["micro_tts_h"].items()}
    out: dict[str, Any] = {"free": free, "jam": jam, "jam_threshold": threshold, "recheck_s": recheck}
    out["time_to_teleport_s"] = teleport or None
    for part in ("fit", "heldout"):
        seeds = tuple(doc["plan"][f"{part}_seeds"])
        runs = _runs(scenario, episode_jobs(scenario, "meso", seeds, setpoint, params), cache, workers)
        tts, teleports = _by_seed(runs, "tts_h"), _by_seed(runs, "teleports")
        errors = tts_errors(tts, micro)
        out[part] = {c: {"error": errors[c], "ci95": list(error_interval(tts[c], micro[c]))} for c in CONTROLLERS}
        out[part]["meso_tts_h"] = {c: {str(s): v for s, v in sorted(tts[c].items())} for c in CONTROLLERS}
        out[part]["teleports"] = {c: {str(s): int(v) for s, v in sorted(teleports[c].items())} for c in CONTROLLERS}
    every = {int(s): v for part in ("fit", "heldout") for s, v in out[part]["meso_tts_h"]["npc"].items()}
    out["npc_ratio_by_seed"] = {str(s): v / micro["npc"][s] for s, v in sorted(every.items())}
    seeds = sorted(every)
    out["npc_correlation"] = float(np.corrcoef([every[s] for s in seeds], [micro["npc"][s] for s in seeds])[0, 1])
    return out


def _cell(part: dict[str, Any], controller: str) -> str:
    return f"{part[controller]['error']:+.1%} {format_interval(tuple(part[controller]['ci95']))}"


def _markdown(points: list[dict[str, Any]], plan: dict[str, Any]) -> str:
    lines = [
        f"Fitting seeds {seed_text(plan['fit_seeds'])}, held-out seeds {seed_text(plan['heldout_seeds'])}; "
        "each error is meso's mean TTS against micro's, with its 95 % interval paired by seed.",
        "",
        "| free | jam | threshold | retry [s] | meso teleport [s] | no control, fit | no control, held out | PI, fit | "
        f"PI, held out | no control, meso / micro: median, range | seeds over {GRIDLOCK_RATIO:g}x | "
        "teleports per no-control run (median) | correlation by seed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in points:
        ratios = p["npc_ratio_by_seed"]
        over = [s for s, r in ratios.items() if r > GRIDLOCK_RATIO]
        teleports = [v for part in ("fit", "heldout") for v in p[part]["teleports"]["npc"].values()]
        lines.append(
            f"| {p['free']:g} | {p['jam']:g} | {p['jam_threshold']:g} | {p['recheck_s']:g} | "
            f"{p['time_to_teleport_s'] or 'plant (300)'} | {_cell(p['fit'], 'npc')} | {_cell(p['heldout'], 'npc')} | "
            f"{_cell(p['fit'], 'pi')} | {_cell(p['heldout'], 'pi')} | {np.median(list(ratios.values())):.2f}, "
            f"{min(ratios.values()):.2f}-{max(ratios.values()):.2f} | {', '.join(over) or 'none'} | "
            f"{np.median(teleports):.0f} | {p['npc_correlation']:+.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = meso_recheck.calibration_parser(__doc__.splitlines()[0], CALIBRATION)
    parser.add_argument(
        "--point", type=float, nargs=5, action="append", required=True,
        metavar=("FREE", "JAM", "THRESHOLD", "RECHECK", "TELEPORT"), help="a meso point (TELEPORT 0: the plant's)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    doc = json.loads(args.calibration.read_text())
    out: dict[str, Any] = {"calibration": args.calibration.name, "points": [], "versions": versions()}
    for point in args.point:
        out["points"].append(teleport_point(doc, point, args.cache, args.workers))
        atomic_write_json(args.out.with_suffix(".json"), out)
        markdown = _markdown(out["points"], doc["plan"])
        atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())
        print(markdown, flush=True)


if __name__ == "__main__":
    main()
