"""The site: the network, its protected region and the gates that feed it.

A :class:`Scenario <perimeter_dual.core.scenario.Scenario>` is a site plus the settings run on
it (demand, control bounds, the episode). The study's grid is one site, :class:`GridSite`: a
network the package generates from six numbers (:mod:`micro.network` is its generator, the
only reader of those numbers). What everything else needs of a site is its geometry —
how many gates, the region's and the gates' link length, what a gate and the region hold at
jam — and its fingerprint, which a calibration is made for.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "FEEDER_SIDES",
    "GRID_FIELDS",
    "METER_POSITION",
    "VEHICLE_SPACING_AT_JAM_M",
    "GridSite",
    "canonical_float",
    "require",
]

#: The sides of the region in feeder index order: feeders 0 .. n-1 enter from the south, then
#: east, north and west (n = intersections per side), as the micro network numbers them.
FEEDER_SIDES = ("south", "east", "north", "west")
#: Share of a feeder link upstream of its meter: the feeder's queue storage (the rest lies between
#: meter and region, so that released vehicles clear the meter).
METER_POSITION = 0.6
#: Road length one queued vehicle takes at jam [m] (SUMO's default car: 5 m long, 2.5 m gap).
VEHICLE_SPACING_AT_JAM_M = 7.5
#: Significant digits a float keeps: what a user can type, not a product's rounding error.
_SIGNIFICANT_DIGITS = 12
_INT_FIELDS = ("grid_blocks", "lanes_per_link", "connector_lanes", "n_inner_od_points")


def canonical_float(value: float) -> float:
    """``value`` rounded to 12 significant digits (2 and 2.0, 0.8 * 0.9 and 0.72 are one value)."""
    return float(f"{float(value):.{_SIGNIFICANT_DIGITS}g}")


def require(condition: bool, field: str, allowed: str, value: object) -> None:
    """One line naming the field, what is allowed and what was found."""
    if not condition:
        raise ValueError(f"Scenario.{field} must be {allowed}; got {value!r}")


def canonical_numbers(spec: Any, text_fields: tuple[str, ...], int_fields: tuple[str, ...]) -> None:
    """Every field of the frozen dataclass ``spec`` but ``text_fields`` checked as a finite number
    (a bool is not one) and made canonical: an int where ``int_fields`` says so, else
    :func:`canonical_float`."""
    for f in dataclasses.fields(spec):
        if f.name in text_fields:
            continue
        value = getattr(spec, f.name)
        ok = isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)) and math.isfinite(value)
        require(ok, f.name, "a finite number", value)
    for f in dataclasses.fields(spec):
        if f.name in text_fields:
            continue
        value = getattr(spec, f.name)
        if f.name in int_fields:
            require(float(value).is_integer(), f.name, "an integer", value)
            object.__setattr__(spec, f.name, int(value))
        else:
            object.__setattr__(spec, f.name, canonical_float(value))


@dataclass(frozen=True)
class GridSite:
    """The study's testbed as a site: a generated grid, its region and its 4 (blocks + 1) gates.

    ``grid_blocks``: blocks per side of the protected region (5 -> 6x6 signalised
    intersections). ``link_length_m``: length of every grid and feeder link [m].
    ``lanes_per_link``: lanes of grid and feeder links. ``connector_lanes``: lanes of the
    links that connect an inner origin/destination point. ``n_inner_od_points``: origin and
    destination points inside the region. ``signal_cycle_s``: fixed-time cycle of the inner
    signals [s]. Every gate is a feeder link with one flow meter.
    """

    grid_blocks: int = 5
    link_length_m: float = 170.0
    lanes_per_link: int = 2
    connector_lanes: int = 1
    n_inner_od_points: int = 100
    signal_cycle_s: float = 96.0

    def __post_init__(self) -> None:
        canonical_numbers(self, (), _INT_FIELDS)
        require(1 <= self.grid_blocks <= 50, "grid_blocks", "an integer in [1, 50]", self.grid_blocks)
        require(self.link_length_m >= 20.0, "link_length_m", ">= 20 m", self.link_length_m)
        require(1 <= self.lanes_per_link <= 6, "lanes_per_link", "an integer in [1, 6]", self.lanes_per_link)
        require(1 <= self.connector_lanes <= 6, "connector_lanes", "an integer in [1, 6]", self.connector_lanes)
        require(self.n_inner_od_points >= 2, "n_inner_od_points", ">= 2", self.n_inner_od_points)
        require(self.signal_cycle_s > 0, "signal_cycle_s", "> 0 s", self.signal_cycle_s)

    # -- the grid's own numbers (its generator's) -------------------------------------
    @property
    def intersections_per_side(self) -> int:
        """Signalised intersections per side of the region (blocks + 1)."""
        return self.grid_blocks + 1

    @property
    def n_intersections(self) -> int:
        return self.intersections_per_side**2

    @property
    def n_inner_links(self) -> int:
        """Directed grid links inside the region (both directions of every block side)."""
        n = self.intersections_per_side
        return 2 * 2 * n * (n - 1)

    @property
    def max_inner_od_points(self) -> int:
        """OD points the grid can host: two connectors per directed grid link at most."""
        return 2 * self.n_inner_links

    def feeder_sides(self) -> tuple[str, ...]:
        """The side of the region each gate enters from, in gate order."""
        n = self.intersections_per_side
        return tuple(FEEDER_SIDES[f // n] for f in range(self.n_feeders))

    # -- what every site has ------------------------------------------------------------
    @property
    def name(self) -> str:
        """The grid's name, a scenario's when it is given none: ``study-NxN`` (N blocks per side;
        the study's ``study-5x5``)."""
        return f"study-{self.grid_blocks}x{self.grid_blocks}"

    @property
    def n_feeders(self) -> int:
        """Gates: feeder links, one inbound stub per boundary intersection side (corners have two)."""
        return 4 * self.intersections_per_side

    @property
    def meter_weights(self) -> tuple[float, ...]:
        """Each gate's weight in the rate bounds and in a split of the total inflow: 1 for every
        gate of the grid (its feeders are alike)."""
        return (1.0,) * self.n_feeders

    @property
    def feeder_lanes(self) -> int:
        """Lanes of each gate's feeder link (what a meter's green releases per lane)."""
        return self.lanes_per_link

    @property
    def inner_link_length_km(self) -> float:
        """Total length of the directed links inside the region [km] (denominator of D_p)."""
        return self.n_inner_links * self.link_length_m / 1000.0

    @property
    def feeder_link_length_km(self) -> float:
        """Total length of the gates' feeder links [km] (denominator of D_f)."""
        return self.n_feeders * self.link_length_m / 1000.0

    @property
    def inner_jam_density_veh_km(self) -> float:
        """Vehicles per km of the region's links at jam [veh/km] (lanes x 1000 / jam spacing)."""
        return self.lanes_per_link * 1000.0 / VEHICLE_SPACING_AT_JAM_M

    @property
    def region_storage_veh(self) -> float:
        """Vehicles the region's links hold at jam [veh]: the physical bound of any accumulation
        (a set-point past it is refused)."""
        return self.inner_link_length_km * self.inner_jam_density_veh_km

    @property
    def feeder_storage_veh(self) -> float:
        """Vehicles one gate's feeder holds upstream of its meter at jam [veh]: what a meter's queue
        may reach before it spills back past the feeder (into SUMO's insertion backlog on micro)."""
        return METER_POSITION * self.link_length_m * self.lanes_per_link / VEHICLE_SPACING_AT_JAM_M

    # -- identity -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def fingerprint(self) -> str:
        """A hash of what shapes the network and its MFD (hex, 16 chars): a calibration holds
        for every scenario on a site with the same fingerprint."""
        canonical = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]


#: The grid site's fields: a scenario's dict holds them beside its settings (flat, as before the
#: site had a type of its own, so every stored key is unchanged).
GRID_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(GridSite))
