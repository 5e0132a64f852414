"""How an imported site's trips meet its region: the trip table, and the demand the macro plant draws from it.

The NTM knows a region and its gates; a real network's trips also drive outside the region
before they reach it, after they leave it, or never touch it. The **trip table** records, for
every vehicle of the site's files, what SUMO did with it in one uncontrolled run at the site's own
demand (scale 1; :func:`micro.site_loading.measure_trip_table`): the metered gate it first entered
the region by (or that it departed inside, came in by an open gate, or never entered), the time
from its scheduled departure to that entry, and the time from leaving the region to arriving.

:func:`region_demand` turns one replication's draw (:func:`perimeter_dual.core.site_demand.site_demand`,
the same vehicles the micro plant inserts) into what the macro plant steps: departures per
control cycle; arrivals at each metered gate and at the inner origins (departures inside and
entries by open gates) per cycle; and the vehicle-hours and arrivals of the parts outside the
region. The outside times are the table's times the **outside factor** of the demand scale
(fitted in the site's calibration: a busier network drives slower outside the region too).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from perimeter_dual.core.imported_site import ImportedSite

__all__ = [
    "DEPARTS_INSIDE",
    "NEVER_ENTERS",
    "OPEN_GATE",
    "OutsideFactor",
    "RegionDemand",
    "SiteTripTable",
    "region_demand",
]

#: ``entry`` codes of the trip table other than a metered gate's index.
DEPARTS_INSIDE, OPEN_GATE, NEVER_ENTERS = -1, -2, -3


@dataclass(frozen=True)
class SiteTripTable:
    """One row per vehicle of the site's files (in :func:`site_vehicle_ids` order).

    ``entry``: the metered gate the vehicle first entered the region by (its index), or
    :data:`DEPARTS_INSIDE`, :data:`OPEN_GATE`, :data:`NEVER_ENTERS`. ``approach_s``: scheduled
    departure to that entry [s] (for a vehicle that never enters: its whole trip, wait to enter
    included). ``after_s``: leaving the region (its first visit) to arriving [s] (0 for one that
    never enters). ``seed``: the SUMO run's replication seed.
    """

    vehicle_ids: tuple[str, ...]
    entry: np.ndarray
    approach_s: np.ndarray
    after_s: np.ndarray
    seed: int

    def __post_init__(self) -> None:
        n = len(self.vehicle_ids)
        for name in ("entry", "approach_s", "after_s"):
            value = np.asarray(getattr(self, name))
            if value.shape != (n,):
                raise ValueError(f"SiteTripTable.{name} must have one entry per vehicle ({n}); got shape {value.shape}")
            if name != "entry" and not (np.all(np.isfinite(value)) and np.all(value >= 0)):
                raise ValueError(f"SiteTripTable.{name} must be finite times >= 0 s")
            object.__setattr__(self, name, value.astype(np.int64 if name == "entry" else float))

    def check_site(self, site: ImportedSite, where: str) -> None:
        """ValueError in one line unless the table was made on ``site``'s vehicles and metered gates."""
        from perimeter_dual.core.site_demand import site_vehicle_ids

        if tuple(self.vehicle_ids) != site_vehicle_ids(site):
            raise ValueError(f"{where}: its trip table lists other vehicles than site {site.name!r}'s files")
        if self.entry.size and int(self.entry.max()) >= site.n_feeders:
            raise ValueError(
                f"{where}: its trip table names gate {int(self.entry.max())}; the site meters {site.n_feeders}"
            )
        if self.entry.size and int(self.entry.min()) < NEVER_ENTERS:
            raise ValueError(f"{where}: its trip table holds entry codes below {NEVER_ENTERS}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "vehicle_ids": list(self.vehicle_ids),
            "entry": self.entry.tolist(),
            "approach_s": [round(float(x), 2) for x in self.approach_s],
            "after_s": [round(float(x), 2) for x in self.after_s],
        }

    @classmethod
    def from_dict(cls, data: Any) -> SiteTripTable:
        if not isinstance(data, dict) or set(data) != {"seed", "vehicle_ids", "entry", "approach_s", "after_s"}:
            raise ValueError("a trip table must be an object of seed, vehicle_ids, entry, approach_s and after_s")
        try:
            return cls(
                vehicle_ids=tuple(str(v) for v in data["vehicle_ids"]),
                entry=np.asarray(data["entry"], dtype=np.int64),
                approach_s=np.asarray(data["approach_s"], dtype=float),
                after_s=np.asarray(data["after_s"], dtype=float),
                seed=int(data["seed"]),
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"trip table: {exc}") from None


