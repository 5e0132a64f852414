"""Run episodes: in this process, or each in its own worker process.

libsumo runs one simulation per process and parallel SUMO runs crash now and then, so every
micro/meso episode runs in a fresh worker process (spawned, not forked). A worker that dies
is reported as a failed episode with its exit code and message; it never hangs the sweep.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from perimeter_dual.core.runner import run_episode
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.factory import RunSpec, build_controller, build_plant
from perimeter_dual.experiments.store import ResultStore

__all__ = ["failed_record", "run_spec", "run_specs"]


def run_spec(spec: RunSpec, *, with_series: bool = True) -> dict[str, Any]:
    """Run one episode in this process and return its record."""
    scenario = spec.scenario_spec
    plant = build_plant(spec.plant, scenario, calibration=spec.calibration)
    try:
        controller = build_controller(
            spec.controller, scenario, calibration=spec.calibration, options=spec.controller_options
        )
        result = run_episode(plant, controller, spec.seed)
    finally:
        plant.close()
    record = result.record(with_series=with_series)
    record["controller_options"] = dict(spec.controller_options)
    record["calibration"] = spec.calibration
    return record


def failed_record(spec: RunSpec, message: str) -> dict[str, Any]:
    return {
        "plant": spec.plant,
        "controller": spec.controller,
        "seed": spec.seed,
        "status": "failed",
        "message": message,
        "tts_h": float("nan"),
        "tts_inside_h": float("nan"),
        "tts_outside_h": float("nan"),
        "trips_generated": float("nan"),
        "trips_completed": float("nan"),
        "teleports": 0,
        "scenario": spec.scenario,
        "controller_options": dict(spec.controller_options),
        "calibration": spec.calibration,
        "versions": versions(),
    }


def _worker(spec_dict: dict[str, Any], conn: Any) -> None:
    try:
        record = run_spec(RunSpec(**spec_dict))
        conn.send(("ok", record))
    except BaseException as exc:  # report everything, including SUMO's own errors
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=5)}"))
    finally:
        conn.close()


def run_specs(
    specs: Sequence[RunSpec],
    *,
    workers: int = 1,
    store: ResultStore | None = None,
    in_process: bool | None = None,
    timeout_s: float | None = None,
    on_done: Callable[[RunSpec, dict[str, Any], int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every spec not yet in ``store``; returns the records in the order of ``specs``.

    ``in_process`` (default: only when every spec is macro and workers == 1) runs episodes in
    this process; otherwise each episode gets a fresh worker process, at most ``workers`` at
    once. ``timeout_s`` bounds one episode's wall time in a worker. ``on_done(spec, record,
    done, total)`` is called after each episode (progress).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    results: dict[int, dict[str, Any]] = {}
    todo: list[int] = []
    for i, spec in enumerate(specs):
        cached = store.get(spec.to_dict()) if store is not None else None
        if cached is not None:
            results[i] = cached
        else:
            todo.append(i)
    total, done = len(specs), len(results)
    if in_process is None:
        in_process = workers == 1 and all(specs[i].plant == "macro" for i in todo)

    def finish(i: int, record: dict[str, Any]) -> None:
        nonlocal done
        results[i] = record
        done += 1
        if store is not None and record.get("status") != "failed":
            store.put(specs[i].to_dict(), record)
        if on_done is not None:
            on_done(specs[i], record, done, total)

    if in_process:
        for i in todo:
            finish(i, run_spec(specs[i]))
        return [results[i] for i in range(total)]

    ctx = mp.get_context("spawn")
    pending = list(todo)
    running: dict[int, tuple[Any, Any, float]] = {}
    while pending or running:
        while pending and len(running) < workers:
            i = pending.pop(0)
            parent, child = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_worker, args=(specs[i].to_dict(), child), daemon=True)
            proc.start()
            child.close()
            running[i] = (proc, parent, time.monotonic())
        for i, (proc, conn, started) in list(running.items()):
            message = None
            if conn.poll():
                try:
                    status, payload = conn.recv()
                except EOFError:
                    status, payload = "error", "worker closed its pipe without a result"
                proc.join(timeout=30)
                message = None if status == "ok" else payload
                record = payload if status == "ok" else failed_record(specs[i], payload)
            elif not proc.is_alive():
                proc.join()
                record = failed_record(specs[i], f"worker process died with exit code {proc.exitcode}")
            elif timeout_s is not None and time.monotonic() - started > timeout_s:
                proc.kill()
                proc.join()
                record = failed_record(specs[i], f"episode exceeded the time limit of {timeout_s} s")
            else:
                continue
            if message:
                print(
                    f"episode {specs[i].plant}/{specs[i].controller}/seed {specs[i].seed} failed: {message}",
                    file=sys.stderr,
                )
            del running[i]
            finish(i, record)
        time.sleep(0.05)
    return [results[i] for i in range(total)]
