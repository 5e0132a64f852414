from __future__ import annotations

import numpy as np
import pytest

from perimeter_dual.controllers import FixedRate, NoControl, PIController, PIGains, pi_gains_from_mfd
from perimeter_dual.core import Observation, PlantSummary, Scenario
from perimeter_dual.core.runner import run_episode


class IntegratorRegion:
    """A toy plant with a known answer: N(k+1) = N(k) + T/3600 (q_in - d), d a constant outflow.

    A PI loop on it must settle at its set-point whenever the set-point is reachable.
    """

    fidelity = "toy"

    def __init__(self, scenario: Scenario, outflow_veh_h: float, n0: float):
        self.scenario, self.outflow_veh_h, self.n0 = scenario, outflow_veh_h, n0

    def _obs(self) -> Observation:
        m = self.scenario.site.n_feeders
        return Observation(self.t, self.n, self.n / 20.4, 0.0, np.zeros(m), 0.0, 0.0, np.zeros(4), 0.0, 0.0, False)

    def reset(self, seed: int) -> Observation:
        self.t, self.n = 0.0, self.n0
        return self._obs()

    def step(self, rate):
        q_in = float(np.sum(rate))
        self.n = max(self.n + self.scenario.control_cycle_s / 3600.0 * (q_in - self.outflow_veh_h), 0.0)
        self.t += self.scenario.control_cycle_s
        return self._obs()

    def summary(self) -> PlantSummary:
        return PlantSummary(0.0, 0.0, 0.0, 0.0, 0.0, self.t, 0)

    def close(self) -> None:
        pass


def test_pi_reaches_its_setpoint_on_an_integrator():
    s = Scenario(episode_cap_s=40 * 3600.0)
    gains = pi_gains_from_mfd(1000.0, s.control_cycle_s)
    result = run_episode(IntegratorRegion(s, outflow_veh_h=3000.0, n0=2500.0), PIController(gains), 0)
    n = np.asarray(result.series.accumulation_veh)
    assert abs(n[-50:] - 1000.0).max() < 1.0
    # at equilibrium the commanded inflow equals the outflow
    assert np.mean(result.series.metering_rate_veh_h[-10:]) * s.site.n_feeders == pytest.approx(3000.0, rel=1e-3)


def test_pi_antiwindup_recovers_quickly_from_saturation():
    s = Scenario(episode_cap_s=20 * 3600.0)
    gains = PIGains(kp_per_h=13.5, ki_per_h=1.5, setpoint_veh=1000.0)
    # outflow above the max inflow: the rate saturates at max for a long time...
    plant = IntegratorRegion(s, outflow_veh_h=8000.0, n0=5000.0)
    ctl = PIController(gains)
    ctl.reset(s)
    obs = plant.reset(0)
    for _ in range(40):
        rate = ctl.act(obs)
        assert np.all(rate <= s.max_rate_veh_h) and np.all(rate >= s.min_rate_veh_h)
        obs = plant.step(rate)
    # ...then the outflow drops: without windup the rate leaves the bound within a few cycles
    plant.outflow_veh_h = 2000.0
    left = None
    for k in range(30):
        rate = ctl.act(obs)
        if left is None and rate[0] < s.max_rate_veh_h:
            left = k
        obs = plant.step(rate)
    assert left is not None and left <= 3


def test_pi_works_elementwise_on_a_batch():
    s = Scenario()
    ctl = PIController(PIGains(13.5, 1.5, 1000.0))
    ctl.reset(s)
    obs = Observation(
        0.0,
        np.array([500.0, 3000.0]),
        np.zeros(2),
        np.zeros(2),
        np.zeros((2, 24)),
        np.zeros(2),
        np.zeros(2),
        np.zeros((2, 4)),
        np.zeros(2),
        np.zeros(2),
        np.zeros(2, bool),
    )
    first = ctl.act(obs)
    assert first.shape == (2, 24)
    second = ctl.act(obs)
    assert second[0, 0] > second[1, 0]


def test_gains_from_mfd_and_their_validation():
    g = pi_gains_from_mfd(1200.0, 96.0)
    assert g.setpoint_veh == 1200.0
    assert g.kp_per_h == pytest.approx(13.5)
    assert g.ki_per_h == pytest.approx(1.5)
    with pytest.raises(ValueError, match="closed_loop_pole"):
        pi_gains_from_mfd(1200.0, 96.0, closed_loop_pole=1.5)
    with pytest.raises(ValueError, match="setpoint_veh"):
        PIGains(1.0, 1.0, 0.0)


def test_fixed_and_no_control():
    s = Scenario()
    with pytest.raises(ValueError, match="rate_veh_h"):
        FixedRate(float("nan"))
    f = FixedRate(400.0)
    with pytest.raises(ValueError, match=r"\[50.0, 300.0\]"):
        f.reset(s)
    n = NoControl()
    n.reset(s)
    assert n.act(None) is None  # type: ignore[arg-type]
