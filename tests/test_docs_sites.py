"""The committed imported sites (docs/results/sites/: ingolstadt21's and cologne8's centres) load on
any machine with the sumo-rl wheel (their files are found by their path in the wheel and their
hashes hold), and their MFD tables are what `network mfd` writes from their committed runs (no
number typed by hand)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from calibration.site_mfd import SiteMFD, mfd_markdown
from micro.site_loading import LoadingRun
from perimeter_dual.core.imported_site import load_site

SITE = Path(__file__).resolve().parents[1] / "docs" / "results" / "sites" / "ingolstadt21-central"


@pytest.mark.parametrize(
    ("folder", "name", "metered"), [(SITE, "ingolstadt21", 20), (SITE.parent / "cologne8-central", "cologne8", 6)]
)
def test_the_committed_site_loads_and_its_tables_are_its_runs(folder: Path, name: str, metered: int) -> None:
    site = load_site(folder)
    assert site.name == name and site.n_feeders == metered
    doc = json.loads((folder / "mfd" / "mfd.json").read_text())
    assert doc["site"]["fingerprint"] == site.fingerprint()
    mfd = SiteMFD(site=site, runs=tuple(LoadingRun(**r) for r in doc["runs"]), summary=doc["summary"])
    assert (folder / "mfd" / "mfd.md").read_text() == mfd_markdown(mfd)
    assert doc["summary"]["congested_branch"] is True


def _blocks(page: str, tag: str) -> list[tuple[str, str]]:
    """The ``<!-- tag: PATH -->`` ... ``<!-- /tag -->`` blocks of a page: (PATH, the text between)."""
    import re

    return re.findall(rf"<!-- {tag}: (\S+) -->\n(.*?)<!-- /{tag} -->", page, flags=re.S)


def test_the_sites_page_shows_the_committed_calibration_and_tables() -> None:
    """docs/sites.md's generated blocks are what the committed files give: the calibration's fit as
    `calibrate` prints it, and the comparison's tables verbatim (no number typed by hand)."""
    from calibration.site_calibrate import site_fit_markdown

    docs = SITE.parents[2]
    page = (docs / "sites.md").read_text()
    fits, tables = _blocks(page, "site-fit"), _blocks(page, "table")
    assert fits and tables
    for path, block in fits:
        fit = json.loads((docs / path).read_text())["fit"]
        assert block.strip() == site_fit_markdown(fit).strip(), path
    for path, block in tables:
        assert block.strip() == (docs / path).read_text().strip(), path
