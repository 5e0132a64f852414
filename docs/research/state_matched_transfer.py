"""Does a macro model that matches SUMO's states under PI train a PPO policy that transfers better?

One candidate of ``calibration_structures.py`` ("sumo-like-states": its PI peaks within 10 % of
SUMO's, its TTS 16 % low under PI and 24 % low under NPC) is written as a calibration file, PPO
6D is trained on it with train's default recipe (no randomisation), and the policy runs
zero-shot on SUMO seeds 1-10 at the default demand. It is paired by seed against PI and against
the policy trained on the TTS-fitted point model, whose SUMO episodes the zero-shot benchmark
(``benchmarks/test_transfer_zero_shot.py --calibration docs/results/calibration-ensemble/cal.json``)
stored: pass that benchmark's store so they are read, not rerun (PI's set-point is the same
critical accumulation, 1,101 veh, under both models).

Run from the repository root::

    python docs/research/state_matched_transfer.py --store BENCH_DIR/transfer_zero_shot/store \
        --point-policy BENCH_DIR/transfer_zero_shot/ppo_point-dfa1687dee/policy.zip --out OUT

Writes ``OUT/state_matched_transfer.json`` and ``.md`` (the paired table) atomically; the
training and the SUMO episodes resume from ``OUT`` and the store.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from calibration_structures import CALIBRATION, candidate_model, evaluate, main_runs

from macro.calibration_file import read_calibration, write_calibration
from macro.ntm import RegionModel
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import paired_difference
from perimeter_dual.rl import train
from perimeter_dual.rl.training import DEFAULT_RECIPE

CANDIDATE = "sumo-like-states"
SEEDS = tuple(range(1, 11))


def write_candidate_calibration(out: Path, cache: Path | None) -> Path:
    """The candidate as a calibration file (its fit record says where it comes from)."""
    data = read_calibration(CALIBRATION)
    scenario = Scenario.from_dict(data["scenario"])
    shipped = RegionModel.from_dict(data["region_model"])
    model = candidate_model(shipped, float(data["fit"]["receiving"]["completion_factor"]), CANDIDATE)
    fit = {
        "candidate": CANDIDATE,
        "from": str(CALIBRATION),
        "critical_accumulation_veh": model.critical_accumulation_veh,
    }
    if cache is not None:
        scores = evaluate(model, main_runs(scenario, data, cache))
        fit["targets"] = scores["targets"]
    return write_calibration(out / f"cal-{CANDIDATE}.json", scenario, model, fit=fit, versions=versions())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="the zero-shot benchmark's result store")
    parser.add_argument("--point-policy", type=Path, required=True, help="the benchmark's ppo_point policy.zip")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cache", type=Path, default=None, help="loading-run cache: also score the candidate")
    parser.add_argument(
        "--pi-calibration",
        default=str(CALIBRATION),
        help="the calibration path the benchmark's runs name (the store keys a run by it)",
    )
    args = parser.parse_args()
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
    scenario = read_calibration(CALIBRATION)["scenario"]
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
        "training_wall_s": trained.wall_s_total,
        "tts_h": by,
        "paired": {
            f"{a} - {b}": paired_difference(by[a], by[b]).to_dict()
            for a, b in ((f"ppo_{CANDIDATE}", "pi"), ("ppo_point", "pi"), (f"ppo_{CANDIDATE}", "ppo_point"))
        },
    }
    atomic_write_json(args.out / "state_matched_transfer.json", result)
    lines = ["| difference | seeds | mean [h] | 95 % interval [h] |", "|---|---|---|---|"]
    for name, d in result["paired"].items():
        low, high = d["ci95_h"]
        lines.append(f"| {name} | {len(d['seeds'])} | {d['mean_h']:+.0f} | [{low:+.0f}, {high:+.0f}] |")
    (args.out / "state_matched_transfer.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
