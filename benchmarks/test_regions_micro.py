"""The multi-region micro plant at full size (issue 35): the study grid (imported as a site, as
``benchmarks/test_regions_grid.py`` does) split into its centre and periphery, two whole SUMO
episodes of the committed comparison (docs/results/regions/study-grid/compare-micro-x1, written by
``perimeter-dual regions compare ... --plant micro``) rerun: the single-region PI on the outer
perimeter and the multi-region MPC on seed 1. SUMO is deterministic for a seed and a version,
so each TTS must equal the committed one; the plant's meters and measurement must still hold
every vehicle where it is. Writes ``benchmarks/results/regions_micro.json``. About 5 minutes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytestmark = [pytest.mark.micro, pytest.mark.slow]

COMMITTED = Path(__file__).resolve().parents[1] / "docs" / "results" / "regions" / "study-grid"


def test_two_committed_sumo_episodes_of_the_study_grids_regions_reproduce(tmp_path: Path, write_result) -> None:
    from test_known_answer_grid import _imported_grid

    from calibration.regions_calibrate import RegionsCalibration
    from micro.site_partition import SitePartition
    from perimeter_dual.experiments.regions_micro import run_regions_micro_comparison

    committed = json.loads((COMMITTED / "compare-micro-x1" / "comparison.json").read_text())
    _, site = _imported_grid(tmp_path, 1)
    mfd = json.loads((COMMITTED / "mfd" / "regions_mfd.json").read_text())
    partition = SitePartition.from_dict(mfd["partition"], site)
    doc = json.loads((COMMITTED / "mfd" / "regions_calibration.json").read_text())
    calibration = RegionsCalibration.from_dict(doc, partition.fingerprint())
    again = run_regions_micro_comparison(
        site, partition, calibration, tmp_path / "cmp", seeds=[1], demand_scale=committed["demand_scale"],
        controllers=["pi-outer", "mpc-regions"], title="study grid, centre and periphery",
    )  # fmt: skip
    result = {}
    for name in ("pi-outer", "mpc-regions"):
        run, was = again["runs"][name], committed["runs"][name]
        assert run["status"]["1"] == was["status"]["1"] == "completed"
        result[name] = {"tts_h": run["tts_h"]["1"], "committed_tts_h": was["tts_h"]["1"]}
        assert run["tts_h"]["1"] == pytest.approx(was["tts_h"]["1"], rel=1e-9), name
        assert run["tts_inside_h"]["1"] == pytest.approx(was["tts_inside_h"]["1"], rel=1e-9), name
    write_result("regions_micro", result)
