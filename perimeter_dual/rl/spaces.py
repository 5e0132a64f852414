"""State designs, their scaling to [0, 1], the action mapping and the reward scale.

Written once for the gymnasium env, the batched VecEnv and the :class:`PPOController`, so a
policy sees the same numbers in training and in evaluation, on either plant.

State designs (Li et al., ITSC 2023, Eqs. 4-6), each a
:class:`~perimeter_dual.rl.state_designs.StateDesign` the registry names (one call,
``register_state_design``, adds another: see :mod:`perimeter_dual.rl.state_designs`):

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

Per-gate actions (:class:`ActionLayout`, ``train --action``): "homogeneous" is the study's one
action; "balanced" is one action too, the rate of every gate on average, whose total is split
over the gates by queue balancing (as ``pi-balanced`` splits PI's); "per-class" gives one action
per class of gates of equal demand share
(:func:`~perimeter_dual.controllers.per_gate.gate_classes`: the skewed side and the rest); and
"per-gate" one action per gate (24 classes of one). Each action is the rate of every gate of its
class, whose inflow is split over the class's gates by queue balancing
(:func:`~perimeter_dual.controllers.per_gate.split_class_rates`; a class of one gate keeps its
rate). The actor then also sees each class's meter queue, scaled like D_f by the class's share
of all exogenous trips of the training scenario (a hard bound), after the state design's
variables (not for "balanced": its one class's queue is D_f).

"pi-residual" is residual learning on PI (:class:`PIFeedback`): PI's law (the calibration's gains,
recorded in the layout) runs beside the policy and commands a total; the one action moves it by
up to ``residual_veh_h`` per gate (a = 0 is PI, a = +-1 is PI +- ``residual_veh_h``, by default
:data:`PI_RESIDUAL_VEH_H` = 100 veh/h per gate, clipped to the bounds; ``train --residual-reach``
narrows it, to keep the policy near PI), and the total is split over the gates by queue balancing,
so a = 0 in every cycle is ``pi-balanced`` exactly. "pi-residual-homogeneous" is the same
correction with PI's own split, every gate at the corrected rate, so a = 0 in every cycle is
``pi`` exactly (on a uniform scenario queue balancing is itself a change of PI on SUMO). The actor
also sees PI's command, scaled to [0, 1] between the total bounds. PI's feedback corrects what the model got wrong; the
policy learns only what to add.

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

from dataclasses import asdict, dataclass, fields

import numpy as np

from perimeter_dual.controllers.basic import PIController, PIGains
from perimeter_dual.controllers.per_gate import gate_classes, split_class_rates
from perimeter_dual.core.demand import OD_CLASSES, DemandProfile
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.registry import REGISTRY
from perimeter_dual.core.scenario import VEHICLE_SPACING_AT_JAM_M, Scenario
from perimeter_dual.core.types import Observation
from perimeter_dual.rl.state_designs import BUILTIN_STATE_DESIGNS, state_design

__all__ = [
    "ACTIONS",
    "CRITIC_FEATURES",
    "JAM_SPACING_M",
    "PI_RESIDUAL_ACTIONS",
    "PI_RESIDUAL_VEH_H",
    "STATE_DESIGNS",
    "ActionLayout",
    "ObservationScales",
    "PIFeedback",
    "action_to_rate",
    "action_to_rate_veh_h",
    "actor_dimension",
    "critic_features",
    "gate_rates",
    "policy_input",
    "rate_to_action",
    "reward_from_completed",
    "state_dimension",
    "state_vector",
]

#: Lane length one stopped vehicle occupies [m] (jam density = 1000 / 7.5 veh/km per lane): the
#: scenario's, which also sizes the feeders' storage.
JAM_SPACING_M = VEHICLE_SPACING_AT_JAM_M
#: The state designs of the study (Table I), as the registry names them (those registered at run
#: time: :func:`~perimeter_dual.rl.state_designs.state_design_names`).
STATE_DESIGNS: tuple[str, ...] = tuple(BUILTIN_STATE_DESIGNS)
#: What the critic sees besides the state in training (see the module docstring).
CRITIC_FEATURES: tuple[str, ...] = ("time", "inner_backlog", "feeder_queue")


#: What a policy's actions set (see :class:`ActionLayout`), as the registry names them.
ACTIONS: tuple[str, ...] = REGISTRY.names("action")
#: The designs that correct PI's law (split by queue balancing, or as PI splits it).
PI_RESIDUAL_ACTIONS: tuple[str, ...] = ("pi-residual", "pi-residual-homogeneous")
#: How far a pi-residual action moves PI's rate [veh/h per gate] at a = +-1 (40 % of the study's
#: [50, 300] veh/h range).
PI_RESIDUAL_VEH_H = 100.0
#: The designs whose one action sets one total for all gates, split over them (no per-class queues).
_ONE_TOTAL = ("homogeneous", "balanced", *PI_RESIDUAL_ACTIONS)


@dataclass(frozen=True)
class ActionLayout:
    """What a policy's actions set: ``kind`` (one of :data:`ACTIONS`) and ``classes``, the gates
    (feeder indices) each action sets, in action order. A pi-residual layout also keeps the PI
    law it corrects (``pi_gains``) and the reach of its action (``residual_veh_h``, veh/h per gate)."""

    kind: str
    classes: tuple[tuple[int, ...], ...]
    queue_scales_veh: tuple[float, ...] = ()
    pi_gains: PIGains | None = None
    residual_veh_h: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ACTIONS:
            raise ValueError(f"action must be one of {', '.join(ACTIONS)}; got {self.kind!r}")
        gates = sorted(g for c in self.classes for g in c)
        if not self.classes or gates != list(range(len(gates))):
            raise ValueError(f"action classes must split the gates 0..n-1 into non-empty classes; got {self.classes}")
        if self.kind in PI_RESIDUAL_ACTIONS:
            self._check_residual()
        elif self.pi_gains is not None or self.residual_veh_h != 0.0:
            raise ValueError(f"only a pi-residual action layout has pi_gains and residual_veh_h; this is {self.kind!r}")
        if self.kind not in _ONE_TOTAL and (
            len(self.queue_scales_veh) != len(self.classes) or not all(v > 0 for v in self.queue_scales_veh)
        ):
            raise ValueError(f"action layout needs one queue scale > 0 per class; got {self.queue_scales_veh}")

    def _check_residual(self) -> None:
        if len(self.classes) != 1:
            raise ValueError(f"a pi-residual action layout has one class of all gates; got {len(self.classes)}")
        if not isinstance(self.pi_gains, PIGains):
            raise ValueError("a pi-residual action layout needs pi_gains (the PI law it corrects)")
        if not (np.isfinite(self.residual_veh_h) and self.residual_veh_h > 0):
            raise ValueError(f"action layout residual_veh_h must be a finite number > 0; got {self.residual_veh_h!r}")

    @classmethod
    def for_scenario(
        cls,
        kind: str,
        scenario: Scenario,
        pi_gains: PIGains | None = None,
        residual_veh_h: float = PI_RESIDUAL_VEH_H,
    ) -> ActionLayout:
        """The layout of ``kind`` on ``scenario``'s gates (its classes from its demand shares);
        a pi-residual kind needs ``pi_gains``, the PI law it corrects, and moves PI's rate by up to
        ``residual_veh_h`` per gate (ignored by the other kinds)."""
        if kind not in ACTIONS:
            raise ValueError(f"action must be one of {', '.join(ACTIONS)}; got {kind!r}")
        gates = range(scenario.site.n_feeders)
        if kind in PI_RESIDUAL_ACTIONS:
            return cls(kind, (tuple(gates),), pi_gains=pi_gains, residual_veh_h=residual_veh_h)
        if kind in ("homogeneous", "balanced"):
            return cls(kind, (tuple(gates),))
        if kind == "per-gate":
            classes = tuple((g,) for g in gates)
        else:
            classes = tuple(tuple(int(g) for g in c) for c in gate_classes(scenario))
        shares = np.asarray(scenario.feeder_demand_shares())
        scales = tuple(max(float(shares[list(c)].sum()) * scenario.total_exogenous_trips, 1.0) for c in classes)
        return cls(kind, classes, scales)

    @property
    def n_actions(self) -> int:
        return len(self.classes)

    @property
    def n_gate_features(self) -> int:
        """The actor's inputs after the state design's: one queue per class (none with one total),
        or PI's command (pi-residual)."""
        if self.kind in PI_RESIDUAL_ACTIONS:
            return 1
        return 0 if self.kind in _ONE_TOTAL else self.n_actions

    def feedback(self, scenario: Scenario) -> PIFeedback | None:
        """A new PI law to run beside the policy for one episode (batch) on ``scenario`` (pi-residual
        only; None otherwise)."""
        if self.kind not in PI_RESIDUAL_ACTIONS:
            return None
        assert self.pi_gains is not None
        return PIFeedback(self.pi_gains, scenario)

    def check_gates(self, scenario: Scenario) -> None:
        """ValueError unless the layout's gates are ``scenario``'s."""
        n = sum(len(c) for c in self.classes)
        if n != scenario.site.n_feeders:
            raise ValueError(f"the policy's actions set {n} gates; the scenario has {scenario.site.n_feeders} feeders")

    def gate_features(self, observation: Observation, feedback: PIFeedback | None = None) -> np.ndarray:
        """Each class's meter queue by its scale (the class's exogenous trips in the training
        scenario), shape (..., k), clipped to [0, 1]; pi-residual: PI's command (``feedback``, which
        has observed ``observation``), shape (..., 1)."""
        if self.kind in PI_RESIDUAL_ACTIONS:
            return _require(feedback).command_feature()
        queue = np.asarray(observation.feeder_queue_veh, dtype=float)
        columns = [queue[..., list(c)].sum(axis=-1) / v for c, v in zip(self.classes, self.queue_scales_veh)]
        return np.clip(np.stack(columns, axis=-1), 0.0, 1.0).astype(np.float32)

    def rates(
        self,
        action: np.ndarray,
        observation: Observation,
        scenario: Scenario,
        low_veh_h: float,
        high_veh_h: float,
        feedback: PIFeedback | None = None,
    ) -> np.ndarray:
        """Rates per gate [veh/h], shape (..., n_feeders), of actions (..., k) in [-1, 1]; a
        pi-residual layout needs the ``feedback`` that has observed ``observation``."""
        if self.kind in PI_RESIDUAL_ACTIONS:
            rate = _require(feedback).corrected_rate(action, self.residual_veh_h)
            if self.kind == "pi-residual-homogeneous":  # PI's own split: every gate the same rate
                return np.repeat(rate, scenario.site.n_feeders, axis=-1)
            return split_class_rates(rate, (np.asarray(self.classes[0]),), observation, scenario)
        class_rate = action_to_rate(action, low_veh_h, high_veh_h)
        if self.kind == "homogeneous":
            return gate_rates(class_rate[..., 0], scenario)
        classes = tuple(np.asarray(c) for c in self.classes)
        return split_class_rates(class_rate, classes, observation, scenario)

    def to_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "kind": self.kind,
            "classes": [list(c) for c in self.classes],
            "queue_scales_veh": list(self.queue_scales_veh),
        }
        if self.pi_gains is not None:
            out["pi_gains"] = asdict(self.pi_gains)
            out["residual_veh_h"] = self.residual_veh_h
        return out

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> ActionLayout:
        classes, scales = data.get("classes"), data.get("queue_scales_veh", [])
        if not isinstance(classes, list) or not isinstance(scales, list):
            raise ValueError("action layout: classes must be lists of gate indices, queue_scales_veh a list of numbers")
        gains = data.get("pi_gains")
        if gains is not None and (not isinstance(gains, dict) or set(gains) != {f.name for f in fields(PIGains)}):
            raise ValueError(f"action layout: pi_gains must have the fields {[f.name for f in fields(PIGains)]}")
        return cls(
            str(data.get("kind")),
            tuple(tuple(int(g) for g in c) for c in classes),
            tuple(map(float, scales)),
            pi_gains=None if gains is None else PIGains(**{k: float(v) for k, v in gains.items()}),
            residual_veh_h=float(data.get("residual_veh_h", 0.0)),  # type: ignore[arg-type]
        )


