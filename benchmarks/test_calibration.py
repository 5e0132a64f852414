"""The whole calibration from SUMO loading runs on 2 workers: wall time and the sim-to-sim gap.

Runs ``calibration.calibrate`` (loading runs, MFD fits, PI runs, the receiving replay fit)
and ``calibration.validate`` (the held-out seeds, micro against the calibrated macro plant)
from an empty cache, so the wall time is the whole job's.

``--profile quick`` (default): demand factors 0.75 and 1.0, seeds 1-3, seed 3 held out (15
micro runs, 7.4 min on 2 cores). Asserts the file loads for the scenario, the chosen MFD's
critical accumulation lies within 20 % of where micro production peaks (two fitting seeds
place it 16 % low: 946 against 1,131 veh; the full plan's five, 7 %), and the calibrated
macro plant predicts micro's TTS under PI within 10 % on the held-out seed (measured: -4.3 %;
NPC on that one seed, an outlier of micro's bimodal NPC, -22 %, recorded, not asserted).

``--profile full``: the shipped calibration's plan (seeds 1-8, 6-8 held out; 40 micro runs,
about 20 min). Asserts the issue's targets: the calibrated macro plant predicts the held-out
seeds' mean TTS under NPC and under PI within 10 %, mean absolute error per seed within 10 %,
critical accumulation within 10 % of micro's production peak; and that it reproduces the
shipped file's region model exactly (SUMO and the fit are deterministic).

Writes ``calibration.json``: wall time, runs, fitted parameters, validation rows and the verdict on
each of issue 15's sim-to-sim targets (:data:`calibration.targets.TARGETS`; recorded, not asserted).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from calibration.calibrate import calibrate
from calibration.loading import LoadingPlan
from calibration.targets import targets_markdown
from calibration.validate import validate, validation_markdown
from macro.calibration_file import SHIPPED_CALIBRATION, load_region_model, read_calibration
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.experiments.factory import BUILDERS

PLANS = {
    "quick": LoadingPlan(scales=(0.75, 1.0), seeds=(1, 2, 3), heldout_seeds=(3,), fixed_rates_veh_h=(150.0,)),
    "full": LoadingPlan(
        scales=(0.75, 1.0), seeds=(1, 2, 3, 4, 5, 6, 7, 8), heldout_seeds=(6, 7, 8), fixed_rates_veh_h=(150.0,)
    ),
}


def test_default_calibration_wall_time_and_gap(profile: str, results_dir: Path, write_result: Any) -> None:
    plan = PLANS[profile]
    work = results_dir / f"calibration-{profile}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    start = time.perf_counter()
    result = calibrate(
        DEFAULT_SCENARIO, plan, builders=BUILDERS, out=work / "cal.json", cache_dir=work / "runs", workers=2
    )
    calibrate_s = time.perf_counter() - start
    validation = validate(
        DEFAULT_SCENARIO,
        work / "cal.json",
        builders=BUILDERS,
        seeds=plan.heldout_seeds,
        cache_dir=work / "runs",
        workers=2,
    )
    wall_s = time.perf_counter() - start
    fit = result["fit"]
    peak = fit["peak_production_accumulation_veh"]
    critical = fit["critical_accumulation_veh"]
    record = {
        "plan": {"scales": plan.scales, "seeds": plan.seeds, "heldout_seeds": plan.heldout_seeds},
        "workers": 2,
        "calibrate_wall_s": calibrate_s,
        "wall_s": wall_s,
        "runs": len(fit["loading_runs"]),
        "chosen_form": fit["chosen_form"],
        "critical_accumulation_veh": critical,
        "peak_production_accumulation_veh": peak,
        "receiving": {k: v for k, v in fit["receiving"].items() if k != "runs"},
        "validation": validation,
        "validation_markdown": validation_markdown(validation),
        # issue 15's sim-to-sim targets, judged on the held-out seeds (recorded, not asserted: missed
        # by today's structures, see docs/research/calibration_structures.md)
        "heldout_targets": fit["heldout_targets"],
        "heldout_targets_markdown": targets_markdown(fit["heldout_targets"]),
    }
    write_result("calibration", record)
    load_region_model(work / "cal.json", DEFAULT_SCENARIO)  # a valid file for the scenario
    rows = {(r["controller"], r["seed"]): r["relative_error"] for r in validation["rows"]}
    if profile == "quick":
        assert abs(critical / peak - 1) < 0.20, f"N_crit {critical:.0f} veh vs micro production peak {peak:.0f} veh"
        pi = [e for (c, _), e in rows.items() if c == "pi"]
        assert all(abs(e) < 0.10 for e in pi), f"PI on the held-out seed: {pi}"
        return
    assert abs(critical / peak - 1) < 0.10, f"N_crit {critical:.0f} veh vs micro production peak {peak:.0f} veh"
    for c in ("npc", "pi"):
        assert abs(validation["relative_error_of_mean"][c]) < 0.10, validation_markdown(validation)
        assert validation["mean_abs_relative_error"][c] < 0.10, validation_markdown(validation)
    shipped = read_calibration(SHIPPED_CALIBRATION)["region_model"]
    produced = json.loads((work / "cal.json").read_text())["region_model"]
    assert produced == shipped, "the full plan did not reproduce macro/data/calibration_default.json"
