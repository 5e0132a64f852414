"""Every point of the meso retry-interval grid on the held-out seeds (issue 17).

``docs/research/meso_recheck.json`` (``perimeter-dual calibrate-meso --recheck ...``) chose one
point of its grid on fitting seeds 1-5 and checked only that one on held-out seeds 6-10. This runs
every point of that grid with no control and PI on the held-out seeds too, so that the fit and the
held-out errors of each can be set side by side, with the spread of meso's no-control TTS across
seeds (the retry makes it wander). Micro's TTS is the calibration file's own (the same trips); the
meso episodes come from the calibration's cache where they are there::

    python docs/research/meso_recheck.py --cache CACHE --out docs/research/meso_recheck_heldout

It writes ``OUT.json`` and ``OUT.md`` atomically (about 5 minutes on one core from an empty cache).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from calibration.loading import run_loading
from calibration.meso import _episode_jobs, _errors, _tts_by_controller, meso_parameters
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.factory import BUILDERS

CALIBRATION = Path(__file__).parent / "meso_recheck.json"
FACTORS = ("free", "jam", "jam_threshold", "recheck_s")


def _point(doc: dict[str, Any], grid_point: dict[str, Any], cache: Path, workers: int) -> dict[str, Any]:
    """One grid point on the held-out seeds: its errors against micro and meso's per-seed TTS."""
    seeds = tuple(doc["plan"]["heldout_seeds"])
    params = meso_parameters(*(grid_point[name] for name in FACTORS))
    jobs = _episode_jobs(DEFAULT_SCENARIO, "meso", seeds, doc["mfd"]["micro_critical_accumulation_veh"], params)
    meso = _tts_by_controller(
        run_loading(DEFAULT_SCENARIO, None, builders=BUILDERS, cache_dir=cache, workers=workers, jobs=jobs)
    )
    micro = {c: {int(s): v for s, v in per_seed.items()} for c, per_seed in doc["micro_tts_h"].items()}
    return {
        **{name: grid_point[name] for name in FACTORS},
        "fit_errors": grid_point["fit_errors"],
        "heldout_errors": _errors(meso, micro),
        "heldout_meso_tts_h": {c: [meso[c][s] for s in seeds] for c in meso},
        "heldout_npc_sd_h": float(np.std([meso["npc"][s] for s in seeds], ddof=1)),
    }


def _markdown(points: list[dict[str, Any]], micro_npc_sd_h: float) -> str:
    lines = [
        f"Each point of the retry-interval grid, fitting seeds 1-5 and held-out seeds 6-10 (micro's no-control "
        f"standard deviation on the held-out seeds: {micro_npc_sd_h:,.0f} h).",
        "",
        "| free | jam | jam threshold | recheck [s] | no control, fit | no control, held out | PI, fit | "
        "PI, held out | held-out no-control sd [h] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in points:
        f, h = p["fit_errors"], p["heldout_errors"]
        lines.append(
            f"| {p['free']:g} | {p['jam']:g} | {p['jam_threshold']:g} | {p['recheck_s']:g} | {f['npc']:+.1%} | "
            f"{h['npc']:+.1%} | {f['pi']:+.1%} | {h['pi']:+.1%} | {p['heldout_npc_sd_h']:,.0f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="the calibration's cache (runs read, not rerun)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    doc = json.loads(CALIBRATION.read_text())
    points = [_point(doc, g, args.cache, args.workers) for g in doc["grid"]]
    heldout = [str(s) for s in doc["plan"]["heldout_seeds"]]
    micro_sd = float(np.std([doc["micro_tts_h"]["npc"][s] for s in heldout], ddof=1))
    out = {
        "calibration": str(CALIBRATION.name),
        "points": points,
        "micro_heldout_npc_sd_h": micro_sd,
        "versions": versions(),
    }
    atomic_write_json(args.out.with_suffix(".json"), out)
    markdown = _markdown(points, micro_sd)
    atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())
    print(markdown)


if __name__ == "__main__":
    main()
