"""The shipped meso calibration against micro on the held-out seeds 6-10 (the same trips).

Runs no control and PI on micro, on meso with the shipped parameters and on meso with SUMO's
own, and fits meso's MFD from its loading runs on seeds the calibration did not fit (its
``check_loading``), as the calibration fits it. Written to
``meso_calibration.json``: every TTS, each relative error with its 95 % interval (the difference
paired by seed, as a share of micro's mean) and the verdict on each of the issue's
targets (mean TTS within 10 % of micro's for no control and PI; critical accumulation within 10 %).
Asserted, in a form that can fail: the shipped parameters are closer to micro than SUMO's own for
both controllers, and the critical accumulation is within its 10 % target. The two TTS targets
are written as verdicts (missed by the shipped calibration: see
``docs/results/meso/meso_calibration.md``).
About 8 minutes here; the episodes are stored, so a rerun is quick.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from calibration.loading import run_loading
from calibration.meso import (
    MESO_TARGET_NCRIT_ERROR,
    MESO_TARGET_TTS_ERROR,
    MesoFitPlan,
    error_interval,
    meso_critical_accumulation,
)
from macro.builders import resolve_calibration
from micro.meso import SUMO_DEFAULTS, shipped_meso_parameters
from perimeter_dual.core import DEFAULT_SCENARIO
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import BUILDERS, RunSpec

pytestmark = [pytest.mark.micro, pytest.mark.slow]

SEEDS = MesoFitPlan().heldout_seeds
CONTROLLERS = ("npc", "pi")


def _tts_by_seed(records, controller: str) -> dict[int, float]:
    values = {r.seed: r.tts_h for r in records if r.controller == controller}
    assert len(values) == len(SEEDS) and all(r.status == "completed" for r in records), [r.status for r in records]
    return values


def test_the_shipped_meso_calibration_on_held_out_seeds(results_dir, write_result):
    store = ResultStore(results_dir / "meso_calibration_store")
    scenario = DEFAULT_SCENARIO.to_dict()
    variants = {"micro": ("micro", {}), "shipped": ("meso", {}), "sumo": ("meso", {"meso": SUMO_DEFAULTS.to_dict()})}
    tts = {}
    for name, (plant, options) in variants.items():
        specs = [RunSpec(plant, c, s, scenario, None, {}, options) for c in CONTROLLERS for s in SEEDS]
        records = run_specs(specs, workers=2, store=store)
        tts[name] = {c: _tts_by_seed(records, c) for c in CONTROLLERS}
    means = {name: {c: float(np.mean(list(v.values()))) for c, v in by_c.items()} for name, by_c in tts.items()}
    meso_names = ("shipped", "sumo")
    errors = {name: {c: means[name][c] / means["micro"][c] - 1.0 for c in CONTROLLERS} for name in meso_names}
    intervals = {name: {c: error_interval(tts[name][c], tts["micro"][c]) for c in CONTROLLERS} for name in meso_names}
    run = partial(run_loading, DEFAULT_SCENARIO, builders=BUILDERS, cache_dir=results_dir / "meso_loading", workers=2)
    mfd = meso_critical_accumulation(DEFAULT_SCENARIO, MesoFitPlan().check_loading, shipped_meso_parameters(), run)
    micro_ncrit = resolve_calibration(None, DEFAULT_SCENARIO).model.mfd.critical_accumulation_veh
    ncrit_error = mfd["critical_accumulation_veh"] / micro_ncrit - 1.0
    verdicts = {
        **{f"heldout_tts_{c}": abs(errors["shipped"][c]) <= MESO_TARGET_TTS_ERROR for c in CONTROLLERS},
        "critical_accumulation": abs(ncrit_error) <= MESO_TARGET_NCRIT_ERROR,
    }
    numbers = {
        "seeds": list(SEEDS),
        "tts_h": tts,
        "mean_tts_h": means,
        "error": errors,
        "error_ci95": intervals,
        "mfd": {**mfd, "micro_critical_accumulation_veh": micro_ncrit, "error": ncrit_error},
        "verdicts": verdicts,
        "meso_shipped": shipped_meso_parameters().to_dict(),
    }
    write_result("meso_calibration", numbers)
    print(numbers)
    assert all(abs(errors["shipped"][c]) < abs(errors["sumo"][c]) for c in CONTROLLERS), errors
    assert verdicts["critical_accumulation"], numbers["mfd"]
