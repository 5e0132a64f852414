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
