"""One episode status on every plant: terminated vs truncated, incomplete runs counted and never averaged."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

from perimeter_dual.cli import EXIT_INCOMPLETE, EXIT_OK, main
from perimeter_dual.controllers import NoControl
from perimeter_dual.core import EpisodeStatus, PlantSummary, Scenario
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.runner import run_episode
from perimeter_dual.core.site import GridSite
from perimeter_dual.core.store import ResultStore
from perimeter_dual.experiments.executor import run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.tables import paired_table, tts_table

#: The macro plant cannot clear this demand within the cap: every episode is truncated.
OVERLOADED = Scenario(demand_scale=3.0, demand_duration_s=2700.0, episode_cap_s=2700.0)


def test_status_vocabulary_is_one_enum():
    assert [s.value for s in EpisodeStatus] == ["running", "completed", "truncated", "stalled", "failed"]
    assert PlantSummary(1.0, 0.5, 0.5, 1.0, 1.0, 1.0, 0, status="completed").status is EpisodeStatus.COMPLETED
    with pytest.raises(ValueError, match="status must be one of running, completed"):
        PlantSummary(1.0, 0.5, 0.5, 1.0, 1.0, 1.0, 0, status="ok")


def test_macro_truncation_at_the_cap_is_truncated_not_terminated():
    [record] = run_specs([RunSpec("macro", "npc", 1, OVERLOADED.to_dict())])
    assert record.status == "truncated" and record.trips_completed < record.trips_generated
    from perimeter_dual.rl.plants import make_macro_env

    env = make_macro_env(scenario=OVERLOADED, replication_seeds=[1])
    env.reset(seed=0)
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(np.array([1.0], dtype=np.float32))
    assert truncated and not terminated and info["status"] == "truncated"


def _records():
    def record(controller, seed, tts, status="completed"):
        return EpisodeRecord.from_json(
            {"plant": "micro", "controller": controller, "seed": seed, "tts_h": tts, "status": status}
        )

    return [
        record("npc", 1, 400.0),
        record("npc", 2, 500.0),
        record("pi", 1, 200.0),
        record("pi", 2, 9999.0, "stalled"),
        record("mpc", 1, 190.0),
        record("mpc", 2, 210.0),
    ]


def test_table_ii_marks_an_incomplete_run_as_a_lower_bound_and_does_not_average_it():
    header, rows = tts_table(_records(), "micro", ["npc", "pi", "mpc"])
    assert header[-1] == "incomplete"
    pi = next(r for r in rows if r[0] == "pi")
    assert pi[2] == ">= 9999 (stalled)" and pi[-1] == "1"
    assert pi[3] == "200 (50.0%) (1 of 2)"  # the mean of the completed seed only
    _, paired = paired_table(_records(), "micro", ["pi", "mpc"])
    assert paired == [["mpc", "1", "-10", "-5.0", "-", "1 / 0"]]  # seed 2 is not paired with a stalled PI


def test_evaluate_exit_status_says_an_episode_was_truncated(capsys):
    argv = ["evaluate", "--plant", "macro", "--controller", "npc", "--seeds", "1", "--calibration", "placeholder"]
    assert main(argv) == EXIT_OK
    assert main([*argv, "--demand-scale", "4"]) == EXIT_INCOMPLETE
    assert "truncated" in capsys.readouterr().out


@pytest.mark.micro
def test_a_stalled_sumo_episode_is_truncated_in_the_env_and_flagged_in_table_ii():
    from micro import MicroOptions, MicroPlant
    from perimeter_dual.rl.env import PerimeterEnv

    small = Scenario(
        name="micro-test",
        site=GridSite(grid_blocks=2, n_inner_od_points=10),
        demand_scale=0.05,
        episode_cap_s=3 * 3600.0,
    )
    # The first cycle has vehicles present and no arrival yet: with stall_cycles=1 SUMO stalls.
    env = PerimeterEnv(
        lambda: MicroPlant(small, options=MicroOptions(stall_cycles=1)), state="1d", replication_seeds=[1]
    )
    env.reset(seed=0)
    _, _, terminated, truncated, info = env.step(np.array([0.0], dtype=np.float32))
    env.close()
    assert truncated and not terminated and info["status"] == "stalled"
    stalled = run_episode(MicroPlant(small, options=MicroOptions(stall_cycles=1)), NoControl(), 1).record()
    complete = run_episode(MicroPlant(small), NoControl(), 2).record()
    assert stalled.status == "stalled" and complete.status == "completed"
    _, [row] = tts_table([stalled, complete], "micro", ["npc"])
    assert row[1].startswith(">= ") and row[1].endswith("(stalled)") and row[-1] == "1"
    assert row[3] == f"{complete.tts_h:.0f} (1 of 2)"


def test_ctrl_c_stops_an_mpc_run_and_stores_nothing(tmp_path, monkeypatch):
    """CasADi swallows a Ctrl-C inside IPOPT; the MPC delivers it when the solve returns."""
    import perimeter_dual.controllers.mpc

    original = perimeter_dual.controllers.mpc.MPCController.plan
    calls = []

    def plan_then_interrupt(self, observation):
        calls.append(1)
        if len(calls) == 3:  # a SIGINT from elsewhere, arriving while IPOPT runs
            threading.Timer(0.002, os.kill, (os.getpid(), signal.SIGINT)).start()
        return original(self, observation)

    monkeypatch.setattr(perimeter_dual.controllers.mpc.MPCController, "plan", plan_then_interrupt)
    store = ResultStore(tmp_path)
    spec = RunSpec("macro", "mpc", 1, Scenario().to_dict(), controller_options={"horizon_cycles": 40})
    with pytest.raises(KeyboardInterrupt):
        run_specs([spec], store=store)
    assert store.keys() == [] and len(calls) < 10
