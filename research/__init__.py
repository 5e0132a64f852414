"""The research scripts: the measurements of ``docs/research/`` and of the research log.

Each module is one study with a ``main()``, run from the repository root as
``python -m research.NAME ...`` (``--help`` lists its options); the command that made each
committed result is in the module's docstring and in the topic page of ``docs/research-log.md``
that reports it. The scripts use the package's public API only and import each other as modules
(``from research import paired_runs``). Their committed results (``.json``, ``.md``) and the
calibration files they read stay in ``docs/research/`` (:data:`RESULTS_DIR`), where the docs link
them; training runs and their checkpoints go to folders outside git (``runs/``).

``tests/test_research.py`` runs every script on a tiny budget.
"""

from __future__ import annotations

from pathlib import Path

#: The repository root (the scripts run from a checkout, not from an installed package).
ROOT = Path(__file__).resolve().parents[1]
#: Where the scripts' committed results and the calibration files they read live.
RESULTS_DIR = ROOT / "docs" / "research"
#: The package's committed results (calibrations the scripts read among them).
DOCS_RESULTS = ROOT / "docs" / "results"