class PIFeedback:
    """PI's law (:class:`~perimeter_dual.controllers.basic.PIController`, unchanged) running beside a
    pi-residual policy for one episode, or elementwise for a batch: :meth:`observe` each observation
    once, in order; then :meth:`command_feature` is what the actor sees and :meth:`corrected_rate`
    what the gates get. PI's own state follows its own commands (the policy's correction is not fed
    back into PI's velocity form), so a = 0 throughout is PI exactly."""

    def __init__(self, gains: PIGains, scenario: Scenario):
        self.scenario = scenario
        self._pi = PIController(gains)
        self._pi.reset(scenario)
        self._total_veh_h: np.ndarray | None = None

    def observe(self, observation: Observation) -> None:
        """PI's total [veh/h] for this observation's cycle (shape of its accumulation)."""
        self._total_veh_h = np.asarray(self._pi.act(observation), dtype=float).sum(axis=-1)

    def _total(self) -> np.ndarray:
        if self._total_veh_h is None:
            raise RuntimeError("PIFeedback.observe(observation) must come before its command is read")
        return self._total_veh_h

    def command_feature(self) -> np.ndarray:
        """PI's total, 0 at the lower and 1 at the upper bound of all gates, shape (..., 1)."""
        s = self.scenario
        span = s.site.n_feeders * (s.max_rate_veh_h - s.min_rate_veh_h)
        scaled = (self._total() - s.site.n_feeders * s.min_rate_veh_h) / max(span, 1e-9)
        return np.clip(scaled, 0.0, 1.0).astype(np.float32)[..., None]

    def corrected_rate(self, action: np.ndarray, residual_veh_h: float) -> np.ndarray:
        """PI's rate per gate moved by ``action`` (..., 1) in [-1, 1] (clipped) times
        ``residual_veh_h``, clipped to the rate bounds: shape (..., 1) [veh/h per gate]."""
        s = self.scenario
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        per_gate = self._total()[..., None] / s.site.n_feeders + residual_veh_h * a
        return np.clip(per_gate, s.min_rate_veh_h, s.max_rate_veh_h)


