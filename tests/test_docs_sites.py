"""The committed imported site (docs/results/sites/ingolstadt21-central) loads on any machine with
the sumo-rl wheel (its files are found by their path in the wheel and their hashes hold), and its
MFD tables are what `network mfd` writes from its committed runs (no number typed by hand)."""

from __future__ import annotations

import json
from pathlib import Path

from calibration.site_mfd import SiteMFD, mfd_markdown
from micro.site_loading import LoadingRun
from perimeter_dual.core.imported_site import load_site

SITE = Path(__file__).resolve().parents[1] / "docs" / "results" / "sites" / "ingolstadt21-central"


def test_the_committed_site_loads_and_its_tables_are_its_runs() -> None:
    site = load_site(SITE)
    assert site.name == "ingolstadt21" and site.n_feeders == 20
    doc = json.loads((SITE / "mfd" / "mfd.json").read_text())
    assert doc["site"]["fingerprint"] == site.fingerprint()
    mfd = SiteMFD(site=site, runs=tuple(LoadingRun(**r) for r in doc["runs"]), summary=doc["summary"])
    assert (SITE / "mfd" / "mfd.md").read_text() == mfd_markdown(mfd)
    assert doc["summary"]["congested_branch"] is True
