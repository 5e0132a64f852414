"""The multi-region macro model (issue 35): one transition whose one-region case is the
single-region NTM to the last bit, vehicles conserved per region, its checks on bad input, the
CasADi transition equal to numpy's, and the 2013 two-region known answer."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from macro.ntm import Hysteresis, StackedRegionModel, default_region_model, ntm_substep
from macro.ops import casadi_ops
from macro.regions import RegionNetwork, regions_substep
from macro.regions_2013 import two_region_2013_plant
from macro.regions_plant import RegionDemand, RegionsPlant
from perimeter_dual.controllers.regions import GreedyRegions, NoControlRegions, RegionsPI, run_regions_episode
from perimeter_dual.controllers.regions_mpc import RegionsMPC, RegionsMPCOptions
from perimeter_dual.core.checker import PlantContractError
from perimeter_dual.core.regions_checker import check_regions_plant

_FIELDS = (
    ("accumulation_veh", lambda s: s.accumulation_veh[0][0]),
    ("feeder_queue_veh", lambda s: s.gate_queue_veh[0][0]),
    ("inner_backlog_veh", lambda s: s.inner_backlog_veh[0][0]),
    ("completed_veh", lambda s: s.completed_veh[0]),
    ("trip_completion_veh_h", lambda s: s.trip_completion_veh_h[0]),
    ("vehicle_hours_inside", lambda s: s.vehicle_hours_inside),
    ("vehicle_hours_outside", lambda s: s.vehicle_hours_outside),
    ("peak_accumulation_veh", lambda s: s.peak_accumulation_veh[0]),
)


def _one_region_inputs(rng, batch=256, gates=8):
    return dict(
        n=rng.uniform(0, 6000, batch),
        q=rng.uniform(0, 60, (batch, gates)) * (rng.random((batch, gates)) < 0.7),
        b=rng.uniform(0, 40, batch) * (rng.random(batch) < 0.7),
        e=rng.uniform(0, 30, batch),
        a=rng.uniform(0, 6, (batch, gates)),
        r=rng.uniform(100, 900, (batch, gates)),
        cf=rng.uniform(0.7, 1.3, batch),
        peak=rng.uniform(0, 7000, batch),
    )


@pytest.mark.parametrize("stacked", [False, True])
def test_one_region_is_the_single_region_ntm_to_the_last_bit(stacked):
    base = default_region_model()
    model = replace(
        base,
        hysteresis=Hysteresis(0.1, 0.3, 1500.0, 3000.0),
        inner_receiving_onset_veh=2000.0,
        inner_jam_accumulation_veh=4500.0,
    )
    x = _one_region_inputs(np.random.default_rng(7))
    step_model = StackedRegionModel([model, base] * 128) if stacked else model
    network = RegionNetwork((model,), ("region",), (), (), ((0,),), gate_regions=(0,) * 8)
    single = ntm_substep(
        x["n"],
        x["q"],
        x["b"],
        x["e"],
        x["a"],
        x["r"],
        12.0,
        step_model,
        completion_factor=x["cf"],
        peak_accumulation_veh=np.maximum(x["peak"], 0),
    )
    multi = regions_substep(
        [[x["n"]]],
        [[x["q"]]],
        [[x["b"]]],
        [[x["e"]]],
        [[x["a"]]],
        [x["r"]],
        [],
        12.0,
        network,
        models=[step_model],
        completion_factor=[x["cf"]],
        peak_accumulation_veh=[np.maximum(x["peak"], 0)],
    )
    for name, pick in _FIELDS:
        assert np.array_equal(getattr(single, name), pick(multi)), name
    assert np.array_equal(single.inflow_veh, multi.gate_inflow_veh[0])


def _three_regions(noise=0.2):
    """A line of three regions (0 - 1 - 2) with outer gates on 0 and 2 and demand to every region."""
    base = default_region_model()
    small = replace(base, jam_accumulation_veh=2700.0, receiving_onset_veh=1200.0, mfd=base.mfd.completion_scaled(0.5))
    network = RegionNetwork(
        regions=(base, small, base),
        names=("west", "centre", "east"),
        boundaries=((0, 1), (1, 0), (1, 2), (2, 1)),
        boundary_capacity_veh_h=(3000.0, 3000.0, 3000.0, 3000.0),
        next_region=((0, 1, 1), (0, 1, 2), (1, 1, 2)),
        gate_regions=(0, 0, 2, 2),
    )
    t = np.array([0.0, 1800.0, 3600.0, 5400.0])
    peak = np.array([0.3, 1.0, 1.0, 0.0])[:, None, None]
    inner = peak * np.array([[2000.0, 1500.0, 500.0], [800.0, 1000.0, 800.0], [500.0, 1500.0, 2000.0]])
    gate = peak * np.array([[200.0, 300.0, 100.0], [200.0, 300.0, 100.0], [100.0, 300.0, 200.0], [100.0, 300.0, 200.0]])
    return RegionsPlant(
        network,
        RegionDemand(t, inner, gate, noise_sigma=noise),
        cycle_s=60.0,
        substep_s=12.0,
        max_duration_s=5 * 3600.0,
        u_bounds=(0.1, 1.0),
    )


@pytest.mark.parametrize("controller", [NoControlRegions(), GreedyRegions(), RegionsPI()], ids=lambda c: c.name)
def test_vehicles_are_conserved_in_every_region_at_every_cycle(controller):
    def act(observation, cycle):
        if cycle == 0:
            controller.reset(plant_for_act[0])
        return controller.act(observation)

    plant_for_act = [None]

    def make():
        plant_for_act[0] = _three_regions()
        return plant_for_act[0]

    check_regions_plant(make, act)


def _broken_three_regions(after_step):
    """The three regions' plant with ``after_step(plant)`` applied after every step."""

    class Broken(RegionsPlant):
        def step(self, *args):
            obs = super().step(*args)
            after_step(self)
            return obs

    plant = _three_regions()
    return Broken(plant.network, plant.demand, cycle_s=60.0, substep_s=12.0, u_bounds=(0.1, 1.0))


