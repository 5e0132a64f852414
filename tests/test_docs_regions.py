"""The committed multi-region known answer (docs/results/regions/known-answer-2013, written by
`perimeter-dual regions known-answer`) is what today's code gives, its table is its JSON, the
page docs/regions.md shows that table verbatim, and the claims it states hold in it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from perimeter_dual.experiments.regions import KNOWN_ANSWER_VERSION, known_answer_batch, known_answer_markdown

DOCS = Path(__file__).resolve().parents[1] / "docs"
FOLDER = DOCS / "results" / "regions" / "known-answer-2013"


def _doc() -> dict:
    return json.loads((FOLDER / "known_answer.json").read_text())


def test_the_known_answer_table_is_its_json_and_the_page_shows_it():
    doc = _doc()
    assert doc["known_answer_version"] == KNOWN_ANSWER_VERSION, "stale: rerun `perimeter-dual regions known-answer`"
    table = (FOLDER / "known_answer.md").read_text()
    assert table == known_answer_markdown(doc)
    page = (DOCS / "regions.md").read_text()
    blocks = re.findall(r"<!-- table: (\S+) -->\n(.*?)<!-- /table -->", page, flags=re.S)
    assert blocks, "docs/regions.md shows no generated table"
    for path, block in blocks:
        assert block.strip() == (DOCS / path).read_text().strip(), path


def test_the_known_answer_claims_hold_in_the_committed_runs():
    paired = _doc()["paired"]
    assert paired["mpc-completions - greedy"]["verdict"] == "lower"
    assert paired["greedy - npc"]["verdict"] == "lower"
    assert paired["mpc-completions - npc"]["verdict"] == "lower"


@pytest.mark.parametrize("name", ["npc", "greedy", "pi-regions"])
def test_the_committed_feedback_runs_are_what_the_code_gives(name):
    doc = _doc()
    summaries, _, _ = known_answer_batch(name, doc["seeds"], doc["noise_sigma"])
    stored = doc["runs"][name]["tts_h"]
    for seed, summary in zip(doc["seeds"], summaries):
        assert summary.tts_h == pytest.approx(stored[str(seed)], rel=1e-9), (name, seed)


@pytest.mark.slow  # about 10 s: two MPC episodes
def test_the_committed_mpc_runs_are_what_the_code_gives():
    doc = _doc()
    summaries, _, _ = known_answer_batch("mpc-completions", doc["seeds"][:2], doc["noise_sigma"])
    stored = doc["runs"]["mpc-completions"]["tts_h"]
    for seed, summary in zip(doc["seeds"][:2], summaries):
        assert summary.tts_h == pytest.approx(stored[str(seed)], rel=5e-3), seed


REGIONS = DOCS / "results" / "regions"
COMPARISONS = [
    REGIONS / "ingolstadt21-central-2" / "compare-x2",
    REGIONS / "ingolstadt21-central-2" / "compare-micro-x2",
    REGIONS / "study-grid" / "compare",
    REGIONS / "study-grid" / "compare-x1",
    REGIONS / "study-grid" / "compare-micro-x1",
]


@pytest.mark.parametrize("folder", COMPARISONS, ids=lambda p: f"{p.parent.name}-{p.name}")
def test_a_committed_regions_comparison_table_is_its_json(folder: Path):
    from perimeter_dual.experiments.regions_compare import comparison_markdown

    doc = json.loads((folder / "comparison.json").read_text())
    table = (folder / "comparison.md").read_text()
    assert table == comparison_markdown(doc)
    for name, run in doc["runs"].items():  # a run that did not complete says so in the table
        if any(v != "completed" for v in run["status"].values()):
            assert "Not completed" in table and name in table.split("Not completed")[1]


def test_ingolstadt21s_regions_are_its_committed_site_and_their_tables_its_runs():
    """The partition belongs to the committed site, the calibration to the partition, and the
    MFD table is what `regions mfd` writes from the committed runs (no number typed by hand)."""
    from calibration.regions_calibrate import RegionsCalibration
    from calibration.regions_mfd import RegionsMFD, regions_mfd_markdown
    from calibration.site_mfd import summarise_mfd
    from micro.site_loading import LoadingRun
    from micro.site_partition import read_partition
    from perimeter_dual.core.imported_site import load_site

    folder = REGIONS / "ingolstadt21-central-2"
    site = load_site(DOCS / "results" / "sites" / "ingolstadt21-central")
    partition = read_partition(folder / "partition", site)
    doc = json.loads((folder / "mfd" / "regions_mfd.json").read_text())
    assert doc["partition"]["fingerprint"] == partition.fingerprint()
    runs = tuple(tuple(LoadingRun(**r) for r in region["runs"]) for region in doc["regions"])
    summaries = tuple(summarise_mfd(site, r, storage_veh=g.storage_veh) for r, g in zip(runs, partition.regions))
    mfd = RegionsMFD(site, partition, runs, summaries, {})
    assert (folder / "mfd" / "regions_mfd.md").read_text() == regions_mfd_markdown(mfd)
    assert all(s["congested_branch"] for s in summaries)
    calibration = json.loads((folder / "mfd" / "regions_calibration.json").read_text())
    RegionsCalibration.from_dict(calibration, partition.fingerprint())


@pytest.mark.slow  # about 5 s: 10 macro episodes of 24 gates through the policy
def test_the_committed_multi_region_policy_gives_its_committed_row():
    """ppo-regions in ingolstadt21's macro comparison is the committed policy (its SHA-256 the one
    its training recorded) on the committed calibration, to 1e-6 (torch's kernels differ by 1e-9 between
    installs)."""
    import hashlib

    from calibration.regions_calibrate import RegionsCalibration
    from perimeter_dual.controllers.regions import run_regions_episode
    from perimeter_dual.core.registry import build_regions_controller

    folder = REGIONS / "ingolstadt21-central-2"
    policy = folder / "ppo-x2" / "policy.zip"
    training = json.loads((folder / "ppo-x2" / "training.json").read_text())
    assert hashlib.sha256(policy.read_bytes()).hexdigest() == training["policy_sha256"]
    doc = json.loads((folder / "compare-x2" / "comparison.json").read_text())
    calibration = json.loads((folder / "mfd" / "regions_calibration.json").read_text())
    calibration = RegionsCalibration.from_dict(calibration, doc["partition_fingerprint"])
    assert training["partition_fingerprint"] == doc["partition_fingerprint"]
    assert training["training"]["demand_scale"] == doc["demand_scale"]
    plant = calibration.plant(demand_scale=doc["demand_scale"], noise_sigma=doc["noise_sigma"])
    controller = build_regions_controller("ppo-regions", {"policy": policy})
    summaries = run_regions_episode(plant, controller, doc["seeds"])
    stored = doc["runs"]["ppo-regions"]["tts_h"]
    assert [s.tts_h for s in summaries] == pytest.approx([stored[str(s)] for s in doc["seeds"]], rel=1e-6)


def test_the_sumo_claims_on_ingolstadt21s_regions_hold_in_the_committed_runs():
    """What docs/regions.md says of the SUMO comparison: the MPC lower than the single-region PI on
    every seed with its interval below zero, PPO lower on 9 of 10, the feedback controllers not
    resolved."""
    doc = json.loads((REGIONS / "ingolstadt21-central-2" / "compare-micro-x2" / "comparison.json").read_text())
    assert doc["plant"] == "micro" and doc["seeds"] == list(range(1, 11))
    paired = doc["paired"]
    assert paired["mpc-regions - pi-outer"]["verdict"] == "lower" and paired["mpc-regions - pi-outer"]["lower"] == 10
    assert paired["pi-regions - pi-outer"]["verdict"] == paired["greedy - pi-outer"]["verdict"] == "not resolved"
    assert paired["ppo-regions - pi-outer"]["verdict"] == "lower" and paired["ppo-regions - pi-outer"]["lower"] == 9
    assert all(v == "completed" for run in doc["runs"].values() for v in run["status"].values())


def test_the_readme_and_the_page_quote_the_committed_sumo_result():
    doc = json.loads((REGIONS / "ingolstadt21-central-2" / "compare-micro-x2" / "comparison.json").read_text())
    mpc = doc["paired"]["mpc-regions - pi-outer"]
    low, high = mpc["ci95_h"]
    quoted = [f"{-100 * mpc['relative']:.0f} % below", f"[{low:,.0f}, {high:,.0f}] veh h"]
    for page in (DOCS.parent / "README.md", DOCS / "regions.md"):
        text = " ".join(page.read_text().split())
        assert all(q in text for q in quoted), (page.name, quoted)


def test_the_sumo_claims_on_the_study_grids_regions_hold_in_the_committed_runs():
    """docs/regions.md: on the grid both multi-region controllers are higher than the single-region
    PI on every seed; the macro model at x1 has every controller but pi-regions tie."""
    doc = json.loads((REGIONS / "study-grid" / "compare-micro-x1" / "comparison.json").read_text())
    for name in ("pi-regions", "mpc-regions"):
        assert doc["paired"][f"{name} - pi-outer"]["verdict"] == "higher"
        assert doc["paired"][f"{name} - pi-outer"]["higher"] == 10
    assert (
        doc["paired"]["mpc-regions - npc"]["verdict"] == doc["paired"]["pi-regions - npc"]["verdict"] == "not resolved"
    )
    assert doc["paired"]["pi-outer - npc"]["verdict"] == "lower" and doc["paired"]["pi-outer - npc"]["lower"] == 10
    assert round(100 * doc["paired"]["pi-outer - npc"]["relative"]) == -45
    assert round(100 * doc["paired"]["npc - pi-outer"]["relative"]) == 83
    macro = json.loads((REGIONS / "study-grid" / "compare-x1" / "comparison.json").read_text())
    for name in ("npc", "greedy", "mpc-regions"):
        assert abs(macro["paired"][f"{name} - pi-outer"]["relative"]) < 1e-4, name


def test_who_waits_on_ingolstadt21s_macro_comparison_is_what_the_page_says():
    """docs/regions.md: the controllers that beat pi-outer hold fewer vehicle-hours at the gates;
    the MPC's worst gate waits longest, PPO's least of those that meter; pi-regions holds the
    south-to-north boundary hardest."""
    doc = json.loads((REGIONS / "ingolstadt21-central-2" / "compare-x2" / "comparison.json").read_text())

    def mean(name, what):
        figures = doc["runs"][name]["interfaces"].values()
        values = [what(f) for f in figures]
        return sum(values) / len(values)

    waiting = {n: mean(n, lambda f: sum(f["gates"]["waiting_veh_h"])) for n in doc["runs"]}
    worst = {n: mean(n, lambda f: max(d for d in f["gates"]["mean_delay_min"] if d is not None)) for n in doc["runs"]}
    for name in ("greedy", "mpc-regions", "ppo-regions"):
        assert doc["paired"][f"{name} - pi-outer"]["verdict"] == "lower" and waiting[name] < waiting["pi-outer"]
    assert max(worst, key=worst.get) == "mpc-regions"
    assert min((n for n in worst if n != "npc"), key=worst.get) == "ppo-regions"
    u = {n: mean(n, lambda f: f["boundaries"]["mean_u"][0]) for n in doc["runs"]}
    assert min(u, key=u.get) == "pi-regions" and doc["boundaries"][0] == [0, 1]
    assert round(mean("mpc-regions", lambda f: f["gate_delay_min"]), 1) == 8.8
    assert round(mean("pi-outer", lambda f: f["gate_delay_min"])) == 16
    assert round(worst["mpc-regions"]) == 41 and round(worst["ppo-regions"]) == 18


def test_the_partitioners_cuts_of_ingolstadt21_are_their_json_and_what_the_page_says():
    from micro.site_partitioner import cuts_markdown

    folder = REGIONS / "ingolstadt21-found"
    doc = json.loads((folder / "regions_partitioner.json").read_text())
    assert (folder / "regions_partitioner.md").read_text() == cuts_markdown(doc)
    hand, two = doc["hand_drawn"], doc["cuts"]["2"]
    assert two["quality"]["within_variance_share"] < hand["quality"]["within_variance_share"]
    assert two["boundary_edges"] == 13 and hand["boundary_edges"] == 28
    assert round(doc["cuts"]["3"]["quality"]["within_variance_share"], 2) == 0.53


@pytest.mark.parametrize("site", ["ingolstadt21-central-2", "study-grid"])
def test_the_held_out_targets_are_what_the_committed_calibration_gives(site):
    """Each committed partition's held-out table: its macro plant rerun against the committed
    loading runs of the held-out seed."""
    from calibration.regions_calibrate import RegionsCalibration
    from calibration.regions_heldout import heldout_markdown, heldout_targets
    from micro.site_loading import LoadingRun

    folder = REGIONS / site / "mfd"
    doc = json.loads((folder / "regions_mfd.json").read_text())
    runs = [[LoadingRun(**r) for r in region["runs"]] for region in doc["regions"]]
    calibration = json.loads((folder / "regions_calibration.json").read_text())
    calibration = RegionsCalibration.from_dict(calibration, doc["partition"]["fingerprint"])
    again = heldout_targets([r["name"] for r in doc["regions"]], runs, calibration)
    assert (folder / "regions_heldout.md").read_text() == heldout_markdown(again)


def test_what_the_page_says_of_ingolstadt21s_held_out_targets():
    rows = json.loads((REGIONS / "ingolstadt21-central-2" / "mfd" / "regions_heldout.json").read_text())["rows"]
    at = {(r["scale"], r["region"]): r for r in rows}
    for scale in (0.5, 1.0):
        for region in ("south", "north"):
            assert abs(at[scale, region]["inside_error"]) <= 0.10
            assert -0.37 <= round(at[scale, region]["peak_error"], 2) <= -0.09
    assert round(at[1.5, "south"]["inside_error"], 2) == -0.76
    assert all(at[2.0, r]["inside_veh_h"]["sumo"] < at[1.5, r]["inside_veh_h"]["sumo"] for r in ("south", "north"))
    assert all(at[2.0, r]["inside_error"] > 1.0 for r in ("south", "north"))
