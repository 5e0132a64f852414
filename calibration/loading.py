"""Loading runs on the SUMO plant and the samples they give.

A loading run is one SUMO episode under no control or a fixed metering rate, at one demand
scale and seed. Every run is cached on disk (one JSON file per run, keyed by its full
configuration), so a rerun only simulates what is missing. Runs execute in worker processes
(libsumo: one simulation per process).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calibration.builders import Builders
from calibration.fit import MFDSamples
from perimeter_dual.core.demand import sample_trips
from perimeter_dual.core.parallel import run_in_processes
from perimeter_dual.core.runner import run_episode
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import ResultStore

if TYPE_CHECKING:
    from micro.meso import MesoParameters

__all__ = [
    "LoadingPlan",
    "loading_episode",
    "loading_jobs",
    "pi_loading_jobs",
    "run_loading",
    "samples_from_runs",
]

#: "micro" and "meso" are the SUMO plant; "macro" runs the loading plan on the macro plant with
#: the default region model: a self-check of the pipeline, which must recover that model.
_MODES = ("micro", "meso", "macro")


@dataclass(frozen=True)
class LoadingPlan:
    """Which loading runs to simulate.

    ``scales``: demand scales; ``seeds``: replication seeds; ``fixed_rates_veh_h``: metering
    rates of the fixed-rate runs (NPC runs always happen); ``heldout_seeds``: seeds whose runs
    are kept out of the fit to choose the model and validate it; ``mode``: "micro" or "meso".
    """

    scales: tuple[float, ...] = (0.6, 0.8, 1.0)
    seeds: tuple[int, ...] = (1, 2, 3)
    fixed_rates_veh_h: tuple[float, ...] = (150.0,)
    heldout_seeds: tuple[int, ...] = (3,)
    mode: str = "micro"

    def __post_init__(self) -> None:
        if not self.scales or any(not (s > 0) for s in self.scales):
            raise ValueError(f"LoadingPlan.scales must be non-empty and > 0; got {self.scales}")
        if not self.seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds):
            raise ValueError(f"LoadingPlan.seeds must be non-negative integers; got {self.seeds}")
        if not set(self.heldout_seeds) < set(self.seeds):
            raise ValueError(
                f"LoadingPlan.heldout_seeds {self.heldout_seeds} must be a proper subset of seeds {self.seeds}"
            )
        if self.mode not in _MODES:
            raise ValueError(f"LoadingPlan.mode must be one of {_MODES}; got {self.mode!r}")


def loading_jobs(scenario: Scenario, plan: LoadingPlan, meso: MesoParameters | None = None) -> list[dict[str, Any]]:
    """One job per (scale, seed, controller): no control and each fixed rate (see :func:`loading_job`).

    ``meso``: a meso plan's parameters (None: the shipped ones, read only then).
    """
    jobs = []
    for scale in plan.scales:
        variant = scenario.replace(demand_scale=scenario.demand_scale * scale)
        for seed in plan.seeds:
            for rate in (None, *plan.fixed_rates_veh_h):
                controller = "npc" if rate is None else "fixed"
                jobs.append(loading_job(variant, plan.mode, seed, controller, rate_veh_h=rate, meso=meso))
    return jobs


def loading_job(
    scenario: Scenario,
    mode: str,
    seed: int,
    controller: str,
    *,
    rate_veh_h: float | None = None,
    pi_setpoint_veh: float | None = None,
    meso: MesoParameters | None = None,
) -> dict[str, Any]:
    """One loading run: a JSON-ready dict, its own cache key. ``pi_setpoint_veh`` only for "pi"
    (rounded to 0.1 veh so that the key is stable); ``meso``: a meso job's parameters (None: the
    shipped ones). The same run asked for by two plans is one job."""
    job = {
        "kind": "loading-run",
        "mode": mode,
        "scenario": scenario.to_dict(),
        "seed": int(seed),
        "controller": controller,
        "rate_veh_h": rate_veh_h,
        **_plant_fields(mode, meso),
    }
    if controller == "pi":
        if pi_setpoint_veh is None:
            raise ValueError("loading_job: controller 'pi' needs pi_setpoint_veh")
        job["pi_setpoint_veh"] = round(float(pi_setpoint_veh), 1)
    return job


def _plant_fields(mode: str, meso: MesoParameters | None = None) -> dict[str, Any]:
    """What keys a job by its plant beyond the mode: a meso job's parameters (``meso``, or the
    shipped ones when None)."""
    if mode != "meso":
        return {}
    if meso is None:
        from micro.meso import shipped_meso_parameters

        meso = shipped_meso_parameters()
    return {"meso": meso.to_dict()}


def pi_loading_jobs(scenario: Scenario, plan: LoadingPlan, setpoint_veh: float) -> list[dict[str, Any]]:
    """PI runs at the fitted set-point, one per seed, at the scenario's own demand.

    They follow the MFD fit (the set-point is its critical accumulation, rounded to 0.1 veh so
    the cache key is stable) and enter the receiving fit (fitting seeds) and the validation
    (held-out seeds).
    """
    return [loading_job(scenario, plan.mode, seed, "pi", pi_setpoint_veh=setpoint_veh) for seed in plan.seeds]


def loading_episode(job: dict[str, Any], builders: Builders) -> dict[str, Any]:
    """Run one loading job in this process (a worker) and return its record with series.

    ``job["plant_calibration"]`` (optional, macro mode) gives the macro plant's calibration; without
    it the macro plant runs the placeholder model (the pipeline's self-check recovers it).
    """
    scenario = Scenario.from_dict(job["scenario"])
    controller = builders.loading_controller(job)
    calibration = (job.get("plant_calibration") or "placeholder") if job["mode"] == "macro" else None
    meso = {"meso": job["meso"]} if job.get("meso") is not None else None  # a meso job's own parameters
    plant = builders.plant(job["mode"], scenario, calibration=calibration, options=meso)
    try:
        result = run_episode(plant, controller, int(job["seed"]))
    finally:
        plant.close()
    record = result.record(with_series=True).to_json()  # the loading-run cache holds JSON
    n_cycles = len(result.series.time_s)
    _, exogenous = sample_trips(scenario, int(job["seed"]), sort=False).counts_per_bin(
        scenario.control_cycle_s, max(n_cycles, 1), scenario.site.n_feeders
    )
    record["exogenous_arrivals_per_cycle"] = exogenous.sum(axis=1).tolist()
    return record


def run_loading(
    scenario: Scenario,
    plan: LoadingPlan | None,
    *,
    builders: Builders,
    cache_dir: str | Path,
    workers: int = 2,
    timeout_s: float | None = None,
    jobs: Sequence[dict[str, Any]] | None = None,
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """Run the plan's loading runs (or the given ``jobs``) not yet cached; returns (job, record) for every job.

    ``builders``: the composition root's (:data:`perimeter_dual.experiments.factory.BUILDERS`).

    Raises RuntimeError naming the failed runs if any failed (the others stay cached).
    """
    store = ResultStore(cache_dir)
    if (plan is None) == (jobs is None):
        raise ValueError("run_loading needs either a plan or jobs")
    jobs = list(loading_jobs(scenario, plan) if jobs is None else jobs)
    records: dict[int, dict[str, Any]] = {}
    todo = []
    for i, job in enumerate(jobs):
        cached = store.get(job)
        if cached is not None:
            records[i] = cached
        else:
            todo.append(i)
    failures: list[str] = []
    print(f"loading runs: {len(jobs)} in the plan, {len(todo)} to simulate", file=sys.stderr, flush=True)

    def done(j: int, status: str, payload: Any) -> None:
        job = jobs[todo[j]]
        rate = job["rate_veh_h"] or ""
        label = f"scale {job['scenario']['demand_scale']:.2f} seed {job['seed']} {job['controller']} {rate}"
        if status == "ok":
            store.put(job, payload)
            records[todo[j]] = payload
            print(
                f"[{len(records)}/{len(jobs)}] {label}: TTS {payload['tts_h']:.0f} h, "
                f"{payload['trips_completed']:.0f} trips, {payload['status']}, {payload['wall_s']:.0f} s",
                file=sys.stderr,
                flush=True,
            )
        else:
            failures.append(f"{label}: {payload.splitlines()[0]}")

    run_in_processes(
        partial(loading_episode, builders=builders),
        [jobs[i] for i in todo],
        workers=workers,
        timeout_s=timeout_s,
        on_done=done,
    )
    if failures:
        raise RuntimeError("loading runs failed (the rest are cached; rerun to retry):\n" + "\n".join(failures))
    return [(jobs[i], records[i]) for i in range(len(jobs))]


def _group(job: dict[str, Any]) -> str:
    return f"{job['scenario']['demand_scale']:.3f}/{job['seed']}/{job['controller']}/{job['rate_veh_h']}"


def samples_from_runs(runs: Sequence[tuple[dict[str, Any], dict[str, Any]]], cycle_s: float) -> MFDSamples:
    """Per-cycle samples of every run: accumulation at mid-cycle, completion, production.

    The group of a sample is its run; samples after the run's peak accumulation are marked as
    the unloading branch.
    """
    n_all, g_all, p_all, groups, unloading = [], [], [], [], []
    for job, record in runs:
        s = record["series"]
        n_end = np.asarray(s["accumulation_veh"], dtype=float)
        if n_end.size < 2:
            continue
        n_mid = 0.5 * (np.concatenate([[0.0], n_end[:-1]]) + n_end)
        n_all.append(n_mid)
        g_all.append(np.asarray(s["completion_rate_veh_s"], dtype=float) * 3600.0)
        p_all.append(np.asarray(s["production_veh_km_h"], dtype=float))
        groups.append(np.full(n_end.size, _group(job), dtype=object))
        unloading.append(np.arange(n_end.size) > int(np.argmax(n_end)))
    if not n_all:
        raise ValueError("no loading run produced samples")
    return MFDSamples(
        np.concatenate(n_all),
        np.concatenate(g_all),
        np.concatenate(p_all),
        np.concatenate(groups).astype(str),
        np.concatenate(unloading),
    )
