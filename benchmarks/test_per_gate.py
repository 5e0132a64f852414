"""Per-gate control and who waits: homogeneous PI against queue-balanced PI and the per-gate MPC.

The skewed scenario: the default (demand scale 0.8) with the north side's six feeders carrying
three times the exogenous demand of each other feeder (``feeder_skew=3``, ``skewed_side="north"``;
the exogenous total unchanged). Beside it, the uniform default scenario.

1. Macro seeds 1-10, both scenarios: NPC, PI, queue-balanced PI (``pi-balanced``: PI's total
   split over the gates so that relative queues level out), the homogeneous MPC and the per-gate
   MPC (``mpc-gates``: one rate per class of gates, storage as a soft constraint), horizon 20.
2. Micro (SUMO) seeds 1-10 on the skewed scenario: PI, ``pi-balanced``, ``mpc-gates`` and
   ``mpc-gates-sls``, the per-gate MPC whose prediction model is issue 15's state-matched one
   (``docs/research/cal-sumo-like-states.json``) (``--profile full``: also on the uniform
   scenario, and the homogeneous MPC on the skewed one).

Every controller is paired against PI by seed with the 95 % interval, and Table IV (TTS, feeder
delay, Gini and Jain indices, longest queue, spillback) is written per plant and scenario to
``per_gate.json`` and ``per_gate/table_iv.md``.

Asserted: on macro, skewed, pi-balanced's and mpc-gates' TTS are lower than PI's with the whole
paired 95 % interval below zero and their Gini index of feeder delay lower than PI's on every
seed; the per-gate MPC's median solve (CPU time, horizon 20, over the macro episodes) is under
100 ms; every SUMO episode completed and is paired with PI on all ten seeds; on SUMO, skewed,
pi-balanced's and mpc-gates-sls's mean TTS at least 5 % below PI's (issue 16's floor). Written
as verdicts for every per-gate controller: the 5 % floor, and whether the whole paired interval
is below zero (the shipped model's mpc-gates misses the floor: -3.6 %).

A second test trains PPO (train's default recipe, 2,400 macro episodes each, resumable) on the
skewed macro scenario with each action design (``homogeneous``, ``balanced``, ``per-class``,
``per-gate``, ``pi-residual``), pairs each against PI on macro seeds 1-10, and runs
:data:`PPO_ON_SUMO` on SUMO seeds 1-10, paired against PI and against pi-balanced
(``per_gate_ppo.json``, ``per_gate/table_iv_ppo.md``). About 1.5 h on this machine when the
trainings have to run.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macro.calibration_file import resolve
from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import fairness_table, group_tts, paired_difference, paired_table, to_markdown
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE

SEEDS = tuple(range(1, 11))
SKEWED = DEFAULT_SCENARIO.replace(feeder_skew=3.0, skewed_side="north")
SCENARIOS = {"skewed": SKEWED, "uniform": DEFAULT_SCENARIO}
MACRO_CONTROLLERS = ("npc", "pi", "pi-balanced", "mpc", "mpc-gates")
PER_GATE = ("pi-balanced", "mpc-gates")
#: Labels that run a controller with another prediction model (SUMO only: on macro the
#: calibration is the plant's model too): label -> (controller, calibration file).
STATE_MATCHED = Path(__file__).resolve().parents[1] / "docs" / "research" / "cal-sumo-like-states.json"
MODEL_VARIANTS = {"mpc-gates-sls": ("mpc-gates", str(STATE_MATCHED))}
MICRO_RUNS = {
    "quick": {"skewed": ("pi", *PER_GATE, "mpc-gates-sls")},
    "full": {"skewed": ("pi", *PER_GATE, "mpc-gates-sls", "mpc"), "uniform": ("pi", *PER_GATE)},
}
OPTIONS = {"mpc": {"horizon_cycles": 20}, "mpc-gates": {"horizon_cycles": 20}}
#: The issue's bound on the per-gate MPC's median solve time at horizon 20 [ms] (CPU time: the
#: two cores are shared with the other episode).
SOLVE_TARGET_MS = 100.0
#: The issue's floor for per-gate control on micro: mean TTS at least 5 % below PI's.
MICRO_TARGET = 0.05


@pytest.fixture(scope="module")
def run_dir(results_dir: Path) -> Path:
    out = results_dir / "per_gate"
    out.mkdir(parents=True, exist_ok=True)
    return out


def _records(plant: str, scenario: Scenario, labels: tuple[str, ...], store: ResultStore) -> list[EpisodeRecord]:
    """Every labelled controller on seeds 1-10, each record's controller replaced by its label."""
    jobs = []
    for label in labels:
        controller, calibration = MODEL_VARIANTS.get(label, (label, None))
        options = OPTIONS.get(controller, {})
        jobs += [(label, RunSpec(plant, controller, s, scenario.to_dict(), calibration, options)) for s in SEEDS]
    records = run_specs([spec for _, spec in jobs], workers=2, store=store)
    return [replace(r, controller=label) for (label, _), r in zip(jobs, records)]


