"""Issue 15's structure search: candidate region models replayed against the SUMO loading runs.

Every candidate is the shipped plan's calibration (``docs/results/calibration-ensemble/cal.json``)
with some of its parameters changed: the MFD reshaped by a factor at each knot (a function of
N / N_crit of the fitted sample curve, i.e. the file's MFD divided by its completion factor), and
the receiving parameters of :class:`macro.ntm.RegionModel`. The parameter values are the end
points of this session's searches (Nelder-Mead over the replay loss, a random search, hand
settings read off the validation figures); the searches are described in
``docs/research-log.md``. For each candidate the macro plant replays the loading runs of the
fitting seeds (1-5) and the held-out seeds (6-8) under the same controller and trips as SUMO.

``score`` (run from the repository root; reuses the calibration's loading-run cache, a missing
run is simulated, 40 runs in all, about 35 minutes on 2 cores) writes
``docs/research/calibration_structures.{json,md}``::

    python docs/research/calibration_structures.py score --cache CACHE_DIR

``transfer`` asks whether a model that matches SUMO's states under PI trains a PPO policy that
transfers better: the "sumo-like-states" candidate (its PI peaks within 10 % of SUMO's, its TTS
16 % low under PI and 24 % low under NPC) is written as a calibration file, PPO 6D is trained on
it with train's default recipe, and the policy runs zero-shot on SUMO seeds 1-10 at the default
demand, paired by seed against PI and against the policy trained on the TTS-fitted point model,
whose SUMO episodes the zero-shot benchmark (``benchmarks/test_transfer_zero_shot.py
--calibration docs/results/calibration-ensemble/cal.json``) stored: pass that benchmark's store
so they are read, not rerun (PI's set-point is the same critical accumulation, 1,101 veh, under
both models)::

    python docs/research/calibration_structures.py transfer --store BENCH_DIR/transfer_zero_shot/store \
        --point-policy BENCH_DIR/transfer_zero_shot/ppo_point-dfa1687dee/policy.zip --out OUT

``fit-hysteresis --base NAME`` (the same cache, no SUMO run; about 2 minutes) fits candidate
``NAME``'s unloading branch (:class:`macro.ntm.Hysteresis`: the four numbers of the ``+hysteresis``
candidates) by Nelder-Mead on the fitting seeds' replay loss and prints its scores::

    python docs/research/calibration_structures.py fit-hysteresis --cache CACHE_DIR --base sumo-like-states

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
writes ``docs/research/calibration_branches.{json,md}``: what one G(N) would have to fit::

    python docs/research/calibration_structures.py branches --cache CACHE_DIR

``transfer`` writes ``OUT/state_matched_transfer.{json,md}`` (``..._<demand>`` with ``--demand-scale``: the
same policies on SUMO at another demand, as the benchmark's ``--profile full``) and the candidate's
calibration file; the
training and the SUMO episodes resume from ``OUT`` and the store. Everything is written atomically.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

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
from perimeter_dual.rl.training import DEFAULT_RECIPE

HERE = Path(__file__).parent
CALIBRATION = (HERE.parent / "results" / "calibration-ensemble" / "cal.json").resolve()
FIT_SEEDS, HELDOUT_SEEDS = (1, 2, 3, 4, 5), (6, 7, 8)
PLAN = LoadingPlan(
    scales=(0.75, 1.0), seeds=FIT_SEEDS + HELDOUT_SEEDS, fixed_rates_veh_h=(150.0,), heldout_seeds=HELDOUT_SEEDS
)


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


def evaluate(model: RegionModel, runs: list) -> dict[str, Any]:
    """Replay losses (fitting and held-out seeds), held-out fidelity per run kind, target verdicts."""
    fidelity = heldout_fidelity(model, runs, HELDOUT_SEEDS, BUILDERS)
    return {
        "fidelity": fidelity,
        "fit_loss": replay_loss(model, runs, FIT_SEEDS, BUILDERS),
        "heldout_loss": replay_loss(model, runs, HELDOUT_SEEDS, BUILDERS),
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


def main_runs(scenario: Scenario, data: dict[str, Any], cache: Path) -> list:
    """The plan's loading runs and its PI runs at the file's critical accumulation (from ``cache``)."""
    runs = [*run_loading(scenario, PLAN, builders=BUILDERS, cache_dir=cache)]
    pi_jobs = pi_loading_jobs(scenario, PLAN, data["fit"]["critical_accumulation_veh"])
    return runs + run_loading(scenario, None, jobs=pi_jobs, builders=BUILDERS, cache_dir=cache)


CANDIDATE = "sumo-like-states"
SEEDS = tuple(range(1, 11))


def write_candidate_calibration(out: Path, cache: Path | None, name: str = CANDIDATE) -> Path:
    """Candidate ``name`` as a calibration file ``OUT/cal-NAME.json`` (its fit record says where
    it comes from; with ``cache``, its held-out targets too)."""
    data = read_calibration(CALIBRATION)
    scenario = Scenario.from_dict(data["scenario"])
    shipped = RegionModel.from_dict(data["region_model"])
    model = candidate_model(shipped, float(data["fit"]["receiving"]["completion_factor"]), name)
    fit = {
        "candidate": name,
        "from": str(CALIBRATION),
        "critical_accumulation_veh": model.critical_accumulation_veh,
    }
    if cache is not None:
        scores = evaluate(model, main_runs(scenario, data, cache))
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


def write_span_calibration(out: Path, cache: Path | None) -> Path:
    """``OUT/cal-structure-span.json``: the blends of the recalibration and ``sumo-like-states`` at
    :data:`SPAN_WEIGHTS` as its ensemble, the midpoint as its point model."""
    data = read_calibration(CALIBRATION)
    scenario = Scenario.from_dict(data["scenario"])
    fitted = RegionModel.from_dict(data["region_model"])
    states = candidate_model(fitted, float(data["fit"]["receiving"]["completion_factor"]), CANDIDATE)
    runs = main_runs(scenario, data, cache) if cache is not None else None
    members = []
    for w in SPAN_WEIGHTS:
        model = blend(fitted, states, w)
        member: dict[str, Any] = {"region_model": model.to_dict(), "blend_weight": w}
        if runs is not None:
            fidelity = heldout_fidelity(model, runs, HELDOUT_SEEDS, BUILDERS)
            member["heldout_error"] = {kind: f.mean_error for kind, f in fidelity.items()}
        members.append(member)
    point = blend(fitted, states, 0.5)
    fit = {
        "candidate": "structure-span",
        "from": [str(CALIBRATION), CANDIDATE],
        "blend_weights": list(SPAN_WEIGHTS),
        "critical_accumulation_veh": point.critical_accumulation_veh,
    }
    if runs is not None:
        fit["targets"] = evaluate(point, runs)["targets"]
    path = out / "cal-structure-span.json"
    return write_calibration(path, scenario, point, fit=fit, versions=versions(), ensemble=members)


def score(args: argparse.Namespace) -> None:
    """Every candidate replayed against the loading runs: the table and its JSON."""
    data = read_calibration(CALIBRATION)
    scenario = Scenario.from_dict(data["scenario"])
    shipped = RegionModel.from_dict(data["region_model"])
    factor = float(data["fit"]["receiving"]["completion_factor"])
    runs = main_runs(scenario, data, args.cache)
    rows = {name: evaluate(candidate_model(shipped, factor, name), runs) for name in CANDIDATES}
    stored = {
        name: {
            **{k: v for k, v in r.items() if k != "fidelity"},
            "heldout": {k: asdict(f) for k, f in r["fidelity"].items()},
        }
        for name, r in rows.items()
    }
    atomic_write_json(HERE / "calibration_structures.json", {"versions": versions(), "candidates": stored})
    table = markdown(rows)
    (HERE / "calibration_structures.md").write_text(table)
    print(table)


def fit_hysteresis(args: argparse.Namespace) -> None:
    """Nelder-Mead over a candidate's unloading branch on the fitting seeds' replay loss (TTS
    inside and outside); prints the end point and its held-out scores (the candidates'
    ``+hysteresis`` values)."""
    from scipy.optimize import minimize

    data = read_calibration(CALIBRATION)
    runs = main_runs(Scenario.from_dict(data["scenario"]), data, args.cache)
    shipped = RegionModel.from_dict(data["region_model"])
    base = candidate_model(shipped, float(data["fit"]["receiving"]["completion_factor"]), args.base)

    def loss(x: np.ndarray) -> float:
        model = with_hysteresis(base, x)
        return 10.0 if model is None else replay_loss(model, runs, FIT_SEEDS, BUILDERS)

    best = minimize(loss, x0=[0.08, 0.2, 1700.0, 800.0], method="Nelder-Mead", options={"maxfev": args.evaluations})
    model = with_hysteresis(base, best.x)
    scores = evaluate(model, runs)
    print(f"{args.base}: {model.hysteresis} after {best.nfev} replays of the fitting seeds")
    print(markdown({f"{args.base}+hysteresis (fitted)": scores}).split("\n\n")[0])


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


def branches(args: argparse.Namespace) -> None:
    """SUMO's completion rate by accumulation, per run kind and branch: the table and its JSON."""
    data = read_calibration(CALIBRATION)
    means = _branch_means(main_runs(Scenario.from_dict(data["scenario"]), data, args.cache))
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
    atomic_write_json(HERE / "calibration_branches.json", {"versions": versions(), "caption": caption, "means": means})
    (HERE / "calibration_branches.md").write_text(table)
    print(table)