def test_the_checker_catches_a_lost_vehicle():
    def leak(plant):
        plant.n[:, 1, 1] *= 0.999  # vehicles vanish from the centre

    leaky = _broken_three_regions(leak)
    with pytest.raises(PlantContractError, match="not conserved"):
        check_regions_plant(lambda: leaky, lambda obs, c: (None, None))


def test_a_transfer_waits_for_room_in_the_receiving_region():
    plant = _three_regions(noise=0.0)
    plant.initial_accumulation_veh = np.array([[100.0, 3000.0, 0.0], [0.0, 2600.0, 0.0], [0.0, 0.0, 0.0]])
    obs = plant.reset([1])
    obs = plant.step(None, None)
    # the centre sits past its onset (1,200) near jam (2,700): the west boundary passes little
    assert obs.transfer_veh[0, 0] < 0.2 * 3000.0 / 60.0
    assert obs.region_accumulation_veh[0, 1] <= 2700.0 + 1e-6


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(boundaries=((0, 1), (0, 1))), "listed twice"),
        (dict(boundaries=((0, 0), (1, 0))), "two different regions"),
        (dict(next_region=((0, 0), (0, 1))), "next_region\\[0\\]\\[1\\] = 0"),
        (dict(boundary_capacity_veh_h=(1.0,)), "one per boundary"),
        (dict(boundary_capacity_veh_h=(1.0, float("nan"))), "finite number > 0"),
        (dict(names=("a", "a")), "distinct names"),
        (dict(gate_regions=(2,)), "no region"),
        (dict(next_region=((1, 1), (0, 1))), "must be 0"),
    ],
)
def test_a_bad_region_network_is_refused_in_one_line(change, message):
    m = default_region_model()
    args = dict(
        regions=(m, m),
        names=("a", "b"),
        boundaries=((0, 1), (1, 0)),
        boundary_capacity_veh_h=(1.0, 1.0),
        next_region=((0, 1), (0, 1)),
    )
    with pytest.raises(ValueError, match=message):
        RegionNetwork(**{**args, **change})


def test_a_route_that_loops_is_refused():
    m = default_region_model()
    with pytest.raises(ValueError, match="loops"):
        RegionNetwork(
            (m, m, m), ("a", "b", "c"), ((0, 1), (1, 0), (1, 2), (2, 1)), (1.0,) * 4, ((0, 1, 1), (0, 1, 0), (1, 1, 2))
        )


@pytest.mark.parametrize(
    ("times", "message"),
    [([0.0, 0.0], "increasing"), ([1.0, 2.0], "from 0"), ([0.0, float("inf")], "finite")],
)
def test_a_bad_demand_is_refused(times, message):
    with pytest.raises(ValueError, match=message):
        RegionDemand(np.array(times), np.zeros((2, 1, 1)), np.zeros((2, 0, 1)))


