"""The offset-free per-gate MPC on SUMO's validation seeds: does correcting the model's error in N help?

On the skewed scenario (the default with ``feeder_skew=3`` on the north side), SUMO seeds 11-13
(seeds 1-10 are kept for a final claim): PI, pi-balanced and ``mpc-gates`` (horizon 20) with
``accumulation_correction`` alpha = 0 (as shipped), 0.3 and 0.7 (``MPCOptions``). Run from
the repository root::

    python -m research.offset_free_mpc --store STORE --out docs/research/offset_free_mpc

It writes ``OUT.json`` atomically: TTS per seed, each run's status and the episode mean of the
disturbance estimate d [veh per cycle].
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec

SKEWED = DEFAULT_SCENARIO.replace(feeder_skew=3.0, skewed_side="north")
SEEDS = (11, 12, 13)
ALPHAS = (0.0, 0.3, 0.7)


def offset_free_runs(
    store: ResultStore,
    *,
    scenario: Scenario = SKEWED,
    seeds: tuple[int, ...] = SEEDS,
    alphas: tuple[float, ...] = ALPHAS,
    workers: int = 2,
) -> dict[str, Any]:
    """PI, pi-balanced and mpc-gates at each correction alpha on SUMO ``seeds``: TTS per seed, each
    run's status and the episode mean of the disturbance estimate."""
    runs: list[tuple[str, str, dict[str, Any]]] = [("pi", "pi", {}), ("pi-balanced", "pi-balanced", {})]
    for alpha in alphas:
        options = {"horizon_cycles": 20, "accumulation_correction": alpha}
        runs.append((f"mpc-gates, alpha {alpha}", "mpc-gates", options))
    specs = [RunSpec("micro", c, s, scenario.to_dict(), None, o) for _, c, o in runs for s in seeds]
    records = run_specs(specs, workers=workers, store=store)
    out: dict[str, Any] = {"seeds": list(seeds), "scenario": scenario.to_dict(), "versions": versions(), "runs": {}}
    for i, (label, _, options) in enumerate(runs):
        chunk = records[i * len(seeds) : (i + 1) * len(seeds)]
        out["runs"][label] = {
            "options": options,
            "tts_h": [r.tts_h for r in chunk],
            "mean_tts_h": float(np.mean([r.tts_h for r in chunk])),
            "status": [str(r.status) for r in chunk],
            "accumulation_error_veh_mean": [
                (r.controller_info or {}).get("accumulation_error_veh_mean") for r in chunk
            ],
        }
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="a result store (episodes read, not rerun)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json is written")
    args = parser.parse_args(argv)
    atomic_write_json(args.out.with_suffix(".json"), offset_free_runs(ResultStore(args.store)))


if __name__ == "__main__":
    main()