def _section(records: list[EpisodeRecord], plant: str, controllers: tuple[str, ...]) -> dict[str, Any]:
    """TTS per seed, each controller against PI, Table IV and the Gini index per seed."""
    by = group_tts(records)
    pi = by.get((plant, "pi"), {})
    paired = {c: d.to_dict() for c in controllers if c != "pi" and (d := paired_difference(by.get((plant, c), {}), pi))}
    table = fairness_table(records, plant, list(controllers))
    return {
        "tts_h": {c: by.get((plant, c), {}) for c in controllers},
        "status": {c: [str(r.status) for r in records if r.controller == c] for c in controllers},
        "teleports": {c: [r.teleports for r in records if r.controller == c] for c in controllers},
        "gini": {
            c: {r.seed: r.fairness.gini for r in records if r.controller == c and r.fairness} for c in controllers
        },
        "paired_vs_pi": paired,
        "paired_table": paired_table(records, plant, list(controllers)),
        "table_iv": {"header": table[0], "rows": table[1]},
    }


def test_per_gate_control_against_homogeneous_pi(profile: str, run_dir: Path, write_result: Any) -> None:
    store = ResultStore(run_dir / "store")
    result: dict[str, Any] = {"seeds": list(SEEDS), "scenarios": {k: s.to_dict() for k, s in SCENARIOS.items()}}
    markdown = []
    for plant, runs in (("macro", dict.fromkeys(SCENARIOS, MACRO_CONTROLLERS)), ("micro", MICRO_RUNS[profile])):
        for name, controllers in runs.items():
            records = _records(plant, SCENARIOS[name], controllers, store)
            if (plant, name) == ("macro", "skewed"):
                result["mpc_gates_solve_ms"] = _solve_times(records)
            section = _section(records, plant, controllers)
            result[f"{plant}_{name}"] = section
            header, rows = section["table_iv"]["header"], section["table_iv"]["rows"]
            markdown.append(to_markdown((header, rows), f"Table IV, {plant} plant, {name} scenario, seeds 1-10"))
            markdown.append(to_markdown(section["paired_table"], f"Against PI, {plant} plant, {name} scenario"))
    result["verdicts"] = {}
    for c in (*PER_GATE, "mpc-gates-sls"):
        micro = result["micro_skewed"]["paired_vs_pi"][c]
        result["verdicts"][f"micro skewed: {c} at least 5 % below PI (mean)"] = bool(micro["relative"] <= -MICRO_TARGET)
        result["verdicts"][f"micro skewed: {c}'s whole paired 95 % interval below zero"] = bool(micro["ci95_h"][1] < 0)
    (run_dir / "table_iv.md").write_text("\n".join(markdown))
    write_result("per_gate", result)

    macro = result["macro_skewed"]
    for c in PER_GATE:
        assert macro["paired_vs_pi"][c]["ci95_h"][1] < 0, (c, macro["paired_vs_pi"][c])
        gini_pi, gini = macro["gini"]["pi"], macro["gini"][c]
        assert all(gini[s] < gini_pi[s] for s in SEEDS), (c, gini_pi, gini)
    assert result["mpc_gates_solve_ms"]["cpu_median_of_episode_medians"] < SOLVE_TARGET_MS, result["mpc_gates_solve_ms"]
    for c in ("pi-balanced", "mpc-gates-sls"):
        paired = result["micro_skewed"]["paired_vs_pi"][c]
        assert result["verdicts"][f"micro skewed: {c} at least 5 % below PI (mean)"], (c, paired)
    for name in MICRO_RUNS[profile]:
        section = result[f"micro_{name}"]
        assert all(s == "completed" for statuses in section["status"].values() for s in statuses), section["status"]
        for c, d in section["paired_vs_pi"].items():
            assert len(d["seeds"]) == len(SEEDS), (name, c, d)