def _require(feedback: PIFeedback | None) -> PIFeedback:
    if feedback is None:
        raise ValueError("a pi-residual action layout needs the PIFeedback of its episode (ActionLayout.feedback)")
    return feedback


def actor_dimension(design: str, layout: ActionLayout | None = None) -> int:
    """The actor's inputs: the state design's variables, then the layout's gate features."""
    return state_dimension(design) + (0 if layout is None else layout.n_gate_features)


def state_dimension(design: str) -> int:
    """Number of state variables of a registered design ("1d" -> 1, "2d" -> 2, "6d" -> 6)."""
    return state_design(design).dimension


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
        """The scales of ``scenario``; on an imported site, which has no OD demand profile, D_f by
        its metered gates' trips and the reward by its busiest 15 minutes of departures per cycle
        (its n_ij are not scaled: the 6D design does not run there)."""
        if isinstance(scenario.site, ImportedSite):
            site = scenario.site
            peak_per_cycle = site.demand_peak_per_15_min * scenario.demand_scale * scenario.control_cycle_s / 900.0
            return cls(
                inner_density_veh_km=site.inner_jam_density_veh_km,
                feeder_density_veh_km=max(scenario.total_exogenous_trips, 1.0) / site.feeder_link_length_km,
                future_demand_veh=(0.0, 0.0, 0.0, 0.0),
                reward_veh=max(peak_per_cycle, 1.0),
            )
        peak = DemandProfile(scenario).peak_future_demand()
        return cls(
            inner_density_veh_km=scenario.site.inner_jam_density_veh_km,
            feeder_density_veh_km=scenario.total_exogenous_trips / scenario.site.feeder_link_length_km,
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
    """The scaled state of one observation (shape (d,)) or of a batch (shape (B, d)), float32 in
    [0, 1]: the registered design's features, clipped to the observation space's bounds."""
    chosen = state_design(design)
    values = np.asarray(chosen.features(observation, scales), dtype=float)
    batch = np.shape(observation.inner_density_veh_km)
    if values.shape != (*batch, chosen.dimension):
        raise ValueError(
            f"state design {design!r}: features gave shape {values.shape}, not {(*batch, chosen.dimension)} "
            f"(the observation's batch shape {batch}, then its dimension)"
        )
    return np.clip(values, 0.0, 1.0).astype(np.float32)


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
    layout: ActionLayout | None = None,
    feedback: PIFeedback | None = None,
) -> np.ndarray:
    """What the policy network is fed: the state, the layout's gate features (per-class and
    per-gate actions; pi-residual: PI's command from ``feedback``), then the critic-only features
    when ``critic_state``."""
    parts = [state_vector(observation, design, scales)]
    if layout is not None and layout.n_gate_features:
        parts.append(layout.gate_features(observation, feedback))
    if critic_state:
        parts.append(critic_features(observation, scenario))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)


def gate_rates(rate_veh_h: np.ndarray | float, scenario: Scenario) -> np.ndarray:
    """One rate for every meter, shape (..., n_feeders): ``rate_veh_h`` (shape (...)) times each
    gate's weight (:attr:`site.meter_weights`: 1 on the grid, so every gate gets the rate; by its
    traffic on an imported site, as the gates' bounds are)."""
    weights = np.asarray(scenario.site.meter_weights, dtype=float)
    return np.asarray(rate_veh_h, dtype=float)[..., None] * weights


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
