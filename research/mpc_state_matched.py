"""Issue 15's MPC target on the uniform scenario: is the MPC on a model matched to SUMO's states no worse than PI?

On SUMO seeds 1-10 at the default demand (0.8) and at the study's (1.0), each paired by seed
against PI (the shipped calibration's set-point and gains):

- ``mpc``: the aggregate MPC (horizon 20) on the shipped calibration's model;
- ``mpc-sls``: the same MPC on the "sumo-like-states" candidate of ``calibration_structures.py``
  (``cal-sumo-like-states.json``: its PI peaks within 10 % of SUMO's, its TTS 16-24 % low);
- ``mpc-gates-sls``: the per-gate MPC on that model (on the skewed scenario it is 5.9 % below PI,
  ``per_gate_state_matched.md``);
- ``mpc-sls-hysteresis``: the aggregate MPC on that model with an unloading branch
  (``cal-sumo-like-states+hysteresis.json``), the peak of N it has observed held over its horizon.

Run from the repository root; pass a store that holds PI's SUMO episodes (the per-gate benchmark's
or ``pi_residual.py``'s) so that they are read, not rerun::

    python -m research.mpc_state_matched --store STORE --out docs/research/mpc_state_matched

It writes ``OUT.json`` and ``OUT.md`` atomically; the episodes resume from the store.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from perimeter_dual.core import DEFAULT_SCENARIO, Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_bytes, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.tables import paired_table, to_markdown
from research import RESULTS_DIR, paired_runs
from research.paired_runs import Runs

CALIBRATION = str(RESULTS_DIR / "cal-sumo-like-states.json")
#: The same model with an unloading branch (``calibration_structures.py``: 5 of 8 held-out targets met).
HYSTERESIS = str(RESULTS_DIR / "cal-sumo-like-states+hysteresis.json")
MPC = {"horizon_cycles": 20}
RUNS: Runs = {
    "pi": ("pi", None, {}),
    "mpc": ("mpc", None, MPC),
    "mpc-sls": ("mpc", CALIBRATION, MPC),
    "mpc-gates-sls": ("mpc-gates", CALIBRATION, MPC),
    "mpc-sls-hysteresis": ("mpc", HYSTERESIS, MPC),
}
DEMANDS = (0.8, 1.0)


def by_demand(
    store: ResultStore,
    demands: tuple[float, ...] = DEMANDS,
    *,
    scenario: Scenario = DEFAULT_SCENARIO,
    seeds: tuple[int, ...] = paired_runs.SEEDS,
) -> tuple[dict[str, Any], str]:
    """Every run of :data:`RUNS` on SUMO ``seeds`` at each of ``demands`` (``scenario`` at that
    demand scale), paired against PI: the record and its tables (markdown)."""
    out: dict[str, Any] = {"calibrations": [CALIBRATION, HYSTERESIS], "versions": versions()}
    markdown = []
    for demand in demands:
        at_demand = scenario.replace(demand_scale=demand).to_dict()
        records = paired_runs.labelled_records("micro", at_demand, RUNS, store, seeds)
        out[f"demand {demand:g}"] = paired_runs.paired_section(records, list(RUNS))
        title = (
            f"Against PI, micro plant (SUMO), uniform scenario, demand {demand:g}, seeds {paired_runs.seed_text(seeds)}"
        )
        markdown.append(to_markdown(paired_table(records, "micro", list(RUNS)), title))
    return out, "\n".join(markdown)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True, help="a store with PI's SUMO episodes (or a new folder)")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    parser.add_argument("--demand", type=float, action="append", help="only these demand scales (default 0.8, 1.0)")
    args = parser.parse_args(argv)
    out, markdown = by_demand(ResultStore(args.store), tuple(args.demand or DEMANDS))
    atomic_write_json(args.out.with_suffix(".json"), out)
    atomic_write_bytes(args.out.with_suffix(".md"), markdown.encode())


if __name__ == "__main__":
    main()
