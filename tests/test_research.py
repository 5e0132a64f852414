"""Every research script (``research/``) on a tiny budget: its own code path, end to end.

The scripts' committed results come from the default scenario on SUMO seeds 1-10 and trainings of
thousands of episodes; here each runs on :data:`TINY` (the default network, so the committed
calibration files fit it, with 2 % of the study's trips over one 16-minute interval: about 340), on one or two
seeds, with PPO trained for a few episodes. A test checks what the script computes from the runs
(errors, paired differences, tables), not the numbers of the committed results.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")  # the rl extra: the imports below need it

from calibration.loading import LoadingPlan
from macro.calibration_file import read_calibration
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.store import ResultStore
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE
from research import (
    calibration_structures,
    hysteresis_transfer,
    meso_levers,
    meso_recheck,
    meso_teleport,
    micro_scratch,
    mpc_state_matched,
    offset_free_mpc,
    paired_runs,
    per_gate_state_matched,
    pi_residual,
    residual_reach,
)

TINY = DEFAULT_SCENARIO.replace(
    name="research-smoke", demand_scale=0.02, demand_duration_s=960.0, n_demand_intervals=1, episode_cap_s=3600.0
)
TINY_SKEWED = TINY.replace(feeder_skew=3.0, skewed_side="north")
#: PPO for a few macro episodes in batches of 2, a small network.
TINY_RECIPE = DEFAULT_RECIPE.replace(episodes=4, episodes_per_batch=2, net_arch=(16, 16), n_epochs=2, minibatch_size=16)


#: meso_teleport's ``--point`` at the meso file's grid point with the plant's teleport time.
POINT_ARGS = ["--point", "1.0", "2.1", "0.4", "2", "0"]


def _mean_difference(section: dict, label: str, baseline: str = "pi") -> float:
    tts = section["tts_h"]
    return float(np.mean([tts[label][s] - tts[baseline][s] for s in tts[label]]))


def test_paired_runs_label_every_run_and_pair_it_by_seed(tmp_path: Path) -> None:
    runs: paired_runs.Runs = {"pi": ("pi", None, {}), "fixed-rate": ("fixed", None, {})}
    records = paired_runs.labelled_records(
        "macro", TINY.to_dict(), runs, ResultStore(tmp_path / "store"), (1, 2, 3), workers=1
    )
    assert [r.controller for r in records] == ["pi"] * 3 + ["fixed-rate"] * 3
    assert [r.seed for r in records] == [1, 2, 3] * 2
    section = paired_runs.paired_section(records, list(runs))
    paired = section["paired_vs_pi"]["fixed-rate"]
    assert paired["seeds"] == [1, 2, 3]
    assert paired["mean_h"] == pytest.approx(_mean_difference(section, "fixed-rate"))
    assert section["status"]["pi"] == ["completed"] * 3
    assert paired_runs.seed_text((1, 2, 3)) == "1-3" and paired_runs.seed_text((1, 3)) == "1, 3"


def _meso_file(path: Path) -> Path:
    """A meso calibration file as ``calibrate-meso`` writes one, on TINY: one grid point, fitting
    seed 1, held-out seeds 2 and 3, micro's TTS given (the scripts read it, never rerun it)."""
    point = {"free": 1.0, "jam": 2.1, "jam_threshold": 0.4, "recheck_s": 2.0}
    doc = {
        "scenario": TINY.to_dict(),
        "factors": point,
        "plan": {"fit_seeds": [1], "heldout_seeds": [2, 3]},
        "grid": [{**point, "fit_errors": {"npc": 0.05, "pi": -0.02, "critical_accumulation": 0.0}}],
        "mfd": {"micro_critical_accumulation_veh": 60.0},
        "micro_tts_h": {"npc": {"1": 90.0, "2": 100.0, "3": 120.0}, "pi": {"1": 85.0, "2": 95.0, "3": 110.0}},
    }
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.micro
def test_meso_recheck_and_teleport_judge_a_grid_point_on_the_same_meso_runs(tmp_path: Path) -> None:
    calibration, cache = _meso_file(tmp_path / "meso.json"), tmp_path / "cache"
    meso_recheck.main(["--cache", str(cache), "--out", str(tmp_path / "recheck"), "--calibration", str(calibration)])
    recheck = json.loads((tmp_path / "recheck.json").read_text())
    (point,) = recheck["points"]
    meso = point["heldout_meso_tts_h"]
    micro = {"npc": [100.0, 120.0], "pi": [95.0, 110.0]}
    for c in ("npc", "pi"):
        assert point["heldout_errors"][c] == pytest.approx(np.mean(meso[c]) / np.mean(micro[c]) - 1.0)
        low, high = point["heldout_errors_ci95"][c]
        assert low < point["heldout_errors"][c] < high
    assert set(point["npc_ratio_by_seed"]) == {"1", "2", "3"}
    table = (tmp_path / "recheck.md").read_text()
    assert "fitting seeds 1 and held-out seeds 2-3" in table and table.count("\n| 1 | 2.1 | 0.4 | 2 |") == 1

    out = tmp_path / "teleport"
    meso_teleport.main(["--cache", str(cache), "--out", str(out), "--calibration", str(calibration), *POINT_ARGS])
    (teleport,) = json.loads(out.with_suffix(".json").read_text())["points"]
    assert teleport["time_to_teleport_s"] is None
    # the plant's teleport time is the grid point itself: the same meso runs, read from the cache
    assert [teleport["heldout"]["meso_tts_h"]["npc"][s] for s in ("2", "3")] == meso["npc"]
    assert teleport["heldout"]["npc"]["error"] == pytest.approx(point["heldout_errors"]["npc"])
    assert "plant (300)" in out.with_suffix(".md").read_text()


