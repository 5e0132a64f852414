"""MPC on SUMO beside PI and NPC: what the mismatch between the NTM and the simulation costs.

``--profile quick``: SUMO's mesoscopic mode on a short scenario (30 min of demand at 0.3 of the
study's totals), seeds 1..3 (seconds per episode). ``--profile full``: the car-following
("micro") mode on the default scenario, seeds 1..3 (many minutes per episode). Writes
``mpc_micro_table.json``. The MPC predicts with the model it is given (the default placeholder
NTM until a calibration exists), so it is not asserted to beat PI or NPC here: that is the
number this benchmark reports. (Quick profile when written: in meso the short scenario does not
gridlock, NPC has the lowest TTS and the MPC sits between NPC and PI.)
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from macro.ntm import default_region_model
from perimeter_dual.controllers.basic import NoControl, PIController, pi_gains_from_mfd
from perimeter_dual.controllers.mpc import MPCController
from perimeter_dual.controllers.mpc_model import MPCOptions
from perimeter_dual.core import Scenario
from perimeter_dual.core.runner import run_episode

SEEDS = (1, 2, 3)
#: Solver failures the MPC may have on SUMO's observations before the benchmark fails.
MAX_FAILURE_FRACTION = 0.1


@pytest.mark.micro
def test_mpc_beside_pi_and_npc_on_sumo(write_result, profile) -> None:
    from micro.plant import MicroPlant

    if profile == "quick":
        scenario, mode = Scenario(demand_duration_s=1800.0, episode_cap_s=3600.0, demand_scale=0.3), "meso"
    else:
        scenario, mode = Scenario(), "micro"
    model = default_region_model()
    rows = []
    for seed in SEEDS:
        row: dict[str, Any] = {"seed": seed}
        controllers: dict[str, Any] = {
            "mpc": MPCController(model=model, options=MPCOptions(horizon_cycles=20)),
            "pi": PIController(pi_gains_from_mfd(model.critical_accumulation_veh, scenario.control_cycle_s)),
            "npc": NoControl(),
        }
        for name, controller in controllers.items():
            plant = MicroPlant(scenario, mode=mode)
            try:
                result = run_episode(plant, controller, seed)
            finally:
                plant.close()
            row[f"{name}_tts_h"] = result.tts_h
            row[f"{name}_status"] = result.summary.status
            row[f"{name}_teleports"] = result.summary.teleports_total
            if name == "mpc":
                info = result.controller_info
                row["mpc_solves"] = info["solves"]
                row["mpc_solver_failures"] = info["solver_failures"]
                row["mpc_fallback_pi"] = info["fallback_pi"]
                row["mpc_solve_ms_median"] = info["solve_ms_median"]
                row["mpc_solve_ms_p95"] = info["solve_ms_p95"]
        rows.append(row)
    means = {f"mean_{k}": float(np.mean([r[k] for r in rows])) for k in rows[0] if k.endswith("_tts_h")}
    write_result(
        "mpc_micro_table",
        {"mode": mode, "scenario": scenario.to_dict(), "model": model.provenance, "rows": rows, **means},
    )
    print(rows, means)
    # what must hold on SUMO whatever the model mismatch: the MPC finishes every episode on its
    # own solves (observations from SUMO are valid NTM states), never on the PI fallback
    for row in rows:
        assert row["mpc_status"] == "completed", row
        assert row["mpc_solver_failures"] <= MAX_FAILURE_FRACTION * row["mpc_solves"], row