def _solve_times(records: list[EpisodeRecord]) -> dict[str, Any]:
    """The per-gate MPC's solve times over its episodes: each episode's median and 95th percentile
    [ms] (wall and CPU), its solver failures, and the median of the episodes' medians."""
    infos = [r.controller_info for r in sorted(records, key=lambda r: r.seed) if r.controller == "mpc-gates"]
    out = {
        k: [i[k] for i in infos] for k in ("solve_ms_median", "solve_ms_p95", "solve_cpu_ms_median", "solver_failures")
    }
    out["cpu_median_of_episode_medians"] = float(np.median(out["solve_cpu_ms_median"]))
    out["wall_median_of_episode_medians"] = float(np.median(out["solve_ms_median"]))
    return out


#: PPO's action designs (``train --action``), compared on macro.
PPO_ACTIONS = ("homogeneous", "balanced", "per-class", "per-gate", "pi-residual")
#: The designs run on SUMO: the study's, and the two whose split is queue balancing. The macro
#: mean does not pick for SUMO: per-class was the better of per-class and per-gate on macro
#: (-2.2 %) and lost 39 % on SUMO (``docs/results/per-gate/per_gate_ppo_before_balanced.json``);
#: per-gate does not reach PI on macro.
PPO_ON_SUMO = ("homogeneous", "balanced", "pi-residual")


def _train_policies(run_dir: Path) -> tuple[dict[str, str], dict[str, float]]:
    """{action: policy path} of PPO (train's default recipe, 6D, seed 1) trained on the skewed
    macro scenario with each action design, and their training wall times [s] (resumed when the
    benchmark runs again)."""
    paths, walls = {}, {}
    sha = resolve(None, SKEWED).sha256[:10]  # a folder per calibration: no resume across them
    for action in PPO_ACTIONS:
        result = train(
            out_dir=run_dir / f"ppo_{action}-{sha}",
            scenario=SKEWED,
            action=action,
            recipe=DEFAULT_RECIPE,
            progress_bar=False,
            tensorboard=False,
        )
        paths[action], walls[action] = str(result.policy_path), result.wall_s_total
    return paths, walls


def _ppo_records(plant: str, policies: dict[str, str], store: ResultStore) -> list[EpisodeRecord]:
    """PI, pi-balanced and each policy on the skewed scenario, the policies labelled "ppo-<action>"."""
    runs = [("pi", {}), ("pi-balanced", {}), *[("ppo", {"policy": p}) for p in policies.values()]]
    specs = [RunSpec(plant, c, s, SKEWED.to_dict(), None, o) for c, o in runs for s in SEEDS]
    labels = {p: f"ppo-{a}" for a, p in policies.items()}
    records = run_specs(specs, workers=2, store=store)
    return [
        r if r.controller != "ppo" else replace(r, controller=labels[r.controller_options["policy"]]) for r in records
    ]