@pytest.mark.micro
@pytest.mark.slow
def test_meso_levers_score_each_point_against_micro(tmp_path: Path) -> None:
    points = [(meso_levers.POINTS[0], False), (meso_levers.LANE_QUEUE_POINTS[1], True)]
    out = meso_levers.lever_points(tmp_path / "cache", points, scenario=TINY, seeds=(1,), setpoint_veh=60.0)
    assert out["seeds"] == [1] and [p["lane_queue"] for p in out["points"]] == [False, True]
    for p in out["points"]:
        for c in ("npc", "pi"):
            assert len(p["tts_h"][c]) == 1
            assert p["errors"][c] == pytest.approx(np.mean(p["tts_h"][c]) / out["micro_mean_tts_h"][c] - 1.0)
    assert out["points"][0]["jam"] == 2.4 and out["points"][1]["jam"] == 2.7


@pytest.mark.micro
@pytest.mark.slow
def test_micro_scratch_trains_a_piece_and_judges_it_against_pi(tmp_path: Path) -> None:
    runs, store = tmp_path / "run", ResultStore(tmp_path / "store")
    recipe = TINY_RECIPE.replace(episodes=4)
    out, table = micro_scratch.piece(runs, store, 2, scenario=TINY, recipe=recipe, selection_seeds=(11,), seeds=(1, 2))
    assert out["budget_episodes"] == 4 and 2 <= out["episodes"] < 4 and not out["complete"]
    label = f"ppo-micro-scratch-{out['episodes']}"
    assert (runs / "checkpoint.zip").is_file() and out["policy"].startswith(str(runs))
    assert out["micro"]["paired_vs_pi"][label]["mean_h"] == pytest.approx(_mean_difference(out["micro"], label))
    assert out["learning_curve_seeds_11_13"] and f"after {out['episodes']} of 4 episodes, micro seeds 1-2" in table
    again, _ = micro_scratch.piece(runs, store, None, scenario=TINY, recipe=recipe, selection_seeds=(11,), seeds=(1, 2))
    assert again["complete"] and again["episodes"] >= 4  # the same run, resumed to its budget


