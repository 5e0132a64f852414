"""The scenario: one frozen spec of the protected region, its demand and its control.

Every number of the study's testbed is a field with its unit; variants are made with
:func:`dataclasses.replace` (or :meth:`Scenario.replace`), which validates again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any

__all__ = [
    "DEFAULT_SCENARIO",
    "FEEDER_SIDES",
    "METER_POSITION",
    "VEHICLE_SPACING_AT_JAM_M",
    "Scenario",
    "canonical_float",
]

_INT_FIELDS = ("grid_blocks", "lanes_per_link", "connector_lanes", "n_inner_od_points", "n_demand_intervals")
_TEXT_FIELDS = ("name", "skewed_side")
#: The sides of the region in feeder index order: feeders 0 .. n-1 enter from the south, then
#: east, north and west (n = intersections per side), as the micro network numbers them.
FEEDER_SIDES = ("south", "east", "north", "west")
#: Share of a feeder link upstream of its meter: the feeder's queue storage (the rest lies between
#: meter and region, so that released vehicles clear the meter).
METER_POSITION = 0.6
#: Road length one queued vehicle takes at jam [m] (SUMO's default car: 5 m long, 2.5 m gap).
VEHICLE_SPACING_AT_JAM_M = 7.5
#: Fields added after 0.2 with the value that every earlier scenario had: a scenario at that value
#: leaves them out of :meth:`Scenario.to_dict`, so its fingerprint, its draws and the store keys of
#: its results stay what they were.
_ADDED_LATER = {"feeder_skew": 1.0, "skewed_side": "north"}
#: Significant digits a scenario's float keeps: what a user can type, not a product's rounding error.
_SIGNIFICANT_DIGITS = 12


def canonical_float(value: float) -> float:
    """``value`` as a float rounded to 12 significant digits (0.8 * 0.9 -> 0.72, 2 -> 2.0)."""
    return float(f"{float(value):.{_SIGNIFICANT_DIGITS}g}")


def _require(condition: bool, field: str, allowed: str, value: object) -> None:
    if not condition:
        raise ValueError(f"Scenario.{field} must be {allowed}; got {value!r}")


@dataclass(frozen=True)
class Scenario:
    """The study's testbed (Li et al., ITSC 2023), every number a parameter.

    Geometry
        ``grid_blocks``: blocks per side of the protected region (5 -> 6x6 signalised
        intersections). ``link_length_m``: length of every grid and feeder link [m].
        ``lanes_per_link``: lanes of grid and feeder links. ``connector_lanes``: lanes of the
        links that connect an inner origin/destination point. ``n_inner_od_points``: origin and
        destination points inside the region.
    Signals and control
        ``signal_cycle_s``: fixed-time cycle of the inner signals [s]. ``control_cycle_s``: the
        control step T [s]. ``min_rate_veh_h`` / ``max_rate_veh_h``: bounds of the metering rate
        of one meter [veh/h].
    Demand
        ``demand_duration_s``: length of the demand profile [s], split into
        ``n_demand_intervals`` equal intervals with weights ``peakedness`` ** [0, 1, .., 4, .., 0].
        ``endogenous_trips`` (inside -> inside) and ``exogenous_trips`` (feeder -> inside) are the
        study's totals [veh] at ``demand_scale`` = 1; ``demand_scale`` multiplies both. The
        default scale is 0.8: the largest at which the SUMO testbed, without control, congests
        well past critical and still recovers with at most 1 % teleports (measured on seeds 1-3;
        at 0.85 and above it gridlocks: see micro/README.md). The study's demand is
        ``demand_scale=1.0``.
    Feeder demand
        ``feeder_skew``: the exogenous demand of each feeder on ``skewed_side`` ("south",
        "east", "north" or "west") as a multiple of each other feeder's (1 = uniform, the
        study's; 3 = a directional peak from that side). The exogenous total is unchanged: the
        skew only moves trips between feeders.
    Episode
        ``episode_cap_s``: simulated time after which an episode is truncated [s].
    """

    name: str = "study-5x5"
    grid_blocks: int = 5
    link_length_m: float = 170.0
    lanes_per_link: int = 2
    connector_lanes: int = 1
    n_inner_od_points: int = 100
    signal_cycle_s: float = 96.0
    control_cycle_s: float = 96.0
    min_rate_veh_h: float = 50.0
    max_rate_veh_h: float = 300.0
    demand_duration_s: float = 135 * 60.0
    n_demand_intervals: int = 9
    peakedness: float = 2.0
    endogenous_trips: float = 11000.0
    exogenous_trips: float = 6000.0
    demand_scale: float = 0.8
    episode_cap_s: float = 5 * 3600.0
    feeder_skew: float = 1.0
    skewed_side: str = "north"

    def __post_init__(self) -> None:
        _require(isinstance(self.name, str) and bool(self.name), "name", "a non-empty string", self.name)
        _require(self.skewed_side in FEEDER_SIDES, "skewed_side", f"one of {', '.join(FEEDER_SIDES)}", self.skewed_side)
        for f in dataclasses.fields(self):
            if f.name in _TEXT_FIELDS:
                continue
            value = getattr(self, f.name)
            _require(
                isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value),
                f.name,
                "a finite number",
                value,
            )
        for f in dataclasses.fields(self):
            if f.name in _TEXT_FIELDS:
                continue
            value = getattr(self, f.name)
            if f.name in _INT_FIELDS:
                _require(float(value).is_integer(), f.name, "an integer", value)
                object.__setattr__(self, f.name, int(value))
            else:
                # Canonical values: 2 and 2.0 are one scenario (equal fingerprints, equal draws),
                # and 0.8 * 0.9 is the 0.72 a user types (12 significant digits).
                object.__setattr__(self, f.name, canonical_float(value))
        _require(1 <= self.grid_blocks <= 50, "grid_blocks", "an integer in [1, 50]", self.grid_blocks)
        _require(self.link_length_m >= 20.0, "link_length_m", ">= 20 m", self.link_length_m)
        _require(1 <= self.lanes_per_link <= 6, "lanes_per_link", "an integer in [1, 6]", self.lanes_per_link)
        _require(1 <= self.connector_lanes <= 6, "connector_lanes", "an integer in [1, 6]", self.connector_lanes)
        _require(self.n_inner_od_points >= 2, "n_inner_od_points", ">= 2", self.n_inner_od_points)
        _require(self.signal_cycle_s > 0, "signal_cycle_s", "> 0 s", self.signal_cycle_s)
        _require(self.control_cycle_s > 0, "control_cycle_s", "> 0 s", self.control_cycle_s)
        _require(self.min_rate_veh_h > 0, "min_rate_veh_h", "> 0 veh/h", self.min_rate_veh_h)
        _require(
            self.max_rate_veh_h >= self.min_rate_veh_h,
            "max_rate_veh_h",
            f">= min_rate_veh_h ({self.min_rate_veh_h} veh/h); the lower bound is above the upper bound",
            self.max_rate_veh_h,
        )
        _require(self.demand_duration_s > 0, "demand_duration_s", "> 0 s", self.demand_duration_s)
        _require(self.n_demand_intervals >= 1, "n_demand_intervals", ">= 1", self.n_demand_intervals)
        _require(self.peakedness > 0, "peakedness", "> 0 (1 = flat profile)", self.peakedness)
        _require(self.endogenous_trips > 0, "endogenous_trips", "> 0 veh", self.endogenous_trips)
        _require(self.exogenous_trips > 0, "exogenous_trips", "> 0 veh", self.exogenous_trips)
        _require(self.demand_scale > 0, "demand_scale", "> 0", self.demand_scale)
        _require(
            self.episode_cap_s >= self.demand_duration_s,
            "episode_cap_s",
            f">= demand_duration_s ({self.demand_duration_s} s)",
            self.episode_cap_s,
        )
        _require(
            0 < self.feeder_skew <= 100,
            "feeder_skew",
            "in (0, 100] (the skewed side's demand per feeder over each other feeder's; 1 = uniform)",
            self.feeder_skew,
        )
        if self.feeder_skew == 1.0:  # uniform: the side plays no part, so it takes one value
            object.__setattr__(self, "skewed_side", _ADDED_LATER["skewed_side"])

    # -- derived geometry -------------------------------------------------------------
    @property
    def intersections_per_side(self) -> int:
        """Signalised intersections per side of the region (blocks + 1)."""
        return self.grid_blocks + 1

    @property
    def n_intersections(self) -> int:
        return self.intersections_per_side**2

    @property
    def n_feeders(self) -> int:
        """Feeder links: one inbound stub per boundary intersection side (corners have two)."""
        return 4 * self.intersections_per_side

    @property
    def n_inner_links(self) -> int:
        """Directed grid links inside the region (both directions of every block side)."""
        n = self.intersections_per_side
        return 2 * 2 * n * (n - 1)

    @property
    def inner_link_length_km(self) -> float:
        """Total length of the directed grid links inside the region [km] (denominator of D_p)."""
        return self.n_inner_links * self.link_length_m / 1000.0

    @property
    def region_storage_veh(self) -> float:
        """Vehicles the region's links hold at jam [veh]: the physical bound of any accumulation
        (a set-point past it is refused)."""
        return self.inner_link_length_km * 1000.0 * self.lanes_per_link / VEHICLE_SPACING_AT_JAM_M

    @property
    def feeder_link_length_km(self) -> float:
        """Total length of the feeder links [km] (denominator of D_f)."""
        return self.n_feeders * self.link_length_m / 1000.0

    @property
    def feeder_storage_veh(self) -> float:
        """Vehicles one feeder holds upstream of its meter at jam [veh]: what a meter's queue may
        reach before it spills back past the feeder (into SUMO's insertion backlog on micro)."""
        return METER_POSITION * self.link_length_m * self.lanes_per_link / VEHICLE_SPACING_AT_JAM_M

    def feeder_demand_shares(self) -> tuple[float, ...]:
        """Each feeder's share of the exogenous demand, in feeder index order (they sum to 1)."""
        n = self.intersections_per_side
        heavy = FEEDER_SIDES.index(self.skewed_side)
        weights = [self.feeder_skew if f // n == heavy else 1.0 for f in range(self.n_feeders)]
        total = sum(weights)
        return tuple(w / total for w in weights)

    @property
    def max_inner_od_points(self) -> int:
        """OD points the grid can host: two connectors per directed grid link at most."""
        return 2 * self.n_inner_links

    # -- derived demand and control ---------------------------------------------------
    @property
    def demand_interval_s(self) -> float:
        return self.demand_duration_s / self.n_demand_intervals

    @property
    def total_endogenous_trips(self) -> float:
        """Expected endogenous trips (inside -> inside) at this demand scale [veh]."""
        return self.endogenous_trips * self.demand_scale

    @property
    def total_exogenous_trips(self) -> float:
        """Expected exogenous trips (feeders -> inside) at this demand scale [veh]."""
        return self.exogenous_trips * self.demand_scale

    @property
    def total_trips(self) -> float:
        return self.total_endogenous_trips + self.total_exogenous_trips

    @property
    def n_control_cycles(self) -> int:
        """Control cycles until the episode cap."""
        return math.ceil(self.episode_cap_s / self.control_cycle_s - 1e-9)

    # -- identity ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every field, except those added after 0.2 while they hold the value every earlier
        scenario had (so that scenario's identity is unchanged)."""
        out = dataclasses.asdict(self)
        if self.feeder_skew == _ADDED_LATER["feeder_skew"]:
            for name in _ADDED_LATER:
                del out[name]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scenario:
        if not isinstance(data, dict):
            raise ValueError(f"a scenario must be a JSON object; got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown scenario field(s) {unknown}; allowed: {sorted(known)}")
        return cls(**data)

    def replace(self, **changes: Any) -> Scenario:
        """A variant of this scenario; unknown fields are refused, values validated."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"unknown scenario field(s) {unknown}; allowed: {sorted(known)}")
        return dataclasses.replace(self, **changes)

    def fingerprint(self) -> str:
        """A content hash of every field (hex, 16 chars): identifies results and calibrations."""
        canonical = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]

    def network_fingerprint(self) -> str:
        """A hash of the fields that shape the network and the MFD (not demand or control bounds).

        A calibration holds for every scenario with the same network fingerprint.
        """
        fields = (
            "grid_blocks",
            "link_length_m",
            "lanes_per_link",
            "connector_lanes",
            "n_inner_od_points",
            "signal_cycle_s",
        )
        canonical = json.dumps({k: getattr(self, k) for k in fields}, sort_keys=True)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]


DEFAULT_SCENARIO = Scenario()
