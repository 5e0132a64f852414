"""Scaling of SUMO episodes over worker processes: N episodes on N workers vs one on one.

Each episode runs in its own spawned process (libsumo: one simulation per process). On this
2-core machine, 2 episodes on 2 workers should take little more than one on one: the
efficiency t(1 on 1) / t(N on N) is asserted above 0.6 and written to parallel_scaling.json.
Quick profile: meso at the default demand; full profile: micro.
"""

from __future__ import annotations

import os
import time

from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec


def test_n_episodes_on_n_workers(profile, write_result):
    plant = "meso" if profile == "quick" else "micro"
    scenario = DEFAULT_SCENARIO.to_dict()
    cores = os.cpu_count() or 1
    rows = []
    for n in sorted({1, min(2, cores), cores}):
        specs = [RunSpec(plant, "pi", seed, scenario) for seed in range(1, n + 1)]
        start = time.perf_counter()
        records = run_specs(specs, workers=n)
        wall = time.perf_counter() - start
        assert all(r.status != "failed" for r in records), [r.message for r in records]
        rows.append({"workers": n, "episodes": n, "wall_s": wall, "tts_h": [r.tts_h for r in records]})
    base = rows[0]["wall_s"]
    for row in rows:
        row["efficiency"] = base / row["wall_s"]
    write_result("parallel_scaling", {"plant": plant, "rows": rows})
    print(rows)
    # the same seed gives the same TTS whatever the number of workers
    assert rows[-1]["tts_h"][0] == rows[0]["tts_h"][0]
    assert rows[-1]["efficiency"] > 0.6