def test_casadi_transition_is_the_numpy_transition():
    ca = pytest.importorskip("casadi")
    plant = _three_regions(noise=0.0)
    net, k = plant.network, 3
    rng = np.random.default_rng(3)
    n = rng.uniform(50, 1500, (k, k))
    backlog = rng.uniform(0, 20, (k, k))
    endo = rng.uniform(0, 5, (k, k))
    queue = [[rng.uniform(0, 30, len(net.gates_of(i))) for _ in range(k)] for i in range(k)]
    exo = [[rng.uniform(0, 3, len(net.gates_of(i))) for _ in range(k)] for i in range(k)]
    rates = [rng.uniform(100, 800, len(net.gates_of(i))) if net.gates_of(i) else None for i in range(k)]
    u = list(rng.uniform(0.2, 1.0, 4))

    def lists(a):
        return [[a[i, j] for j in range(k)] for i in range(k)]

    def gate_lists(x):
        return [[x[i][j] for j in range(k)] if net.gates_of(i) else [] for i in range(k)]

    exact = regions_substep(
        lists(n), gate_lists(queue), lists(backlog), lists(endo), gate_lists(exo), rates, u, 12.0, net
    )
    smooth = regions_substep(
        lists(n),
        [[ca.DM(q) for q in row] if net.gates_of(i) else [] for i, row in enumerate(queue)],
        lists(backlog),
        lists(endo),
        [[ca.DM(q) for q in row] if net.gates_of(i) else [] for i, row in enumerate(exo)],
        [None if r is None else ca.DM(r) for r in rates],
        u,
        12.0,
        net,
        ops=casadi_ops(1e-6),
    )
    for i in range(k):
        for j in range(k):
            assert float(smooth.accumulation_veh[i][j]) == pytest.approx(exact.accumulation_veh[i][j], abs=1e-4)
    assert float(smooth.vehicle_hours_inside) == pytest.approx(exact.vehicle_hours_inside, rel=1e-7)


def test_the_2013_known_answer_mpc_below_greedy_below_no_control():
    """Geroliminis, Haddad and Ramezani (2013): the MPC (their objective, trip completions) ends
    with less TTS than their greedy feedback, which ends with less than no control (region 1
    gridlocks without control: it ends the episode cap still jammed)."""
    npc = run_regions_episode(two_region_2013_plant(), NoControlRegions(), [1])[0]
    greedy = run_regions_episode(two_region_2013_plant(), GreedyRegions(), [1])[0]
    mpc_controller = RegionsMPC(RegionsMPCOptions(objective="completions"))
    mpc = run_regions_episode(two_region_2013_plant(), mpc_controller, [1])[0]
    assert mpc.status.is_complete and greedy.status.is_complete
    assert not npc.status.is_complete  # gridlock: still jammed at the cap
    assert mpc.tts_h < 0.95 * greedy.tts_h
    assert greedy.tts_h < 0.5 * npc.tts_h
    assert mpc_controller.failures == 0
    assert np.median(mpc_controller.solve_times_s) < 0.5


def test_the_known_answer_command_writes_its_table_json_and_figure(tmp_path, capsys):
    from perimeter_dual.cli import main

    out = tmp_path / "ka"
    assert (
        main(["regions", "known-answer", "--out", str(out), "--seeds", "1", "2", "--controllers", "npc", "greedy"]) == 0
    )
    assert {p.name for p in out.iterdir()} == {"known_answer.json", "known_answer.md", "accumulation.png"}
    printed = capsys.readouterr().out
    assert "| greedy |" in printed and "greedy - npc" in printed
    assert main(["regions", "known-answer", "--out", str(out), "--seeds", "1", "1"]) == 2


def test_a_gate_that_lets_everything_through_never_leaves_a_negative_queue():
    """Split by destination in floating point, a gate's inflow could pass a hair more than waits
    for one destination; the negative remainder then doubled every sub-step (the study grid's
    greedy run reached -2e48 veh at a gate)."""
    plant = _three_regions(noise=0.0)
    net = plant.network
    rng = np.random.default_rng(11)
    batch = 20000
    queue = [
        [rng.uniform(0, 3, (batch, len(net.gates_of(i)))) for _ in range(3)] if net.gates_of(i) else []
        for i in range(3)
    ]
    zero = [[np.zeros(batch) for _ in range(3)] for _ in range(3)]
    arrivals = [[np.zeros_like(q) for q in row] for row in queue]
    rates = [np.full((batch, len(net.gates_of(i))), 1e9) if net.gates_of(i) else None for i in range(3)]
    step = regions_substep(zero, queue, zero, zero, arrivals, rates, [np.ones(batch)] * 4, 12.0, net)
    for row in step.gate_queue_veh:
        for q in row:
            assert np.all(q >= 0.0)