@pytest.mark.micro
@pytest.mark.slow
def test_mpc_state_matched_pairs_every_mpc_against_pi(tmp_path: Path) -> None:
    out, table = mpc_state_matched.by_demand(ResultStore(tmp_path / "store"), (0.02,), scenario=TINY, seeds=(1,))
    section = out["demand 0.02"]
    assert set(section["paired_vs_pi"]) == set(mpc_state_matched.RUNS) - {"pi"}
    for label in section["paired_vs_pi"]:
        assert section["paired_vs_pi"][label]["mean_h"] == pytest.approx(_mean_difference(section, label))
    assert "demand 0.02, seeds 1" in table and out["calibrations"][0].endswith("cal-sumo-like-states.json")


@pytest.mark.micro
def test_offset_free_mpc_records_the_disturbance_estimate(tmp_path: Path) -> None:
    store = ResultStore(tmp_path / "store")
    out = offset_free_mpc.offset_free_runs(store, scenario=TINY_SKEWED, seeds=(1,), alphas=(0.7,), workers=1)
    assert list(out["runs"]) == ["pi", "pi-balanced", "mpc-gates, alpha 0.7"]
    for run in out["runs"].values():
        assert run["mean_tts_h"] == pytest.approx(np.mean(run["tts_h"])) and run["status"] == ["completed"]
    assert out["runs"]["mpc-gates, alpha 0.7"]["accumulation_error_veh_mean"][0] is not None
    assert out["runs"]["pi"]["accumulation_error_veh_mean"] == [None]


@pytest.mark.micro
@pytest.mark.slow
def test_hysteresis_transfer_trains_across_the_ensemble_and_pairs_on_three_plants(tmp_path: Path) -> None:
    store = ResultStore(tmp_path / "store")
    out, table = hysteresis_transfer.transfer(
        store, tmp_path / "runs", "calibration-hysteresis", scenario=TINY, seeds=(1,), recipe=TINY_RECIPE
    )
    assert list(out)[-3:] == ["macro", "macro (the new point model)", "micro"]
    assert set(out["micro"]["paired_vs_pi"]) == {"ppo-pi-residual-ensemble-hysteresis", "mpc-hysteresis"}
    assert (tmp_path / "runs" / "pi_residual_ensemble_hysteresis" / "policy.zip").is_file()
    assert table.count("**Against PI,") == 3 and "demand 0.02, seeds 1**" in table


@pytest.mark.micro
@pytest.mark.slow
def test_per_gate_state_matched_runs_every_controller_on_both_plants(tmp_path: Path) -> None:
    store = ResultStore(tmp_path / "store")
    out, table = per_gate_state_matched.study(
        store, tmp_path / "runs", scenario=TINY_SKEWED, seeds=(1,), recipe=TINY_RECIPE
    )
    assert "mpc-gates-sls" not in out["macro"]["tts_h"] and "mpc-gates-sls" in out["micro"]["tts_h"]
    assert set(out["micro"]["vs_pi_balanced"]) == {"mpc-gates-sls", "ppo-balanced-sls"}
    assert out["micro"]["paired_vs_pi"]["mpc-gates"]["mean_h"] == pytest.approx(
        _mean_difference(out["micro"], "mpc-gates")
    )
    assert table.count("Table IV, ") == 2


@pytest.mark.micro
@pytest.mark.slow
def test_pi_residual_trains_judges_and_confirms(tmp_path: Path) -> None:
    policies = {
        "skewed": (TINY_SKEWED, None, "none"),
        "uniform-sls-homogeneous": (TINY, pi_residual.STATE_MATCHED, "none"),
    }
    evaluations = {
        "skewed": (TINY_SKEWED, ("pi", "pi-balanced"), ("skewed",)),
        "uniform": (TINY, ("pi",), ("uniform-sls-homogeneous",)),
    }
    out, table = pi_residual.study(
        ResultStore(tmp_path / "store"),
        tmp_path / "runs",
        policies=policies,
        evaluations=evaluations,
        confirm=("uniform-sls-homogeneous",),
        seeds=(1,),
        confirm_seeds=(1, 2),
        recipe=TINY_RECIPE,
    )
    assert set(out["policies"]) == set(policies)
    skewed = out["micro_skewed"]
    assert set(skewed["paired_vs_pi-balanced"]) == {"pi", "ppo-pi-residual-skewed"}
    confirm = out["micro_uniform_seeds_1_2"]["paired_vs_pi"]["ppo-pi-residual-uniform-sls-homogeneous"]
    assert confirm["seeds"] == [1, 2]
    assert "micro plant, uniform scenario, seeds 1-2" in table


