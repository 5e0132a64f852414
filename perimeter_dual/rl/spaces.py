"""State designs, their scaling to [0, 1], the action mapping and the reward scale.

Written once for the gymnasium env, the batched VecEnv and the :class:`PPOController`, so a
policy sees the same numbers in training and in evaluation, on either plant.

State designs (Li et al., ITSC 2023, Eqs. 4-6):

- ``"1d"``: [D_p]
- ``"2d"``: [D_p, D_f]
- ``"6d"``: [D_p, D_f, n12, n22, n21, n11]

Scales (every feature divided by its scale, then clipped to [0, 1]):

- D_p [veh/km] by the jam density of an inner link, ``lanes_per_link * 1000 / 7.5`` veh/km
  (one vehicle per 7.5 m of lane): 266.7 veh/km for the study's two-lane links.
- D_f [veh/km] (feeder links incl. the virtual queue) by every exogenous trip queued at once,
  ``total_exogenous_trips / feeder_link_length_km``: 1,470 veh/km for the study. It is a hard
  bound, so D_f never saturates; VecNormalize restores the resolution.
- n_ij [veh per cycle] by the largest n_ij of the demand profile
  (:meth:`~perimeter_dual.core.demand.DemandProfile.peak_future_demand`); classes with no
  demand (n11, n21 in the study) are 0.
- Reward: trips completed in the cycle [veh] divided by the peak demand of one cycle over all
  OD classes (631 veh for the study; the region completes at most about 373 per cycle), clipped
  to [0, 1].

Action: one number a in [-1, 1] for every meter, mapped linearly to
[min_rate_veh_h, max_rate_veh_h] (a Gaussian policy is unbounded: the mapping clips first).

Critic-only features (:data:`CRITIC_FEATURES`, training only): the state design leaves the
region partly observed (the inner trips waiting to be inserted, which decide how much room the
feeders get, and the time, which the future demand gives only per demand interval). A critic
that sees only the state learns a value blurred over those, and its advantages mislead the
actor. In training the critic also sees the time since the start of the episode (by the
episode cap), the inner backlog (trips generated and not yet finished, inside or queued at a
meter: :attr:`~perimeter_dual.core.types.Observation.inner_backlog_veh`, by all trips) and the total meter queue (by the
exogenous trips); the actor never does (see :mod:`perimeter_dual.rl.policy`), so a trained
policy acts on the state design alone, on either plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perimeter_dual.core.demand import OD_CLASSES, DemandProfile
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.types import Observation

__all__ = [
    "CRITIC_FEATURES",
    "JAM_SPACING_M",
    "STATE_DESIGNS",
    "ObservationScales",
    "action_to_rate",
    "action_to_rate_veh_h",
    "critic_features",
    "policy_input",
    "rate_to_action",
    "reward_from_completed",
    "state_dimension",
    "state_vector",
]

#: Lane length one stopped vehicle occupies [m] (jam density = 1000 / 7.5 veh/km per lane).
JAM_SPACING_M = 7.5
STATE_DESIGNS: tuple[str, ...] = ("1d", "2d", "6d")
#: What the critic sees besides the state in training (see the module docstring).
CRITIC_FEATURES: tuple[str, ...] = ("time", "inner_backlog", "feeder_queue")
#: Where n12, n22, n21, n11 sit in the OD_CLASSES order of Observation.future_demand_veh.
_FUTURE_DEMAND_ORDER = tuple(OD_CLASSES.index(code) for code in ("12", "22", "21", "11"))


def state_dimension(design: str) -> int:
    """Number of state variables of a design ("1d" -> 1, "2d" -> 2, "6d" -> 6)."""
    if design not in STATE_DESIGNS:
        raise ValueError(f"state design must be one of {STATE_DESIGNS}; got {design!r}")
    return int(design[0])


@dataclass(frozen=True)
class ObservationScales:
    """What each state variable and the reward are divided by (see the module docstring).

    ``inner_density_veh_km``: scale of D_p [veh/km]. ``feeder_density_veh_km``: scale of D_f
    [veh/km]. ``future_demand_veh``: scale of n_ij per OD class in OD_CLASSES order [veh per
    cycle], 0 for a class without demand. ``reward_veh``: trips per cycle that give reward 1.
    """

    inner_density_veh_km: float
    feeder_density_veh_km: float
    future_demand_veh: tuple[float, float, float, float]
    reward_veh: float

    def __post_init__(self) -> None:
        for name in ("inner_density_veh_km", "feeder_density_veh_km", "reward_veh"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ObservationScales.{name} must be a finite number > 0; got {value!r}")
        if len(self.future_demand_veh) != len(OD_CLASSES) or not all(
            np.isfinite(v) and v >= 0 for v in self.future_demand_veh
        ):
            raise ValueError(
                f"ObservationScales.future_demand_veh must be {len(OD_CLASSES)} finite numbers >= 0; "
                f"got {self.future_demand_veh!r}"
            )

    @classmethod
    def for_scenario(cls, scenario: Scenario) -> ObservationScales:
        peak = DemandProfile(scenario).peak_future_demand()
        return cls(
            inner_density_veh_km=scenario.lanes_per_link * 1000.0 / JAM_SPACING_M,
            feeder_density_veh_km=scenario.total_exogenous_trips / scenario.feeder_link_length_km,
            future_demand_veh=(float(peak[0]), float(peak[1]), float(peak[2]), float(peak[3])),
            reward_veh=float(peak.sum()),
        )

    def to_dict(self) -> dict[str, float | list[float]]:
        return {
            "inner_density_veh_km": self.inner_density_veh_km,
            "feeder_density_veh_km": self.feeder_density_veh_km,
            "future_demand_veh": list(self.future_demand_veh),
            "reward_veh": self.reward_veh,
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> ObservationScales:
        expected = {"inner_density_veh_km", "feeder_density_veh_km", "future_demand_veh", "reward_veh"}
        if set(data) != expected:
            raise ValueError(f"observation scales need exactly the fields {sorted(expected)}; got {sorted(data)}")
        fd = [float(v) for v in data["future_demand_veh"]]  # type: ignore[attr-defined]
        if len(fd) != len(OD_CLASSES):
            raise ValueError(f"future_demand_veh must have {len(OD_CLASSES)} entries; got {len(fd)}")
        return cls(
            inner_density_veh_km=float(data["inner_density_veh_km"]),  # type: ignore[arg-type]
            feeder_density_veh_km=float(data["feeder_density_veh_km"]),  # type: ignore[arg-type]
            future_demand_veh=(fd[0], fd[1], fd[2], fd[3]),
            reward_veh=float(data["reward_veh"]),  # type: ignore[arg-type]
        )


def state_vector(observation: Observation, design: str, scales: ObservationScales) -> np.ndarray:
    """The scaled state of one observation (shape (d,)) or of a batch (shape (B, d)), float32 in [0, 1]."""
    d = state_dimension(design)
    inner = np.asarray(observation.inner_density_veh_km, dtype=float) / scales.inner_density_veh_km
    columns = [inner]
    if d >= 2:
        columns.append(np.asarray(observation.feeder_density_veh_km, dtype=float) / scales.feeder_density_veh_km)
    if d == 6:
        demand = np.asarray(observation.future_demand_veh, dtype=float)
        scale = np.asarray(scales.future_demand_veh, dtype=float)
        scaled = np.divide(demand, scale, out=np.zeros_like(demand), where=scale > 0)
        columns.extend(scaled[..., j] for j in _FUTURE_DEMAND_ORDER)
    return np.clip(np.stack(columns, axis=-1), 0.0, 1.0).astype(np.float32)


def critic_features(observation: Observation, scenario: Scenario) -> np.ndarray:
    """The critic-only features of one observation (shape (3,)) or a batch ((B, 3)), float32 in [0, 1]:
    time / episode cap, inner backlog / all trips, total meter queue / exogenous trips."""
    queue = np.asarray(observation.feeder_queue_veh, dtype=float).sum(axis=-1)
    time = np.broadcast_to(np.asarray(observation.time_s, dtype=float) / scenario.episode_cap_s, queue.shape)
    columns = [
        time,
        np.asarray(observation.inner_backlog_veh) / max(scenario.total_trips, 1.0),
        queue / max(scenario.total_exogenous_trips, 1.0),
    ]
    return np.clip(np.stack(columns, axis=-1), 0.0, 1.0).astype(np.float32)


def policy_input(
    observation: Observation,
    design: str,
    scales: ObservationScales,
    scenario: Scenario,
    *,
    critic_state: bool,
) -> np.ndarray:
    """What the policy network is fed: the state, followed by the critic-only features when ``critic_state``."""
    state = state_vector(observation, design, scales)
    if not critic_state:
        return state
    return np.concatenate([state, critic_features(observation, scenario)], axis=-1)


def action_to_rate_veh_h(action: np.ndarray | float, scenario: Scenario) -> np.ndarray:
    """Map a in [-1, 1] (clipped first) to a metering rate in the scenario's [min_rate, max_rate] veh/h."""
    return action_to_rate(action, scenario.min_rate_veh_h, scenario.max_rate_veh_h)


def action_to_rate(action: np.ndarray | float, low_veh_h: float, high_veh_h: float) -> np.ndarray:
    """The one action mapping: a in [-1, 1] (clipped first) to a rate in [low, high] veh/h; keeps the shape."""
    a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    return low_veh_h + 0.5 * (a + 1.0) * (high_veh_h - low_veh_h)


def rate_to_action(rate_veh_h: np.ndarray | float, scenario: Scenario) -> np.ndarray:
    """The inverse of :func:`action_to_rate_veh_h` (a rate outside the bounds maps outside [-1, 1])."""
    low, high = scenario.min_rate_veh_h, scenario.max_rate_veh_h
    if high == low:
        return np.zeros_like(np.asarray(rate_veh_h, dtype=float))
    return 2.0 * (np.asarray(rate_veh_h, dtype=float) - low) / (high - low) - 1.0


def reward_from_completed(trips_completed_veh: np.ndarray | float, scales: ObservationScales) -> np.ndarray:
    """Trips completed in the cycle, scaled to [0, 1] (see the module docstring)."""
    return np.clip(np.asarray(trips_completed_veh, dtype=float) / scales.reward_veh, 0.0, 1.0)
