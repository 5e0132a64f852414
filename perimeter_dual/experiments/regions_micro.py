"""The multi-region controllers on SUMO (issue 35): a site partition's micro plant
(:class:`micro.regions_plant.RegionsMicroPlant`: meters on the outer gates and on every boundary
edge, measured per region), paired over replication seeds against the single-region PI on the
outer perimeter.

Every (controller, seed) episode runs in a worker process of its own (libsumo runs one
simulation per process) and is stored as ``runs/<controller>-<seed>.json``, written atomically
and keyed by everything that made it: the site, the partition, the calibration the controllers
read, the demand scale, the controller, the seed, the plant's version and the package's and
SUMO's versions. A rerun into the same folder reuses every run whose key matches and runs the
rest (an interrupted comparison resumes); a run that failed is stored as failed and rerun.
``perimeter-dual regions compare ... --plant micro`` writes ``comparison.json``,
``comparison.md`` and ``accumulation.png`` as the macro comparison does.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from perimeter_dual.core.parallel import run_in_processes
from perimeter_dual.core.registry import REGISTRY, build_regions_controller
from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.regions import paired_against
from perimeter_dual.experiments.regions_compare import (
    check_comparison,
    check_policy_partition,
    comparison_markdown,
    draw_accumulation,
)
from perimeter_dual.experiments.regions_interfaces import InterfaceLog

__all__ = ["MICRO_REGIONS_VERSION", "run_regions_micro_comparison"]

#: Bump with any change of the micro plant or its controllers' wiring that moves a stored run.
MICRO_REGIONS_VERSION = 2  # 2: each run keeps its gates' and boundaries' figures
_REFERENCES = ("pi-outer", "npc")


def _run_key(job: dict[str, Any]) -> str:
    payload = {
        "site": job["site"].fingerprint(),
        "partition": job["partition"].fingerprint(),
        "calibration": hashlib.sha256(json.dumps(job["calibration"].to_dict(), sort_keys=True).encode()).hexdigest(),
        "demand_scale": job["demand_scale"],
        "controller": job["controller"],
        "seed": job["seed"],
        "plant_version": MICRO_REGIONS_VERSION,
        "versions": {k: v for k, v in versions().items() if k in ("perimeter_dual", "sumo", "casadi")},
    }
    if job.get("options"):  # a policy by its bytes, any other option as given
        payload["options"] = {
            k: hashlib.sha256(Path(v).read_bytes()).hexdigest() if k == "policy" else v
            for k, v in job["options"].items()
        }
    added = REGISTRY.entry("regions-controller", job["controller"]).key_entry_point
    if added is not None:  # a controller registered at run time: its builder made the run
        payload["entry_point"] = added
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def _episode(job: dict[str, Any]) -> dict[str, Any]:
    """One (controller, seed) episode on SUMO, in a worker process: its run record."""
    from micro.regions_plant import RegionsMicroPlant
    from perimeter_dual.controllers.regions import run_regions_episode
    from perimeter_dual.controllers.regions_mpc import RegionsMPC
    from perimeter_dual.core.scenario import Scenario

    site, calibration, scale = job["site"], job["calibration"], job["demand_scale"]
    scenario = Scenario(name=site.name, site=site, demand_scale=scale, control_cycle_s=calibration.cycle_s)
    plant = RegionsMicroPlant(scenario, job["partition"], calibration.plant(demand_scale=scale))
    REGISTRY.restore(job.get("registered", ()))  # what the parent registered after import
    controller = build_regions_controller(job["controller"], job.get("options"))
    log = InterfaceLog(plant.u_bounds)
    start = time.perf_counter()
    try:
        (summary,) = run_regions_episode(plant, controller, [job["seed"]], observe=log.observe, acted=log.act)
    finally:
        plant.close()
    record = {
        "tts_h": summary.tts_h,
        "tts_inside_h": list(summary.tts_inside_h),
        "tts_outside_h": summary.tts_outside_h,
        "status": summary.status.value,
        "trips_generated": summary.trips_generated,
        "trips_completed": summary.trips_completed,
        "simulated_s": summary.simulated_s,
        "extra": dict(summary.extra),
        "wall_s": time.perf_counter() - start,
        "accumulation_veh": [a.tolist() for a in log.first_accumulation],
        "interfaces": log.episodes()[0],
    }
    if isinstance(controller, RegionsMPC):
        record["median_solve_ms"] = 1000 * float(np.median(controller.solve_times_s))
        record["failed_solves"] = controller.failures
    return record


def _stored(path: Path, key: str) -> dict[str, Any] | None:
    """The stored record at ``path`` when its key matches and it completed its episode."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("key") != key or not isinstance(doc.get("record"), dict):
        return None
    return doc["record"] if doc["record"].get("status") != "failed" else None