def test_every_vehicle_from_outside_reaches_a_gate_and_the_gates_waiting_is_the_plants():
    """With no demand inside the regions, every trip generated reached an outer gate; the gates'
    waiting of the interface figures is the plant's time at the gates (cycle-end queues against
    its sub-steps), and a held boundary shows its u."""
    from perimeter_dual.experiments.regions_interfaces import InterfaceLog, gate_fairness

    base = _three_regions(noise=0.0)
    demand = RegionDemand(base.demand.times_s, 0.0 * base.demand.inner_veh_h, 3.0 * base.demand.gate_veh_h)
    plant = RegionsPlant(base.network, demand, cycle_s=60.0, substep_s=12.0, max_duration_s=5 * 3600.0)
    log = InterfaceLog(plant.u_bounds)
    observations = []

    def observe(obs):
        observations.append(obs)
        log.observe(obs)

    class HalfOnTheFirstBoundary:
        def reset(self, plant):
            pass

        def act(self, observation):
            return None, [0.5, 1.0, 1.0, 1.0]

    (summary,) = run_regions_episode(plant, HalfOnTheFirstBoundary(), [1], observe=observe, acted=log.act)
    assert summary.status.value == "completed"
    final = observations[-1]
    assert final.gate_arrived_veh.sum() == pytest.approx(summary.trips_generated, rel=1e-9)
    assert np.isnan(final.boundary_queue_veh).all()
    (figures,) = log.episodes()
    gates = figures["gates"]
    assert sum(gates["waiting_veh_h"]) == pytest.approx(summary.tts_outside_h, rel=0.02)
    assert sum(gates["arrived_veh"]) == pytest.approx(summary.trips_generated, rel=1e-9)
    assert figures["gate_delay_min"] == pytest.approx(60 * summary.tts_outside_h / summary.trips_generated, rel=0.02)
    gini, jain = gate_fairness(figures)
    assert 0.0 <= gini <= 1.0 and 0.25 <= jain <= 1.0
    assert figures["boundaries"]["waiting_veh_h"] == [None] * 4
    assert figures["boundaries"]["mean_u"] == pytest.approx([0.5, 1.0, 1.0, 1.0])
    assert sum(figures["boundaries"]["moved_veh"]) == pytest.approx(
        float(sum(o.transfer_veh.sum() for o in observations))
    )


def test_the_checker_catches_a_gate_that_forgets_who_reached_it():
    def forget(plant):
        plant.gate_arrived[:] = 0.0

    forgetful = _broken_three_regions(forget)
    with pytest.raises(PlantContractError, match="reached an outer gate went down"):
        check_regions_plant(lambda: forgetful, lambda obs, c: (None, None))


def test_gates_that_hold_no_one_wait_alike():
    """A float's residue in a queue (1e-12 veh) is no delay: Gini 0 and Jain 1, not the indices
    of noise."""
    from types import SimpleNamespace

    from perimeter_dual.experiments.regions_interfaces import InterfaceLog, gate_fairness

    def obs(t, queue):
        return SimpleNamespace(
            time_s=t, gate_queue_veh=np.array([queue]), boundary_queue_veh=np.array([[np.nan]]),
            transfer_veh=np.array([[1.0]]), gate_arrived_veh=np.array([[10.0, 20.0, 30.0]]), done=np.array([False]),
            region_accumulation_veh=np.array([[0.0]]),
        )  # fmt: skip

    log = InterfaceLog((0.0, 1.0))
    log.observe(obs(0.0, [0.0, 0.0, 0.0]))
    log.act(None, None)
    log.observe(obs(60.0, [1e-12, 3e-12, 0.0]))
    (figures,) = log.episodes()
    assert gate_fairness(figures) == (0.0, 1.0)
    assert figures["boundaries"]["mean_u"] == [1.0] and figures["boundaries"]["waiting_veh_h"] == [None]
