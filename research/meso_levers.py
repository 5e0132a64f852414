"""Meso's levers outside the calibration grid: segment length, signal flow penalty, meso's demand,
lane queues (issue 17).

Each point is the meso calibration's (free-flow factor, jam factor, jam threshold) with SUMO's
segment length ``edge_length_m`` and ``tls_flow_penalty`` (:class:`micro.meso.MesoParameters`)
and a factor on meso's demand (the scenario's ``demand_scale`` times it: the demand scale at which
meso congests like micro); the points of ``LANE_QUEUE_POINTS`` also give every lane of a segment
its own queue (``lane_queue``, SUMO's ``--meso-lane-queue``). Each is run with no control and PI
(set-point 1,100.8 veh) on the fitting seeds 1-5 of ``perimeter-dual calibrate-meso``; errors are
against micro's mean TTS on the same seeds, at micro's demand. Pass the calibration's cache
(``--cache`` of ``calibrate-meso``) so that micro's runs are read, not rerun::

    python -m research.meso_levers --cache CACHE --out docs/research/meso_levers

It writes ``OUT.json`` atomically. The threshold 0.35 is not listed: no control gridlocks there
(episodes truncated at the cap after 390 s each).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration.loading import run_loading
from calibration.meso import episode_jobs, meso_parameters, tts_by_controller, tts_errors
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.factory import BUILDERS

SETPOINT_VEH = 1100.8
SEEDS = (1, 2, 3, 4, 5)
#: A lever point: (free, jam, jam threshold, segment length [m], signal flow penalty, demand factor).
Point = tuple[float, float, float, float, float, float]
#: The points run with SUMO's segment queues; the shipped point first.
POINTS: tuple[Point, ...] = (
    (1.15, 2.4, 0.4, 98.0, 0.0, 1.0),
    (1.15, 2.4, 0.4, 50.0, 0.0, 1.0),
    (1.15, 3.0, 0.4, 50.0, 0.0, 1.0),
    (1.15, 3.5, 0.4, 50.0, 0.0, 1.0),
    (1.15, 2.4, 0.4, 75.0, 0.0, 1.0),
    (1.15, 2.8, 0.4, 75.0, 0.0, 1.0),
    (1.15, 2.4, 0.4, 170.0, 0.0, 1.0),
    (1.15, 2.8, 0.4, 170.0, 0.0, 1.0),
    (1.0, 2.8, 0.4, 170.0, 0.0, 1.0),
    (1.0, 3.0, 0.4, 170.0, 0.0, 1.0),
    (1.0, 3.2, 0.4, 170.0, 0.0, 1.0),
    (0.9, 3.0, 0.4, 170.0, 0.0, 1.0),
    (0.9, 3.4, 0.4, 170.0, 0.0, 1.0),
    (1.15, 2.4, 0.4, 98.0, 0.5, 1.0),
    (1.15, 2.4, 0.4, 98.0, 1.0, 1.0),
    (1.15, 2.4, 0.4, 98.0, 0.0, 0.9),
    (1.15, 2.4, 0.4, 98.0, 0.0, 1.1),
    (1.15, 2.8, 0.4, 98.0, 0.0, 0.9),
    (1.0, 2.8, 0.4, 170.0, 0.0, 0.9),
    (1.0, 3.0, 0.4, 170.0, 0.0, 0.9),
    (1.0, 3.2, 0.4, 170.0, 0.0, 0.9),
    (1.0, 2.6, 0.4, 170.0, 0.0, 1.1),
    (1.15, 2.0, 0.4, 98.0, 0.0, 1.1),
    (1.0, 2.0, 0.4, 98.0, 0.0, 1.1),
    (0.9, 2.0, 0.4, 98.0, 0.0, 1.1),
    (1.0, 2.2, 0.4, 98.0, 0.0, 1.05),
    (1.0, 2.4, 0.4, 98.0, 0.0, 1.05),
    (1.0, 2.0, 0.4, 170.0, 0.0, 1.1),
    (1.0, 2.2, 0.4, 170.0, 0.0, 1.05),
)
#: The same kind of points, run with one queue per lane.
LANE_QUEUE_POINTS: tuple[Point, ...] = (
    (1.15, 2.4, 0.4, 98.0, 0.0, 1.0),
    (1.15, 2.7, 0.4, 98.0, 0.0, 1.0),
    (1.15, 3.0, 0.4, 98.0, 0.0, 1.0),
)


def _run(jobs: list[dict[str, Any]], cache: Path, scenario: Scenario) -> dict[str, dict[int, float]]:
    return tts_by_controller(run_loading(scenario, None, builders=BUILDERS, cache_dir=cache, jobs=jobs))


def lever_points(
    cache: Path,
    points: list[tuple[Point, bool]],
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    seeds: tuple[int, ...] = SEEDS,
    setpoint_veh: float = SETPOINT_VEH,
) -> dict[str, Any]:
    """Micro's no control and PI on ``seeds``, then each ``(point, lane_queue)`` of ``points`` on
    meso (at ``scenario``'s demand scale times the point's factor): its errors against micro's mean
    TTS and its TTS per seed (runs read from ``cache`` where they are there)."""
    micro = _run(episode_jobs(scenario, "micro", seeds, setpoint_veh, None), cache, scenario)
    out: dict[str, Any] = {"seeds": list(seeds), "versions": versions(), "micro_mean_tts_h": {}, "points": []}
    out["micro_mean_tts_h"] = {c: float(np.mean(list(v.values()))) for c, v in micro.items()}
    for (free, jam, threshold, edge, penalty, demand), lane_queue in points:
        params = replace(
            meso_parameters(free, jam, threshold), edge_length_m=edge, tls_flow_penalty=penalty, lane_queue=lane_queue
        )
        at_demand = replace(scenario, demand_scale=scenario.demand_scale * demand)
        tts = _run(episode_jobs(at_demand, "meso", seeds, setpoint_veh, params), cache, at_demand)
        out["points"].append(
            {
                "free": free,
                "jam": jam,
                "jam_threshold": threshold,
                "edge_length_m": edge,
                "tls_flow_penalty": penalty,
                "demand_factor": demand,
                "lane_queue": lane_queue,
                "errors": tts_errors(tts, micro),
                "tts_h": {c: [v[s] for s in seeds] for c, v in tts.items()},
            }
        )
        print(f"{out['points'][-1]['errors']} {free} {jam} {edge} {demand} {lane_queue}", flush=True)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="the meso calibration's cache (runs read, not rerun)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json is written")
    args = parser.parse_args(argv)
    points = [(point, False) for point in POINTS] + [(point, True) for point in LANE_QUEUE_POINTS]
    atomic_write_json(args.out.with_suffix(".json"), lever_points(args.cache, points))


if __name__ == "__main__":
    main()
