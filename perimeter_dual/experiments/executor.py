"""Run episodes: in this process, or each in its own worker process.

Every micro/meso episode runs in a fresh worker process (see :mod:`perimeter_dual.core.parallel`);
a worker that dies is reported as a failed episode with its message, never hangs the sweep.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.parallel import run_in_processes
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.registry import REGISTRY, Entry
from perimeter_dual.core.runner import run_episode
from perimeter_dual.core.store import ResultStore
from perimeter_dual.core.types import EpisodeStatus
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.factory import RunSpec, build_controller, build_plant
from perimeter_dual.experiments.tables import controller_label

__all__ = ["EXECUTORS", "check_specs", "failed_record", "print_progress", "run_spec", "run_specs", "stored_record"]

EXECUTORS = ("local", "ray")


def print_progress(spec: RunSpec, record: EpisodeRecord, done: int, total: int) -> None:
    """One line per finished episode on stderr."""
    wall = record.wall_s if math.isfinite(record.wall_s) else 0.0
    print(
        f"[{done}/{total}] {spec.plant:5s} {controller_label(record):9s} seed {spec.seed:2d}: "
        f"TTS {record.tts_h:8.0f} h  ({record.status}, {wall:.1f} s)",
        file=sys.stderr,
        flush=True,
    )


def _state_design(spec: RunSpec) -> str | None:
    """The state design of a PPO spec's policy (None: another controller, or no readable policy)."""
    if spec.controller != "ppo" or "policy" not in spec.controller_options:
        return None
    from perimeter_dual.rl.policy_io import read_metadata

    try:
        return read_metadata(spec.controller_options["policy"]).state
    except (OSError, ValueError, KeyError):
        return None


def _build(spec: RunSpec) -> tuple[Any, Any]:
    """The spec's plant (nothing started) and controller, each given the run's calibration where it
    reads one (resolved once; an imported site has no default calibration: the builders that need
    one say so)."""
    scenario = spec.scenario_spec
    site_default = isinstance(scenario.site, ImportedSite) and spec.calibration is None
    calibration = None if site_default else spec.resolved_calibration()
    plant_calibration = calibration if REGISTRY.entry("plant", spec.plant).calibrated else None
    plant = build_plant(spec.plant, scenario, calibration=plant_calibration, options=spec.plant_options or None)
    try:
        return plant, _controller(spec, calibration)
    except BaseException:
        plant.close()
        raise


def check_specs(specs: Sequence[RunSpec]) -> None:
    """Build the plant and controller of each distinct (plant, controller) of ``specs`` without
    running them, so that one that cannot be built is refused (ValueError) before any episode."""
    seen: set[tuple[str, str]] = set()
    for spec in specs:
        if (spec.plant, spec.controller) not in seen:
            seen.add((spec.plant, spec.controller))
            plant, _ = _build(spec)
            plant.close()


def run_spec(spec: RunSpec, *, with_series: bool = True) -> EpisodeRecord:
    """Run one episode in this process and return its record.

    A PPO record also carries ``state_design``, the policy's state design ("1d", "2d", "6d").
    """
    plant, controller = _build(spec)
    try:
        result = run_episode(plant, controller, spec.seed)
    finally:
        plant.close()
    design = getattr(controller, "state_design", None) if spec.controller == "ppo" else None
    record = result.record(with_series=with_series)
    return replace(record, **_provenance(spec), controller=spec.controller, state_design=design)  # its registered name


def _controller(spec: RunSpec, calibration: Any) -> Any:
    """The spec's controller, given ``calibration`` where it reads one (PI, the MPCs, bang-bang)."""
    reads = REGISTRY.entry("controller", spec.controller).calibrated
    return build_controller(
        spec.controller, spec.scenario_spec, calibration=calibration if reads else None, options=spec.controller_options
    )


def _provenance(spec: RunSpec) -> dict[str, Any]:
    """What the experiment adds to a record: the run's key, calibration and options."""
    return {"key": spec.key(), "calibration": spec.calibration, "controller_options": dict(spec.controller_options)}


