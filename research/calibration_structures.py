"""Issue 15's structure search: candidate region models replayed against the SUMO loading runs.

Every candidate is the shipped plan's calibration (``docs/results/calibration-ensemble/cal.json``)
with some of its parameters changed: the MFD reshaped by a factor at each knot (a function of
N / N_crit of the fitted sample curve, i.e. the file's MFD divided by its completion factor), and
the receiving parameters of :class:`macro.ntm.RegionModel`. The parameter values are the end
points of this session's searches (Nelder-Mead over the replay loss, a random search, hand
settings read off the validation figures); the searches are described in
``docs/research/calibration.md``. For each candidate the macro plant replays the loading runs of the
fitting seeds (1-5) and the held-out seeds (6-8) under the same controller and trips as SUMO.

``score`` (run from the repository root; reuses the calibration's loading-run cache, a missing
run is simulated, 40 runs in all, about 35 minutes on 2 cores) writes
``docs/research/calibration_structures.{json,md}`` (``--out DIR``: ``DIR/...`` instead)::

    python -m research.calibration_structures score --cache CACHE_DIR

``transfer`` asks whether a model that matches SUMO's states under PI trains a PPO policy that
transfers better: the "sumo-like-states" candidate (its PI peaks within 10 % of SUMO's, its TTS
16 % low under PI and 24 % low under NPC) is written as a calibration file, PPO 6D is trained on
it with train's default recipe, and the policy runs zero-shot on SUMO seeds 1-10 at the default
demand, paired by seed against PI and against the policy trained on the TTS-fitted point model,
whose SUMO episodes the zero-shot benchmark (``benchmarks/test_transfer_zero_shot.py
--calibration docs/results/calibration-ensemble/cal.json``) stored: pass that benchmark's store
so they are read, not rerun (PI's set-point is the same critical accumulation, 1,101 veh, under
both models)::

    python -m research.calibration_structures transfer --store BENCH_DIR/transfer_zero_shot/store \
        --point-policy BENCH_DIR/transfer_zero_shot/ppo_point-dfa1687dee/policy.zip --out OUT

``fit-hysteresis --base NAME`` (the same cache, no SUMO run; about 2 minutes) fits candidate
``NAME``'s unloading branch (:class:`macro.ntm.Hysteresis`: the four numbers of the ``+hysteresis``
candidates) by Nelder-Mead on the fitting seeds' replay loss and prints its scores::

    python -m research.calibration_structures fit-hysteresis --cache CACHE_DIR --base sumo-like-states

``write --candidate NAME --out DIR [--cache CACHE_DIR]`` writes candidate ``NAME`` as the calibration
file ``DIR/cal-NAME.json`` (with its held-out targets when given the cache).

``span --out DIR [--cache CACHE_DIR]`` writes ``DIR/cal-structure-span.json``: an ensemble that
spans the two structures, the TTS-fitted recalibration and ``sumo-like-states``, as the blends
(1 - w) x one + w x the other, field by field, at ``SPAN_WEIGHTS`` (the point model: w = 0.5),
each member with its held-out errors when given the cache. Training across it asks for a policy
that holds on every model between the one that matches SUMO's TTS and the one that matches its
states.

``branches`` (the same cache, no SUMO run) bins SUMO's own completion rate by accumulation, per
kind of run, before and after the run's peak accumulation (its loading and unloading branches), and
writes ``docs/research/calibration_branches.{json,md}`` (``--out DIR``: ``DIR/...``): what one G(N)
would have to fit::

    python -m research.calibration_structures branches --cache CACHE_DIR

``transfer`` writes ``OUT/state_matched_transfer.{json,md}`` (``..._<demand>`` with ``--demand-scale``: the
same policies on SUMO at another demand, as the benchmark's ``--profile full``) and the candidate's
calibration file; the
training and the SUMO episodes resume from ``OUT`` and the store. Everything is written atomically.

Every command reads the inputs of :class:`Search` (the calibration file, the loading plan, the
scenario, ``transfer``'s seeds and recipe); the command line runs :data:`SEARCH`, the defaults.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from calibration.loading import LoadingPlan, pi_loading_jobs, run_loading
from calibration.receiving import HYSTERESIS_WIDTH_VEH, replay_loss, with_hysteresis
from calibration.targets import heldout_fidelity, target_verdicts
from macro.calibration_file import read_calibration, write_calibration
from macro.mfd import PiecewiseLinearMFD
from macro.ntm import Hysteresis, RegionModel
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import BUILDERS, RunSpec
from perimeter_dual.experiments.tables import paired_difference
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE, Recipe
from research import DOCS_RESULTS, RESULTS_DIR

CALIBRATION = DOCS_RESULTS / "calibration-ensemble" / "cal.json"
FIT_SEEDS, HELDOUT_SEEDS = (1, 2, 3, 4, 5), (6, 7, 8)
PLAN = LoadingPlan(
    scales=(0.75, 1.0), seeds=FIT_SEEDS + HELDOUT_SEEDS, fixed_rates_veh_h=(150.0,), heldout_seeds=HELDOUT_SEEDS
)
CANDIDATE = "sumo-like-states"
SEEDS = tuple(range(1, 11))


@dataclass(frozen=True)
class Search:
    """What the search reads and runs: ``calibration``, the file every candidate starts from;
    ``plan``, the loading runs the candidates replay (its held-out seeds judge them, the others
    are the fitting seeds); ``scenario``, the scenario of those runs and of ``transfer``'s SUMO
    episodes (None: the file's); ``seeds`` and ``recipe``: ``transfer``'s SUMO seeds and PPO
    recipe."""

    calibration: Path = CALIBRATION
    plan: LoadingPlan = PLAN
    scenario: Scenario | None = None
    seeds: tuple[int, ...] = SEEDS
    recipe: Recipe = field(default=DEFAULT_RECIPE)

    @property
    def fit_seeds(self) -> tuple[int, ...]:
        return tuple(s for s in self.plan.seeds if s not in self.plan.heldout_seeds)

    def read(self) -> tuple[dict[str, Any], Scenario]:
        """The calibration file's document and the search's scenario."""
        data = read_calibration(self.calibration)
        return data, self.scenario or Scenario.from_dict(data["scenario"])


#: The search of the committed results.
SEARCH = Search()


def _interp(knots: list[float], factors: list[float]) -> Callable[[float], float]:
    return lambda rel: float(np.interp(rel, knots, factors))


def _two_level(uncongested: float, congested: float) -> Callable[[float], float]:
    return lambda rel: uncongested if rel <= 1.0 else congested


#: The "sumo-like-states" candidate's MFD factors and receiving parameters (read off the overlays).
_SLS_FACTOR = _interp([0.5, 1.0, 1.25, 1.5, 2.0, 2.5], [1.0, 1.03, 1.15, 1.1, 0.93, 1.05])
_SLS_RECEIVING: dict[str, Any] = dict(
    receiving_onset_veh=2400.0,
    jam_accumulation_veh=3200.0,
    entry_capacity_veh_h=1800.0,
    inner_entry_capacity_veh_h=11000.0,
    inner_receiving_onset_veh=1300.0,
    inner_jam_accumulation_veh=2400.0,
)

#: name -> (what it is, MFD factor of N / N_crit or None for the file's MFD, receiving parameters)
CANDIDATES: dict[str, tuple[str, Callable[[float], float] | None, dict[str, float]]] = {
    "shipped": ("the TTS-only fit, shared receiving (the file itself)", None, {}),
    "capacity-drop": (
        "one factor below N_crit, one above; Nelder-Mead on the TTS loss from 0.95 / 0.85",
        _two_level(0.937, 0.840),
        dict(
            receiving_onset_veh=1780.9,
            jam_accumulation_veh=1980.9,
            inner_entry_capacity_veh_h=7511.6,
            entry_capacity_veh_h=1037.0,
        ),
    ),
    "reshaped-mfd": (
        "factors at 0.5, 1, 1.5, 2 N_crit; Nelder-Mead (450 replays) on the TTS loss",
        _interp([0.5, 1.0, 1.5, 2.0], [0.993, 0.907, 0.837, 0.860]),
        dict(
            receiving_onset_veh=1851.6,
            jam_accumulation_veh=2051.6,
            inner_entry_capacity_veh_h=7514.7,
            entry_capacity_veh_h=1800.0,
        ),
    ),
    "free-inner-entry": (
        "by hand: inner origins insert up to 20,000 veh/h, their own fall 1,500-2,000 veh",
        _two_level(1.05, 1.0),
        dict(
            receiving_onset_veh=1800.0,
            jam_accumulation_veh=2800.0,
            inner_entry_capacity_veh_h=20000.0,
            inner_receiving_onset_veh=1500.0,
            inner_jam_accumulation_veh=2000.0,
        ),
    ),
    "sumo-like-states": (
        "by hand from the PI and NPC overlays: G lifted 3-15 % over 1-1.5 N_crit, inner entry "
        "11,000 veh/h falling 1,300-2,400 veh, feeders falling 2,400-3,200 veh",
        _SLS_FACTOR,
        _SLS_RECEIVING,
    ),
    "shipped+hysteresis": (
        "the shipped model with an unloading branch (macro.ntm.Hysteresis); `fit-hysteresis --base shipped`",
        None,
        dict(hysteresis=Hysteresis(0.1406, 0.2434, 2133.2, 2156.4, HYSTERESIS_WIDTH_VEH)),
    ),
    "sumo-like-states+hysteresis": (
        "sumo-like-states with an unloading branch; `fit-hysteresis --base sumo-like-states`",
        _SLS_FACTOR,
        {**_SLS_RECEIVING, "hysteresis": Hysteresis(-0.1658, 0.5242, 2452.5, 2484.6, HYSTERESIS_WIDTH_VEH)},
    ),
    "peaks-weight-0.1": (
        "from sumo-like-states, Nelder-Mead on TTS + 0.1 x peaks (stopped after 175 iterations)",
        _interp([0.5, 1.0, 1.25, 1.5, 2.0, 2.5], [0.936, 0.903, 1.041, 1.075, 0.998, 1.142]),
        dict(
            receiving_onset_veh=3105.8,
            jam_accumulation_veh=4343.6,
            inner_entry_capacity_veh_h=7591.1,
            entry_capacity_veh_h=1800.0,
            inner_receiving_onset_veh=1629.4,
            inner_jam_accumulation_veh=2607.1,
        ),
    ),
}


def candidate_model(shipped: RegionModel, completion_factor: float, name: str) -> RegionModel:
    """The shipped model with candidate ``name``'s MFD factors and receiving parameters."""
    _, factor, receiving = CANDIDATES[name]
    model = replace(shipped, **receiving)
    if factor is None:
        return model
    mfd = shipped.mfd
    if not isinstance(mfd, PiecewiseLinearMFD):
        raise ValueError("the candidates reshape a piecewise-linear MFD")
    n_crit = mfd.critical_accumulation_veh
    completion = [
        g / completion_factor * factor(n / n_crit)
        for n, g in zip(mfd.accumulation_knots_veh, mfd.completion_knots_veh_h, strict=True)
    ]
    return replace(model, mfd=replace(mfd, completion_knots_veh_h=tuple(completion)))


def evaluate(model: RegionModel, runs: list, search: Search = SEARCH) -> dict[str, Any]:
    """Replay losses (fitting and held-out seeds), held-out fidelity per run kind, target verdicts."""
    heldout = search.plan.heldout_seeds
    fidelity = heldout_fidelity(model, runs, heldout, BUILDERS)
    return {
        "fidelity": fidelity,
        "fit_loss": replay_loss(model, runs, search.fit_seeds, BUILDERS),
        "heldout_loss": replay_loss(model, runs, heldout, BUILDERS),
        "targets": target_verdicts(fidelity),
        "targets_met": sum(bool(v["met"]) for v in target_verdicts(fidelity)),
    }


def markdown(rows: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| candidate | replay loss fit / held-out | held-out TTS error fixed / NPC / PI "
        "| PI peak queue SUMO / macro [veh] | PI peak inner backlog SUMO / macro [veh] | targets met |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        kinds = r["fidelity"]
        errors = " / ".join(f"{kinds[k].mean_error:+.1%}" for k in ("fixed 150 veh/h", "npc", "pi"))
        pi = kinds["pi"]
        lines.append(
            f"| {name} | {r['fit_loss']:.4f} / {r['heldout_loss']:.4f} | {errors} "
            f"| {pi.sumo_peak_queue_veh:,.0f} / {pi.macro_peak_queue_veh:,.0f} "
            f"| {pi.sumo_peak_backlog_veh:,.0f} / {pi.macro_peak_backlog_veh:,.0f} "
            f"| {r['targets_met']} of {len(r['targets'])} |"
        )
    lines += ["", *(f"- **{name}**: {CANDIDATES[name][0]}" for name in rows if name in CANDIDATES)]
    return "\n".join(lines) + "\n"


def main_runs(scenario: Scenario, data: dict[str, Any], cache: Path, plan: LoadingPlan = PLAN) -> list:
    """The plan's loading runs and its PI runs at the file's critical accumulation (from ``cache``)."""
    runs = [*run_loading(scenario, plan, builders=BUILDERS, cache_dir=cache)]
    pi_jobs = pi_loading_jobs(scenario, plan, data["fit"]["critical_accumulation_veh"])
    return runs + run_loading(scenario, None, jobs=pi_jobs, builders=BUILDERS, cache_dir=cache)


def _candidate(data: dict[str, Any], name: str) -> RegionModel:
    """Candidate ``name`` built on the file's region model."""
    shipped = RegionModel.from_dict(data["region_model"])
    return candidate_model(shipped, float(data["fit"]["receiving"]["completion_factor"]), name)


def write_candidate_calibration(out: Path, cache: Path | None, name: str = CANDIDATE, search: Search = SEARCH) -> Path:
    """Candidate ``name`` as a calibration file ``OUT/cal-NAME.json`` (its fit record says where
    it comes from; with ``cache``, its held-out targets too)."""
    data, scenario = search.read()
    model = _candidate(data, name)
    fit = {
        "candidate": name,
        "from": str(search.calibration),
        "critical_accumulation_veh": model.critical_accumulation_veh,
    }
    if cache is not None:
        scores = evaluate(model, main_runs(scenario, data, cache, search.plan), search)
        fit["targets"] = scores["targets"]
    return write_calibration(out / f"cal-{name}.json", scenario, model, fit=fit, versions=versions())


#: The blend weights of ``span``'s members: 0 the recalibration, 1 ``sumo-like-states``.
SPAN_WEIGHTS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


def blend(a: RegionModel, b: RegionModel, w: float) -> RegionModel:
    """(1 - w) a + w b, field by field (the MFDs knot by knot, on the same knots); a shared
    model's inner receiving terms are its feeders'. Neither may carry an unloading branch."""
    if a.hysteresis is not None or b.hysteresis is not None:
        raise ValueError("blend: models with an unloading branch are not blended")
    if not (isinstance(a.mfd, PiecewiseLinearMFD) and isinstance(b.mfd, PiecewiseLinearMFD)):
        raise ValueError("blend: both MFDs must be piecewise linear")
    if a.mfd.accumulation_knots_veh != b.mfd.accumulation_knots_veh:
        raise ValueError("blend: the MFDs must share their knots")

    def mix(x: float, y: float) -> float:
        return (1.0 - w) * x + w * y

    def inner(m: RegionModel) -> tuple[float, float]:
        if m.inner_receiving_onset_veh is None or m.inner_jam_accumulation_veh is None:
            return m.receiving_onset_veh, m.jam_accumulation_veh
        return m.inner_receiving_onset_veh, m.inner_jam_accumulation_veh

    completion = tuple(mix(x, y) for x, y in zip(a.mfd.completion_knots_veh_h, b.mfd.completion_knots_veh_h))
    (onset_a, jam_a), (onset_b, jam_b) = inner(a), inner(b)
    return RegionModel(
        mfd=replace(a.mfd, completion_knots_veh_h=completion),
        trip_length_km=mix(a.trip_length_km, b.trip_length_km),
        jam_accumulation_veh=mix(a.jam_accumulation_veh, b.jam_accumulation_veh),
        receiving_onset_veh=mix(a.receiving_onset_veh, b.receiving_onset_veh),
        entry_capacity_veh_h=mix(a.entry_capacity_veh_h, b.entry_capacity_veh_h),
        inner_entry_capacity_veh_h=mix(a.inner_entry_capacity_veh_h, b.inner_entry_capacity_veh_h),
        inner_receiving_onset_veh=mix(onset_a, onset_b),
        inner_jam_accumulation_veh=mix(jam_a, jam_b),
        provenance=f"blend {1.0 - w:g} x recalibration + {w:g} x {CANDIDATE}",
    )


def write_span_calibration(out: Path, cache: Path | None, search: Search = SEARCH) -> Path:
    """``OUT/cal-structure-span.json``: the blends of the recalibration and ``sumo-like-states`` at
    :data:`SPAN_WEIGHTS` as its ensemble, the midpoint as its point model."""
    data, scenario = search.read()
    fitted = RegionModel.from_dict(data["region_model"])
    states = _candidate(data, CANDIDATE)
    runs = main_runs(scenario, data, cache, search.plan) if cache is not None else None
    members = []
    for w in SPAN_WEIGHTS:
        model = blend(fitted, states, w)
        member: dict[str, Any] = {"region_model": model.to_dict(), "blend_weight": w}
        if runs is not None:
            fidelity = heldout_fidelity(model, runs, search.plan.heldout_seeds, BUILDERS)
            member["heldout_error"] = {kind: f.mean_error for kind, f in fidelity.items()}
        members.append(member)
    point = blend(fitted, states, 0.5)
    fit = {
        "candidate": "structure-span",
        "from": [str(search.calibration), CANDIDATE],
        "blend_weights": list(SPAN_WEIGHTS),
        "critical_accumulation_veh": point.critical_accumulation_veh,
    }
    if runs is not None:
        fit["targets"] = evaluate(point, runs, search)["targets"]
    path = out / "cal-structure-span.json"
    return write_calibration(path, scenario, point, fit=fit, versions=versions(), ensemble=members)


def score(cache: Path, out: Path = RESULTS_DIR, search: Search = SEARCH) -> str:
    """Every candidate replayed against the loading runs: ``OUT/calibration_structures.{json,md}``;
    returns the table."""
    data, scenario = search.read()
    runs = main_runs(scenario, data, cache, search.plan)
    rows = {name: evaluate(_candidate(data, name), runs, search) for name in CANDIDATES}
    stored = {
        name: {
            **{k: v for k, v in r.items() if k != "fidelity"},
            "heldout": {k: asdict(f) for k, f in r["fidelity"].items()},
        }
        for name, r in rows.items()
    }
    atomic_write_json(out / "calibration_structures.json", {"versions": versions(), "candidates": stored})
    table = markdown(rows)
    (out / "calibration_structures.md").write_text(table)
    return table


def fit_hysteresis(cache: Path, base_name: str, evaluations: int, search: Search = SEARCH) -> tuple[RegionModel, str]:
    """Nelder-Mead over candidate ``base_name``'s unloading branch on the fitting seeds' replay
    loss (TTS inside and outside) within ``evaluations`` replays: the fitted model and a report of
    its end point and its held-out scores (the candidates' ``+hysteresis`` values)."""
    data, scenario = search.read()
    runs = main_runs(scenario, data, cache, search.plan)
    base = _candidate(data, base_name)

    def loss(x: np.ndarray) -> float:
        model = with_hysteresis(base, x)
        return 10.0 if model is None else replay_loss(model, runs, search.fit_seeds, BUILDERS)

    best = minimize(loss, x0=[0.08, 0.2, 1700.0, 800.0], method="Nelder-Mead", options={"maxfev": evaluations})
    model = with_hysteresis(base, best.x)
    if model is None:
        raise ValueError(f"fit-hysteresis: Nelder-Mead ended at an invalid branch {best.x} (more --evaluations?)")
    scores = evaluate(model, runs, search)
    report = f"{base_name}: {model.hysteresis} after {best.nfev} replays of the fitting seeds\n"
    return model, report + markdown({f"{base_name}+hysteresis (fitted)": scores}).split("\n\n")[0]


BRANCH_BIN_VEH = 250.0
#: A bin's mean is reported from this many cycles up.
BRANCH_MIN_CYCLES = 3


def _branch_means(runs: list) -> dict[str, dict[str, dict[int, float]]]:
    """{run kind: {"loading" | "unloading": {bin's upper edge [veh]: mean completion [veh/h]}}}."""
    cycles: dict[str, dict[str, dict[int, list[float]]]] = {}
    for job, record in runs:
        series = record["series"]
        rate = "" if job["rate_veh_h"] is None else f" {job['rate_veh_h']:g} veh/h"
        kind = f"{job['controller']}{rate}, demand {job['scenario']['demand_scale']:g}"
        n = np.asarray(series["accumulation_veh"], dtype=float)
        g = np.asarray(series["completion_rate_veh_s"], dtype=float) * 3600.0
        after_peak = np.arange(n.size) > int(np.argmax(n))
        for branch, mask in (("loading", ~after_peak), ("unloading", after_peak)):
            bins = cycles.setdefault(kind, {}).setdefault(branch, {})
            for n_i, g_i in zip(n[mask], g[mask], strict=True):
                bins.setdefault(int((n_i // BRANCH_BIN_VEH + 1) * BRANCH_BIN_VEH), []).append(float(g_i))
    return {
        kind: {b: {edge: float(np.mean(v)) for edge, v in sorted(d.items()) if len(v) >= BRANCH_MIN_CYCLES}
               for b, d in branches.items()}
        for kind, branches in sorted(cycles.items())
    }  # fmt: skip


def branches(cache: Path, out: Path = RESULTS_DIR, search: Search = SEARCH) -> str:
    """SUMO's completion rate by accumulation, per run kind and branch:
    ``OUT/calibration_branches.{json,md}``; returns the table."""
    data, scenario = search.read()
    means = _branch_means(main_runs(scenario, data, cache, search.plan))
    edges = sorted({e for k in means.values() for b in k.values() for e in b})
    lines = [
        "| run kind (seeds 1-8) | branch | " + " | ".join(f"<{e:,}" for e in edges) + " |",
        "|---|---|" + "---|" * len(edges),
    ]
    for kind, by_branch in means.items():
        for branch, m in by_branch.items():
            lines.append(f"| {kind} | {branch} | " + " | ".join(f"{m[e]:,.0f}" if e in m else "" for e in edges) + " |")
    mfd = RegionModel.from_dict(data["region_model"]).mfd
    model = [float(mfd.trip_completion_veh_h(e - BRANCH_BIN_VEH / 2)) for e in edges]
    lines.append("| the file's G(N), at the bin's centre | | " + " | ".join(f"{g:,.0f}" for g in model) + " |")
    caption = (
        f"SUMO's completion rate [veh/h] by accumulation [veh] ({BRANCH_BIN_VEH:g} veh bins, means of "
        f"{BRANCH_MIN_CYCLES}+ cycles), before (loading) and after (unloading) each run's peak accumulation"
    )
    table = "\n".join([f"**{caption}**", "", *lines]) + "\n"
    atomic_write_json(out / "calibration_branches.json", {"versions": versions(), "caption": caption, "means": means})
    (out / "calibration_branches.md").write_text(table)
    return table


def transfer(
    store: ResultStore,
    point_policy: Path,
    out: Path,
    *,
    cache: Path | None = None,
    pi_calibration: str = str(CALIBRATION),
    demand_scale: float | None = None,
    search: Search = SEARCH,
) -> str:
    """Train PPO on the candidate, run it zero-shot on SUMO, pair it against PI and against the
    point-model policy ``point_policy`` (see the module docstring): ``OUT/state_matched_transfer*``;
    returns the table."""
    out.mkdir(parents=True, exist_ok=True)
    calibration = str(write_candidate_calibration(out, cache, search=search))
    _, scenario = search.read()
    trained = train(
        out_dir=out / f"ppo-{CANDIDATE}",
        scenario=scenario,
        randomise="none",
        recipe=search.recipe,
        calibration=calibration,
        progress_bar=False,
        tensorboard=False,
    )
    if demand_scale is not None:  # the policies were trained at the calibration's demand
        scenario = scenario.replace(demand_scale=demand_scale)
    policies = {"ppo_point": str(point_policy), f"ppo_{CANDIDATE}": str(trained.policy_path)}
    by = _transfer_tts(store, scenario.to_dict(), pi_calibration, policies, search.seeds)
    result = {
        "versions": versions(),
        "calibration": calibration,
        "demand_scale": scenario.demand_scale,
        "training_wall_s": trained.wall_s_total,
        "tts_h": by,
        "paired": {
            f"{a} - {b}": paired_difference(by[a], by[b]).to_dict()
            for a, b in ((f"ppo_{CANDIDATE}", "pi"), ("ppo_point", "pi"), (f"ppo_{CANDIDATE}", "ppo_point"))
        },
    }
    stem = "state_matched_transfer" + ("" if demand_scale is None else f"_{demand_scale:g}")
    atomic_write_json(out / f"{stem}.json", result)
    lines = ["| difference | seeds | mean [h] | 95 % interval [h] |", "|---|---|---|---|"]
    for difference, d in result["paired"].items():
        low, high = d["ci95_h"]
        lines.append(f"| {difference} | {len(d['seeds'])} | {d['mean_h']:+.0f} | [{low:+.0f}, {high:+.0f}] |")
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def _transfer_tts(
    store: ResultStore,
    scenario: dict[str, Any],
    pi_calibration: str,
    policies: dict[str, str],
    seeds: tuple[int, ...],
) -> dict[str, dict[int, float]]:
    """PI and each policy ({name: path}) on SUMO ``seeds``: the TTS of each complete episode."""
    specs = [RunSpec("micro", "pi", s, scenario, pi_calibration, {}) for s in seeds]
    for policy in policies.values():
        specs += [RunSpec("micro", "ppo", s, scenario, pi_calibration, {"policy": policy}) for s in seeds]
    records = run_specs(specs, workers=2, store=store)
    by: dict[str, dict[int, float]] = {name: {} for name in ("pi", *policies)}
    names = {p: name for name, p in policies.items()}
    for r in records:
        if r.is_complete:
            by["pi" if r.controller == "pi" else names[r.controller_options["policy"]]][r.seed] = r.tts_h
    return by


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("score", help="replay every candidate against the loading runs")
    p.add_argument("--cache", type=Path, required=True, help="the calibration's loading-run cache")
    p.add_argument("--out", type=Path, default=RESULTS_DIR, help="the folder (default: docs/research)")
    p = sub.add_parser("fit-hysteresis", help="fit a candidate's unloading branch on the fitting seeds")
    p.add_argument("--cache", type=Path, required=True, help="the calibration's loading-run cache")
    p.add_argument("--base", choices=sorted(CANDIDATES), default="shipped", help="the candidate it extends")
    p.add_argument("--evaluations", type=int, default=150, help="Nelder-Mead's budget of replays")
    p = sub.add_parser("write", help="write a candidate as a calibration file OUT/cal-NAME.json")
    p.add_argument("--candidate", choices=sorted(CANDIDATES), required=True)
    p.add_argument("--out", type=Path, required=True, help="the folder")
    p.add_argument("--cache", type=Path, default=None, help="loading-run cache: record its held-out targets")
    p = sub.add_parser("span", help="write the ensemble of blends between two structures, OUT/cal-structure-span.json")
    p.add_argument("--out", type=Path, required=True, help="the folder")
    p.add_argument("--cache", type=Path, default=None, help="loading-run cache: record held-out errors")
    p = sub.add_parser("branches", help="SUMO's completion rate by accumulation, loading and unloading branches")
    p.add_argument("--cache", type=Path, required=True, help="the calibration's loading-run cache")
    p.add_argument("--out", type=Path, default=RESULTS_DIR, help="the folder (default: docs/research)")
    p = sub.add_parser("transfer", help="PPO trained on the state-matched candidate, zero-shot on SUMO")
    p.add_argument("--store", type=Path, required=True, help="the zero-shot benchmark's result store")
    p.add_argument("--point-policy", type=Path, required=True, help="the benchmark's ppo_point policy.zip")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--cache", type=Path, default=None, help="loading-run cache: also score the candidate")
    p.add_argument(
        "--pi-calibration",
        default=str(CALIBRATION),
        help="the calibration path the benchmark's runs name (the store keys a run by it)",
    )
    p.add_argument("--demand-scale", type=float, default=None, help="run SUMO at this demand (default: the file's)")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    commands: dict[str, Callable[[argparse.Namespace], object]] = {
        "score": lambda a: score(a.cache, a.out),
        "fit-hysteresis": lambda a: fit_hysteresis(a.cache, a.base, a.evaluations)[1],
        "write": lambda a: write_candidate_calibration(a.out, a.cache, a.candidate),
        "span": lambda a: write_span_calibration(a.out, a.cache),
        "branches": lambda a: branches(a.cache, a.out),
        "transfer": lambda a: transfer(
            ResultStore(a.store),
            a.point_policy,
            a.out,
            cache=a.cache,
            pi_calibration=a.pi_calibration,
            demand_scale=a.demand_scale,
        ),
    }
    print(commands[args.command](args))


if __name__ == "__main__":
    main()