def test_per_gate_ppo_against_homogeneous_pi(run_dir: Path, write_result: Any) -> None:
    """PPO with each action design trained on the skewed macro scenario; on macro seeds 1-10 each
    against PI, and on SUMO seeds 1-10 :data:`PPO_ON_SUMO`, each paired against PI and pi-balanced.

    Asserted: every SUMO episode completed and each policy is paired with PI on all ten seeds on
    both plants; pi-residual's whole paired interval below zero on macro and its mean at least 5 %
    below PI's on SUMO (issue 16's targets). Written as verdicts for each per-gate design on SUMO."""
    store = ResultStore(run_dir / "store")
    policies, walls = _train_policies(run_dir)
    macro = _ppo_records("macro", policies, store)
    labels = ["pi", "pi-balanced", *[f"ppo-{a}" for a in PPO_ACTIONS]]
    macro_section = _section(macro, "macro", tuple(labels))
    macro_means = {a: float(np.mean(list(macro_section["tts_h"][f"ppo-{a}"].values()))) for a in PPO_ACTIONS}
    micro = _ppo_records("micro", {a: policies[a] for a in PPO_ON_SUMO}, store)
    micro_labels = ("pi", "pi-balanced", *[f"ppo-{a}" for a in PPO_ON_SUMO])
    micro_section = _section(micro, "micro", micro_labels)
    verdicts = {}
    for a in PPO_ON_SUMO[1:]:
        on_macro, on_micro = macro_section["paired_vs_pi"][f"ppo-{a}"], micro_section["paired_vs_pi"][f"ppo-{a}"]
        verdicts |= {
            f"macro: ppo-{a}'s whole paired 95 % interval below zero": bool(on_macro["ci95_h"][1] < 0),
            f"micro: ppo-{a} at least 5 % below PI (mean)": bool(on_micro["relative"] <= -MICRO_TARGET),
            f"micro: ppo-{a}'s whole paired 95 % interval below zero": bool(on_micro["ci95_h"][1] < 0),
        }
    by = group_tts(micro)
    vs_balanced = {
        f"ppo-{a}": paired_difference(by[("micro", f"ppo-{a}")], by[("micro", "pi-balanced")]).to_dict()
        for a in PPO_ON_SUMO
    }
    result = {
        "seeds": list(SEEDS),
        "scenario": SKEWED.to_dict(),
        "policies": policies,
        "training_wall_s": walls,
        "macro_mean_tts_h": macro_means,
        "on_sumo": list(PPO_ON_SUMO),
        "macro_skewed": macro_section,
        "micro_skewed": micro_section,
        "micro_paired_vs_pi_balanced": vs_balanced,
        "verdicts": verdicts,
    }
    markdown = [
        to_markdown(tuple(macro_section["table_iv"].values()), "Table IV, PPO designs, macro plant, skewed scenario"),
        to_markdown(macro_section["paired_table"], "PPO designs against PI, macro plant, skewed scenario"),
        to_markdown(tuple(micro_section["table_iv"].values()), "Table IV, PPO designs, micro plant, skewed scenario"),
        to_markdown(micro_section["paired_table"], "PPO designs against PI, micro plant, skewed scenario"),
    ]
    (run_dir / "table_iv_ppo.md").write_text("\n".join(markdown))
    write_result("per_gate_ppo", result)

    assert all(s == "completed" for statuses in micro_section["status"].values() for s in statuses)
    for section in (macro_section, micro_section):
        assert all(len(d["seeds"]) == len(SEEDS) for d in section["paired_vs_pi"].values()), section["paired_vs_pi"]
    assert verdicts["macro: ppo-pi-residual's whole paired 95 % interval below zero"], verdicts
    assert verdicts["micro: ppo-pi-residual at least 5 % below PI (mean)"], micro_section["paired_vs_pi"]
