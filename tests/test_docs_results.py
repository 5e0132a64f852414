"""The results the docs show are the ones `perimeter-dual report` writes from the committed runs.

``docs/results/quick`` is a comparison folder (its manifest and store, as `compare` wrote them).
Rebuilding its tables from the stored runs must give the committed tables byte for byte, and
every run must still be current: a change of package or plant-model version, of the shipped
calibration or of a library version makes its runs stale, and this test says to regenerate
them (the command is in ``docs/results/README.md``). The README's headline table is the
committed fidelity table.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from perimeter_dual.cli import main
from perimeter_dual.experiments.compare import load_comparison

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "quick"
REGENERATE = "regenerate them with the command in docs/results/README.md"


#: The committed comparison folders: the study grid's, and an imported site's (docs/sites.md).
SITES = ROOT / "docs" / "results" / "sites"
COMPARISONS = (
    RESULTS,
    SITES / "ingolstadt21-central" / "compare-x2",
    SITES / "cologne8-central" / "compare-x3",
    SITES / "cologne8-central" / "compare-x3-setpoint251",
)


@pytest.mark.parametrize("folder", COMPARISONS, ids=lambda p: p.name)
def test_committed_tables_are_what_report_writes_from_the_committed_runs(folder, tmp_path, capsys):
    stored = load_comparison(folder)
    assert stored.left_out == 0, f"stored runs are stale or missing ({REGENERATE}): {stored.notes}"
    copy = tmp_path / folder.name
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns("tables", "figures", "summary.md"))
    assert main(["report", str(copy)]) == 0
    committed = sorted(p.name for p in (folder / "tables").iterdir())
    assert committed == sorted(p.name for p in (copy / "tables").iterdir())
    for name in committed:
        assert (copy / "tables" / name).read_text() == (folder / "tables" / name).read_text(), name


def test_the_readme_headline_table_is_the_committed_fidelity_table():
    readme = (ROOT / "README.md").read_text()
    start, end = "<!-- headline: docs/results/quick/tables/fidelity.md -->", "<!-- /headline -->"
    assert start in readme and end in readme
    block = readme.split(start, 1)[1].split(end, 1)[0].strip()
    assert block == (RESULTS / "tables" / "fidelity.md").read_text().strip()


def _docs_pages() -> list[Path]:
    return [ROOT / "README.md", ROOT / "docs" / "research-log.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_every_link_in_the_docs_resolves():
    """A relative markdown link ``[text](path)`` in the README or under docs/ names a file that exists."""
    links = [
        (page, target)
        for page in _docs_pages()
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text())
        if "://" not in target
    ]
    assert any(target == "research/meso.md" for _, target in links), "the research log links its topic pages"
    broken = [f"{page.relative_to(ROOT)}: {target}" for page, target in links if not (page.parent / target).exists()]
    assert not broken, broken


def test_every_research_script_the_docs_name_exists():
    """``python -m research.NAME`` and ``research/NAME.py`` in the README or under docs/ name a module of research/."""
    named = {
        module or path
        for page in _docs_pages()
        for module, path in re.findall(
            r"python -m research\.([a-z_]+)|(?<![\w/.-])research/([a-z_]+)\.py", page.read_text()
        )
    }
    assert named, "the docs name the research scripts"
    missing = sorted(name for name in named if not (ROOT / "research" / f"{name}.py").is_file())
    assert not missing, missing