def failed_record(spec: RunSpec, message: str) -> EpisodeRecord:
    """The record of a spec whose episode raised or whose worker died."""
    return EpisodeRecord.failed(
        spec.plant,
        spec.controller,
        spec.seed,
        message,
        scenario=spec.scenario,
        versions=versions(),
        state_design=_state_design(spec),
        **_provenance(spec),
    )


def stored_record(store: ResultStore, spec: RunSpec) -> EpisodeRecord | None:
    """The stored record of ``spec`` (None: not run, or its run file unusable: said on stderr, it runs again)."""
    doc = store.get(spec.store_spec())
    if doc is None:
        return None
    try:
        return EpisodeRecord.from_json(doc)
    except ValueError as exc:
        print(
            f"perimeter-dual: stored run ignored, it runs again: {store.path_for(spec.store_spec())}: {exc}",
            file=sys.stderr,
        )
        return None


def _run_spec_job(job: dict[str, Any]) -> EpisodeRecord:
    """A worker's episode: the registry's added entries first (a spawned process has only the
    built-ins), then the spec."""
    REGISTRY.restore(job["registered"])
    return run_spec(RunSpec(**job["spec"]))


def _worker_jobs(specs: Sequence[RunSpec]) -> list[dict[str, Any]]:
    registered: tuple[Entry, ...] = REGISTRY.added()
    return [{"spec": spec.to_dict(), "registered": registered} for spec in specs]


def run_specs(
    specs: Sequence[RunSpec],
    *,
    workers: int = 1,
    store: ResultStore | None = None,
    in_process: bool | None = None,
    timeout_s: float | None = None,
    on_done: Callable[[RunSpec, EpisodeRecord, int, int], None] | None = None,
    executor: str = "local",
    address: str | None = None,
) -> list[EpisodeRecord]:
    """Run every spec not yet in ``store``; returns the records in the order of ``specs``.

    ``in_process`` (default: when every spec is macro, whose episodes take a fraction of a
    second) runs episodes in this process; otherwise each episode gets a fresh worker process,
    at most ``workers`` at once. ``timeout_s`` bounds one episode's wall time in a worker.
    ``on_done(spec, record, done, total)`` is called after each episode (progress).
    ``executor="ray"`` runs the episodes as Ray tasks on the cluster at ``address`` (None: a
    local Ray instance with ``workers`` CPUs); the results are the same either way.

    Every spec's controller is built here first, so a bad option fails at once with a
    ValueError instead of in every worker.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}; got {executor!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    results: dict[int, EpisodeRecord] = {}
    todo: list[int] = []
    for i, spec in enumerate(specs):
        cached = stored_record(store, spec) if store is not None else None
        if cached is not None:
            results[i] = cached
        else:
            todo.append(i)
    total, done = len(specs), len(results)
    for i in todo:
        _controller(specs[i], specs[i].calibration)
    if in_process is None:
        in_process = all(specs[i].plant == "macro" for i in todo)

    def finish(i: int, record: EpisodeRecord) -> None:
        nonlocal done
        results[i] = record
        done += 1
        if store is not None and record.status != EpisodeStatus.FAILED:
            store.put(specs[i].store_spec(), record.to_json())
        if on_done is not None:
            on_done(specs[i], record, done, total)

    if executor == "ray":
        from perimeter_dual.experiments.ray_executor import run_on_ray

        for j, (status, payload) in run_on_ray(
            _run_spec_job, _worker_jobs([specs[i] for i in todo]), address=address, workers=workers
        ):
            spec = specs[todo[j]]
            finish(todo[j], payload if status == "ok" else failed_record(spec, payload))
        return [results[i] for i in range(total)]

    if in_process:
        for i in todo:
            finish(i, run_spec(specs[i]))
        return [results[i] for i in range(total)]

    def worker_done(j: int, status: str, payload: Any) -> None:
        spec = specs[todo[j]]
        if status != "ok":
            print(f"episode {spec.plant}/{spec.controller}/seed {spec.seed} failed: {payload}", file=sys.stderr)
        finish(todo[j], payload if status == "ok" else failed_record(spec, payload))

    run_in_processes(
        _run_spec_job, _worker_jobs([specs[i] for i in todo]), workers=workers, timeout_s=timeout_s, on_done=worker_done
    )
    return [results[i] for i in range(total)]
