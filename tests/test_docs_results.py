"""The results the docs show are the ones `perimeter-dual report` writes from the committed runs.

``docs/results/quick`` is a comparison folder (its manifest and store, as `compare` wrote them).
Rebuilding its tables from the stored runs must give the committed tables byte for byte, and
every run must still be current: a change of package or plant-model version, of the shipped
calibration or of a library version makes its runs stale, and this test says to regenerate
them (the command is in ``docs/results/README.md``). The README's headline table is the
committed fidelity table.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from perimeter_dual.cli import main
from perimeter_dual.experiments.compare import load_comparison

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "quick"
REGENERATE = "regenerate them with the command in docs/results/README.md"


def test_committed_tables_are_what_report_writes_from_the_committed_runs(tmp_path, capsys):
    stored = load_comparison(RESULTS)
    assert stored.left_out == 0, f"stored runs are stale or missing ({REGENERATE}): {stored.notes}"
    copy = tmp_path / "quick"
    shutil.copytree(RESULTS, copy, ignore=shutil.ignore_patterns("tables", "figures", "summary.md"))
    assert main(["report", str(copy)]) == 0
    committed = sorted(p.name for p in (RESULTS / "tables").iterdir())
    assert committed == sorted(p.name for p in (copy / "tables").iterdir())
    for name in committed:
        assert (copy / "tables" / name).read_text() == (RESULTS / "tables" / name).read_text(), name


def test_the_readme_headline_table_is_the_committed_fidelity_table():
    readme = (ROOT / "README.md").read_text()
    start, end = "<!-- headline: docs/results/quick/tables/fidelity.md -->", "<!-- /headline -->"
    assert start in readme and end in readme
    block = readme.split(start, 1)[1].split(end, 1)[0].strip()
    assert block == (RESULTS / "tables" / "fidelity.md").read_text().strip()