def transfer(args: argparse.Namespace) -> None:
    """Train PPO on the candidate, run it zero-shot on SUMO seeds 1-10, pair it against PI and
    against the point-model policy (see the module docstring)."""
    args.out.mkdir(parents=True, exist_ok=True)
    calibration = str(write_candidate_calibration(args.out, args.cache))
    trained = train(
        out_dir=args.out / f"ppo-{CANDIDATE}",
        randomise="none",
        recipe=DEFAULT_RECIPE,
        calibration=calibration,
        progress_bar=False,
        tensorboard=False,
    )
    scenario = Scenario.from_dict(read_calibration(CALIBRATION)["scenario"])
    if args.demand_scale is not None:  # the policies were trained at the calibration's demand
        scenario = scenario.replace(demand_scale=args.demand_scale)
    scenario = scenario.to_dict()
    specs = [RunSpec("micro", "pi", s, scenario, args.pi_calibration, {}) for s in SEEDS]
    policies = {"ppo_point": str(args.point_policy), f"ppo_{CANDIDATE}": str(trained.policy_path)}
    for policy in policies.values():
        specs += [RunSpec("micro", "ppo", s, scenario, args.pi_calibration, {"policy": policy}) for s in SEEDS]
    records = run_specs(specs, workers=2, store=ResultStore(args.store))
    by = {policy: {} for policy in ("pi", *policies)}
    names = {p: name for name, p in policies.items()}
    for r in records:
        if r.is_complete:
            by["pi" if r.controller == "pi" else names[r.controller_options["policy"]]][r.seed] = r.tts_h
    result = {
        "versions": versions(),
        "calibration": calibration,
        "demand_scale": scenario["demand_scale"],
        "training_wall_s": trained.wall_s_total,
        "tts_h": by,
        "paired": {
            f"{a} - {b}": paired_difference(by[a], by[b]).to_dict()
            for a, b in ((f"ppo_{CANDIDATE}", "pi"), ("ppo_point", "pi"), (f"ppo_{CANDIDATE}", "ppo_point"))
        },
    }
    stem = "state_matched_transfer" + ("" if args.demand_scale is None else f"_{args.demand_scale:g}")
    atomic_write_json(args.out / f"{stem}.json", result)
    lines = ["| difference | seeds | mean [h] | 95 % interval [h] |", "|---|---|---|---|"]
    for difference, d in result["paired"].items():
        low, high = d["ci95_h"]
        lines.append(f"| {difference} | {len(d['seeds'])} | {d['mean_h']:+.0f} | [{low:+.0f}, {high:+.0f}] |")
    (args.out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("score", help="replay every candidate against the loading runs")
    p.add_argument("--cache", type=Path, required=True, help="the calibration's loading-run cache")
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
    args = parser.parse_args()
    commands = {
        "score": score,
        "fit-hysteresis": fit_hysteresis,
        "write": lambda a: print(write_candidate_calibration(a.out, a.cache, a.candidate)),
        "span": lambda a: print(write_span_calibration(a.out, a.cache)),
        "branches": branches,
        "transfer": transfer,
    }
    commands[args.command](args)


if __name__ == "__main__":
    main()