@dataclass(frozen=True)
class OutsideFactor:
    """The factor on the trip table's outside times at each demand scale, linear between the
    scales it was fitted at and held at the nearest one beyond them."""

    scales: tuple[float, ...]
    factors: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.scales) != len(self.factors) or not self.scales:
            raise ValueError("OutsideFactor: one factor per scale, at least one")
        if list(self.scales) != sorted(set(self.scales)):
            raise ValueError(f"OutsideFactor.scales must rise; got {list(self.scales)}")
        if not all(math.isfinite(f) and f > 0 for f in self.factors):
            raise ValueError(f"OutsideFactor.factors must be finite and > 0; got {list(self.factors)}")

    def at(self, scale: float) -> float:
        return float(np.interp(scale, self.scales, self.factors))

    def to_dict(self) -> dict[str, list[float]]:
        return {"scales": list(self.scales), "factors": list(self.factors)}

    @classmethod
    def from_dict(cls, data: Any) -> OutsideFactor:
        if not isinstance(data, dict) or set(data) != {"scales", "factors"}:
            raise ValueError("an outside factor must be an object of scales and factors")
        return cls(tuple(float(x) for x in data["scales"]), tuple(float(x) for x in data["factors"]))


@dataclass(frozen=True)
class RegionDemand:
    """One replication's demand as the macro plant steps it, per control cycle (shapes (cycles,)
    or (cycles, gates)); ``cycles`` covers every departure, region arrival and outside arrival.

    ``departures``: trips generated. ``gate_arrivals`` / ``inner_arrivals``: trips reaching a
    metered gate / the inner origins (departing inside, or by an open gate). ``outside_finished``:
    trips that never enter the region, arriving. ``outside_h``: vehicle-hours of the approach to
    the region and of trips that never enter it. ``after_s``: the mean time from leaving the region
    to arriving [s] of the trips that enter it (the outside factor applied). ``travelling``: at the
    end of each cycle, the trips departed and not yet at the region (or, never entering it, not yet
    arrived).
    """

    departures: np.ndarray
    gate_arrivals: np.ndarray
    inner_arrivals: np.ndarray
    outside_finished: np.ndarray
    outside_h: np.ndarray
    after_s: float
    travelling: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def cycles(self) -> int:
        return int(self.departures.shape[0])


def _presence_hours(start_s: np.ndarray, end_s: np.ndarray, boundaries_s: np.ndarray) -> np.ndarray:
    """Vehicle-hours of the intervals [start, end) inside each span between boundaries."""
    covered = np.clip(boundaries_s[:, None] - start_s[None, :], 0.0, None)
    covered = np.minimum(covered, (end_s - start_s)[None, :]).sum(axis=1)
    return np.diff(covered) / 3600.0


def _counts(times_s: np.ndarray, cycle_s: float, cycles: int, weights: np.ndarray | None = None) -> np.ndarray:
    idx = np.minimum((times_s // cycle_s).astype(int), cycles - 1)
    return np.bincount(idx, weights=weights, minlength=cycles).astype(float)


def region_demand(
    depart_s: np.ndarray,
    source: np.ndarray,
    table: SiteTripTable,
    n_gates: int,
    cycle_s: float,
    outside_factor: float,
) -> RegionDemand:
    """The macro plant's demand of one draw (departures [s] and the table rows they copy)."""
    entry, approach = table.entry[source], table.approach_s[source] * outside_factor
    arrive = depart_s + approach
    last = float(np.max(arrive)) if arrive.size else 0.0
    cycles = max(1, math.floor(last / cycle_s) + 1)
    enters = entry != NEVER_ENTERS
    gates = entry >= 0
    gate_arrivals = np.zeros((cycles, n_gates))
    if gates.any():
        flat = np.minimum((arrive[gates] // cycle_s).astype(int), cycles - 1) * n_gates + entry[gates]
        gate_arrivals = np.bincount(flat, minlength=cycles * n_gates).astype(float).reshape(cycles, n_gates)
    boundaries = np.arange(cycles + 1) * cycle_s
    after = table.after_s[source[enters]] * outside_factor
    return RegionDemand(
        departures=_counts(depart_s, cycle_s, cycles),
        gate_arrivals=gate_arrivals,
        inner_arrivals=_counts(arrive[enters & ~gates], cycle_s, cycles),
        outside_finished=_counts(arrive[~enters], cycle_s, cycles),
        outside_h=_presence_hours(depart_s, arrive, boundaries),
        after_s=float(after.mean()) if after.size else 0.0,
        travelling=np.searchsorted(np.sort(depart_s), boundaries[1:], side="left")
        - np.searchsorted(np.sort(arrive), boundaries[1:], side="left").astype(float),
    )


def stack_region_demands(demands: Sequence[RegionDemand], cycles: int) -> dict[str, np.ndarray]:
    """Each field of a batch's demands padded with zeros to ``cycles``, cycle-major: (cycles, B[, gates])."""
    out: dict[str, np.ndarray] = {}
    for name in ("departures", "gate_arrivals", "inner_arrivals", "outside_finished", "outside_h", "travelling"):
        parts = []
        for d in demands:
            x = getattr(d, name)
            pad = [(0, cycles - x.shape[0])] + [(0, 0)] * (x.ndim - 1)
            parts.append(np.pad(x, pad))
        out[name] = np.stack(parts, axis=1)
    return out