def _records(jobs: list[dict[str, Any]], runs_dir: Path, workers: int, progress: bool) -> dict[tuple[str, int], Any]:
    """Every job's record: stored ones reused, the rest run (and stored) in worker processes."""
    records: dict[tuple[str, int], Any] = {}
    todo = []
    for job in jobs:
        path = runs_dir / f"{job['controller']}-{job['seed']}.json"
        found = _stored(path, job["key"])
        if found is None:
            todo.append(job)
        else:
            records[job["controller"], job["seed"]] = found
    if progress:
        print(f"regions compare (micro): {len(records)} stored, {len(todo)} to run", file=sys.stderr)
    started = time.perf_counter()

    def done(index: int, status: str, payload: Any) -> None:
        job = todo[index]
        record = payload if status == "ok" else {"status": "failed", "message": str(payload)[-2000:]}
        atomic_write_json(runs_dir / f"{job['controller']}-{job['seed']}.json", {"key": job["key"], "record": record})
        records[job["controller"], job["seed"]] = record
        if progress:
            n = sum(1 for j in todo if (j["controller"], j["seed"]) in records)
            tts = f"TTS {record['tts_h']:,.1f} veh h, {record['status']}" if status == "ok" else "FAILED"
            print(
                f"  [{n}/{len(todo)}] {job['controller']} seed {job['seed']}: {tts} "
                f"({time.perf_counter() - started:.0f} s in)",
                file=sys.stderr,
            )

    bare = [{k: v for k, v in j.items() if k != "key"} for j in todo]
    run_in_processes(_episode, bare, workers=workers, on_done=done)
    return records


def _runs(records: dict[tuple[str, int], Any], controllers: Sequence[str], seeds: Sequence[int]) -> dict[str, Any]:
    """Per controller, the tables' record (as the macro comparison's; a failed episode is left
    out of the TTS and pairs, its status "failed" and its message kept)."""
    runs = {}
    nan = float("nan")
    for name in controllers:
        rec = {s: records[name, s] for s in seeds}
        ok = {s: r for s, r in rec.items() if r.get("status") != "failed"}
        runs[name] = {
            "tts_h": {str(s): r["tts_h"] for s, r in ok.items()},
            "tts_inside_h": {str(s): r.get("tts_inside_h", []) for s, r in ok.items()},
            "tts_outside_h": {str(s): r.get("tts_outside_h", nan) for s, r in ok.items()},
            "status": {str(s): r["status"] for s, r in rec.items()},
            "teleports": {str(s): r["extra"].get("teleports", 0.0) for s, r in ok.items()},
            "wall_s": float(sum(r.get("wall_s", 0.0) for r in ok.values())),
            "failed": {str(s): r["message"] for s, r in rec.items() if r.get("status") == "failed"},
            "interfaces": {str(s): r["interfaces"] for s, r in ok.items() if "interfaces" in r},
        }
        solves = [r["median_solve_ms"] for r in ok.values() if "median_solve_ms" in r]
        if solves:
            runs[name]["median_solve_ms"] = float(np.median(solves))
            runs[name]["failed_solves"] = int(sum(r.get("failed_solves", 0) for r in ok.values()))
    return runs


def run_regions_micro_comparison(
    site: Any,
    partition: Any,
    calibration: Any,
    out: str | Path,
    *,
    seeds: Sequence[int] = tuple(range(1, 11)),
    demand_scale: float = 1.0,
    controllers: Sequence[str] = ("pi-outer", "greedy", "pi-regions", "mpc-regions"),
    options: dict[str, dict[str, Any]] | None = None,
    workers: int = 2,
    title: str = "",
    progress: bool = True,
) -> dict[str, Any]:
    """The ``controllers`` on SUMO, one episode per seed each, into ``out`` (resumable; see the
    module docstring). ``calibration``: the partition's, the controllers' model; ``options``: per
    controller, its builder's options (``{"ppo-regions": {"policy": FILE}}``)."""
    options = options or {}
    check_comparison(controllers, seeds, 0.0, demand_scale)
    check_policy_partition(options, partition.fingerprint())
    if demand_scale <= 0:
        raise ValueError(f"regions compare: demand_scale must be > 0 on SUMO; got {demand_scale!r}")
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    base = {"site": site, "partition": partition, "calibration": calibration, "demand_scale": float(demand_scale)}
    base["registered"] = REGISTRY.added()
    jobs = [{**base, "controller": c, "seed": int(s), "options": options.get(c)} for c in controllers for s in seeds]
    for job in jobs:
        job["key"] = _run_key(job)
    records = _records(jobs, out / "runs", workers, progress)
    runs = _runs(records, controllers, seeds)
    doc = {
        "title": title,
        "plant": "micro",
        "partition_fingerprint": partition.fingerprint(),
        "regions": [r.name for r in partition.regions],
        "boundaries": [[int(i), int(h)] for i, h, _ in partition.boundaries],
        "seeds": [int(s) for s in seeds],
        "noise_sigma": 0.0,
        "demand_scale": float(demand_scale),
        "open_boundary_edges": _open_boundaries(site, partition),
        "runs": runs,
        "paired": paired_against(runs, _REFERENCES),
        "versions": versions(),
    }
    atomic_write_json(out / "comparison.json", doc)
    atomic_write_bytes(out / "comparison.md", comparison_markdown(doc).encode())
    traces = {
        c: np.array(records[c, seeds[0]].get("accumulation_veh", [])) for c in controllers if "accumulation_veh" in
        records[c, seeds[0]]
    }  # fmt: skip
    draw_accumulation(traces, calibration, out / "accumulation.png")
    return doc


def _open_boundaries(site: Any, partition: Any) -> list[str]:
    """The boundary edges too short for a meter (open in every run)."""
    from micro.site_meters import build_metered_network

    network = build_metered_network(
        site,
        regions=[list(r.edges) for r in partition.regions],
        boundary_edges=[e for _, _, edges in partition.boundaries for e in edges],
    )
    return list(network.open_boundary_edges)