@pytest.mark.micro
@pytest.mark.slow
def test_residual_reach_trains_each_reach_and_pairs_it_against_pi(tmp_path: Path) -> None:
    out, table = residual_reach.reach_study(
        ResultStore(tmp_path / "store"), tmp_path / "runs", (1,), reaches=(25.0,), scenario=TINY, recipe=TINY_RECIPE
    )
    assert out["claim"] == "ppo-reach-25" and list(out["policies"]) == ["ppo-reach-25"]
    for plant in ("macro", "micro"):
        paired = out[plant]["paired_vs_pi"]["ppo-reach-25"]
        assert paired["mean_h"] == pytest.approx(_mean_difference(out[plant], "ppo-reach-25"))
    assert "(claim: ppo-reach-25)" in table


def test_calibration_structures_writes_candidates_and_the_span_without_sumo(tmp_path: Path) -> None:
    path = calibration_structures.write_candidate_calibration(tmp_path, None, "sumo-like-states")
    assert path.name == "cal-sumo-like-states.json"
    written = read_calibration(path)
    assert written["fit"]["candidate"] == "sumo-like-states" and "targets" not in written["fit"]
    committed = read_calibration(calibration_structures.RESULTS_DIR / "cal-sumo-like-states.json")
    assert written["region_model"] == committed["region_model"]  # the committed file is this candidate
    span = read_calibration(calibration_structures.write_span_calibration(tmp_path, None))
    assert [m["blend_weight"] for m in span["ensemble"]] == list(calibration_structures.SPAN_WEIGHTS)
    assert span["ensemble"][-1]["region_model"]["mfd"] == committed["region_model"]["mfd"]


@pytest.mark.micro
@pytest.mark.slow
def test_calibration_structures_scores_candidates_on_loading_runs(tmp_path: Path) -> None:
    plan = LoadingPlan(scales=(1.0,), seeds=(1, 2), fixed_rates_veh_h=(150.0,), heldout_seeds=(2,))
    search = calibration_structures.Search(plan=plan, scenario=TINY, seeds=(1,), recipe=TINY_RECIPE)
    cache = tmp_path / "cache"
    table = calibration_structures.score(cache, tmp_path, search)
    scored = json.loads((tmp_path / "calibration_structures.json").read_text())["candidates"]
    assert sorted(scored) == sorted(calibration_structures.CANDIDATES)
    assert all(table.count(f"| {name} |") == 1 for name in scored)
    assert scored["shipped"]["fit_loss"] != scored["sumo-like-states"]["fit_loss"]
    branches = calibration_structures.branches(cache, tmp_path, search)
    assert "| npc, demand 0.02 | loading |" in branches and (tmp_path / "calibration_branches.json").is_file()
    model, report = calibration_structures.fit_hysteresis(cache, "shipped", 6, search)
    assert model.hysteresis is not None and re.search(r"after \d+ replays of the fitting seeds", report)

    point = train(out_dir=tmp_path / "point", scenario=TINY, recipe=TINY_RECIPE, progress_bar=False, tensorboard=False)
    out = tmp_path / "transfer"
    table = calibration_structures.transfer(ResultStore(tmp_path / "store"), point.policy_path, out, search=search)
    result = json.loads((out / "state_matched_transfer.json").read_text())
    assert sorted(result["paired"]) == [
        "ppo_point - pi",
        "ppo_sumo-like-states - pi",
        "ppo_sumo-like-states - ppo_point",
    ]
    assert (out / "cal-sumo-like-states.json").is_file() and table.count("\n| ppo_") == 3
