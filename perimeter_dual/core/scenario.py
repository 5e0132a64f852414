"""The scenario: a site (the network, its region and its gates) and the settings run on it —
demand, control bounds and cycle, the episode.

Every number is a field with its unit; variants are made with :meth:`Scenario.replace` (a site's
field routes to the site), which validates again. The study's testbed is the default: the grid
site :class:`~perimeter_dual.core.site.GridSite` with the study's demand and control.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from perimeter_dual.core.imported_site import ImportedSite, load_site
from perimeter_dual.core.site import (
    FEEDER_SIDES,
    GRID_FIELDS,
    METER_POSITION,
    VEHICLE_SPACING_AT_JAM_M,
    GridSite,
    canonical_float,
    canonical_numbers,
)
from perimeter_dual.core.site import require as _require

__all__ = [
    "DEFAULT_SCENARIO",
    "FEEDER_SIDES",
    "MAX_STORAGES_PER_15_MIN",
    "MAX_TOTAL_TRIPS",
    "METER_POSITION",
    "VEHICLE_SPACING_AT_JAM_M",
    "GridSite",
    "Scenario",
    "canonical_float",
]

#: The peak demand interval brings at most this many times the region's storage per 15 minutes
#: (the study's demand interval) in expected trips: a region completes far fewer trips than it
#: holds in 15 minutes (the study's grid: about half its storage at capacity), so ten storages is
#: a demand no network of the site can take.
MAX_STORAGES_PER_15_MIN = 10
#: At most this many expected trips in one episode (about 100 x the study's demand; each trip is
#: drawn in memory).
MAX_TOTAL_TRIPS = 2_000_000

_INT_FIELDS = ("n_demand_intervals",)
#: Fields that shape the grid site's generated demand; an imported site's demand is its own trips.
_GRID_DEMAND = (
    "demand_duration_s",
    "n_demand_intervals",
    "peakedness",
    "endogenous_trips",
    "exogenous_trips",
    "feeder_skew",
    "skewed_side",
)
#: The demand scale when none is given: the grid's recovering scale, an imported site's own trips.
_DEFAULT_SCALE = {GridSite: 0.8, ImportedSite: 1.0}
#: The upper rate bound of the mean meter when none is given [veh/h]: the study's 300 on the grid; on
#: an imported site 600 (each gate's bound is its weight times this, and a real gate's traffic varies
#: more over the window than the grid's does).
_DEFAULT_MAX_RATE = {GridSite: 300.0, ImportedSite: 600.0}
_TEXT_FIELDS = ("name", "skewed_side", "site")
#: Fields added after 0.2 with the value that every earlier scenario had: a scenario at that value
#: leaves them out of :meth:`Scenario.to_dict`, so its fingerprint, its draws and the store keys of
#: its results stay what they were.
_ADDED_LATER = {"feeder_skew": 1.0, "skewed_side": "north"}


@dataclass(frozen=True)
class Scenario:
    """The study's testbed (Li et al., ITSC 2023), every number a parameter.

    Site
        ``site``: the network, its region and its gates (:class:`GridSite`: the study's grid).
    Control
        ``control_cycle_s``: the control step T [s]. ``min_rate_veh_h`` / ``max_rate_veh_h``:
        bounds of the metering rate of one meter [veh/h] (None: 300 on the grid, 600 on an
        imported site); on an imported site they are the mean gate's, and each gate's bounds are
        them times its weight (:meth:`rate_bounds_veh_h`).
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
    Name
        ``name``: a label (part of the fingerprint). None: the site's, ``study-NxN`` on the grid
        (N = ``grid_blocks``: ``study-5x5``, the study's) and an imported site's own name;
        :meth:`replace` keeps a name given and renames one that was the site's.
    """

    name: str = None  # type: ignore[assignment]  # None: the site's name (a str once built)
    site: GridSite | ImportedSite = field(default_factory=GridSite)
    control_cycle_s: float = 96.0
    min_rate_veh_h: float = 50.0
    max_rate_veh_h: float | None = None
    demand_duration_s: float = 135 * 60.0
    n_demand_intervals: int = 9
    peakedness: float = 2.0
    endogenous_trips: float = 11000.0
    exogenous_trips: float = 6000.0
    demand_scale: float | None = None
    episode_cap_s: float = 5 * 3600.0
    feeder_skew: float = 1.0
    skewed_side: str = "north"

    def __post_init__(self) -> None:
        _require(
            isinstance(self.site, (GridSite, ImportedSite)),
            "site",
            "a GridSite or an ImportedSite (perimeter_dual.core.imported_site.load_site)",
            self.site,
        )
        if self.name is None:
            object.__setattr__(self, "name", self.site.name)
        _require(isinstance(self.name, str) and bool(self.name), "name", "a non-empty string", self.name)
        if self.demand_scale is None:
            object.__setattr__(self, "demand_scale", _DEFAULT_SCALE[type(self.site)])
        if self.max_rate_veh_h is None and type(self.site) in _DEFAULT_MAX_RATE:
            object.__setattr__(self, "max_rate_veh_h", _DEFAULT_MAX_RATE[type(self.site)])
        _require(self.skewed_side in FEEDER_SIDES, "skewed_side", f"one of {', '.join(FEEDER_SIDES)}", self.skewed_side)
        # canonical values: 2 and 2.0 are one scenario (equal fingerprints, equal draws)
        canonical_numbers(self, _TEXT_FIELDS, _INT_FIELDS)
        _require(self.control_cycle_s > 0, "control_cycle_s", "> 0 s", self.control_cycle_s)
        _require(self.min_rate_veh_h > 0, "min_rate_veh_h", "> 0 veh/h", self.min_rate_veh_h)
        _require(
            self.max_rate_veh_h >= self.min_rate_veh_h,
            "max_rate_veh_h",
            f">= min_rate_veh_h ({self.min_rate_veh_h} veh/h); the lower bound is above the upper bound",
            self.max_rate_veh_h,
        )
        _require(self.demand_scale > 0, "demand_scale", "> 0", self.demand_scale)
        if isinstance(self.site, ImportedSite):
            self._check_imported_site()
            return
        _require(self.demand_duration_s > 0, "demand_duration_s", "> 0 s", self.demand_duration_s)
        _require(self.n_demand_intervals >= 1, "n_demand_intervals", ">= 1", self.n_demand_intervals)
        _require(0 < self.peakedness <= 100, "peakedness", "in (0, 100] (1 = flat profile)", self.peakedness)
        _require(self.endogenous_trips > 0, "endogenous_trips", "> 0 veh", self.endogenous_trips)
        _require(self.exogenous_trips > 0, "exogenous_trips", "> 0 veh", self.exogenous_trips)
        _require(self.demand_scale > 0, "demand_scale", "> 0", self.demand_scale)
        _require(
            self.total_trips >= 1,
            "demand_scale",
            f"large enough for one expected trip (at least {1 / (self.endogenous_trips + self.exogenous_trips):.3g})",
            self.demand_scale,
        )
        self._check_demand_fits_the_site()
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

    def _check_imported_site(self) -> None:
        """An imported site's demand is its trips scaled: the grid's demand fields keep their
        defaults, the trips are at least one and at most :data:`MAX_TOTAL_TRIPS`, and the episode
        cap covers the demand window."""
        for f in dataclasses.fields(self):
            if f.name in _GRID_DEMAND and getattr(self, f.name) != f.default:
                raise ValueError(
                    f"Scenario.{f.name} shapes the grid site's generated demand; an imported site's demand is its "
                    f"own trips (scale them with demand_scale): leave {f.name} at {f.default!r}; "
                    f"got {getattr(self, f.name)!r}"
                )
        if self.name == "study-5x5":  # the grid's default name: an imported site goes by its own
            object.__setattr__(self, "name", self.site.name)
        _require(
            self.control_cycle_s >= 1.0,
            "control_cycle_s",
            ">= 1 s (SUMO's step) on an imported site",
            self.control_cycle_s,
        )
        peak = self.site.demand_peak_per_15_min * self.demand_scale
        limit = MAX_STORAGES_PER_15_MIN * self.site.region_storage_veh
        _require(
            peak <= limit,
            "demand_scale",
            f"at most {limit / max(self.site.demand_peak_per_15_min, 1):.4g} on this site (its busiest 15 "
            f"minutes would bring {peak:.4g} trips, past {MAX_STORAGES_PER_15_MIN} x the region's storage of "
            f"{self.site.region_storage_veh:.0f} veh)",
            self.demand_scale,
        )
        trips = self.total_trips
        _require(
            1 <= trips <= MAX_TOTAL_TRIPS,
            "demand_scale",
            f"such that the site's {self.site.demand_vehicles} trips give 1 to {MAX_TOTAL_TRIPS:.0e} trips",
            self.demand_scale,
        )
        window = self.site.demand_duration_s
        _require(
            self.episode_cap_s >= window,
            "episode_cap_s",
            f">= the site's demand window ({window:g} s)",
            self.episode_cap_s,
        )

    def _check_demand_fits_the_site(self) -> None:
        """A demand no network of the site can take is refused with the largest scale allowed: the
        peak demand interval may bring at most :data:`MAX_STORAGES_PER_15_MIN` times the region's
        storage (at jam) per 15 minutes in expected trips, and the episode at most
        :data:`MAX_TOTAL_TRIPS` (every trip is drawn in memory)."""
        storage = self.site.region_storage_veh
        per_scale = self.endogenous_trips + self.exogenous_trips
        peak_trips_per_15_min = per_scale * self.peak_interval_share * 900.0 / self.demand_interval_s
        peak_limit = MAX_STORAGES_PER_15_MIN * storage / peak_trips_per_15_min
        _require(
            self.demand_scale <= peak_limit,
            "demand_scale",
            f"at most {peak_limit:.4g} on this site and demand profile (its peak demand interval would bring "
            f"{self.demand_scale * peak_trips_per_15_min:.4g} expected trips per 15 min, past "
            f"{MAX_STORAGES_PER_15_MIN} x the region's storage of {storage:g} veh at jam: no network of this "
            "site takes that)",
            self.demand_scale,
        )
        _require(
            self.total_trips <= MAX_TOTAL_TRIPS,
            "demand_scale",
            f"at most {MAX_TOTAL_TRIPS / per_scale:.4g} ({self.total_trips:.4g} expected trips; allowed: at most "
            f"{MAX_TOTAL_TRIPS:.0e} per episode, each drawn in memory)",
            self.demand_scale,
        )

    @property
    def peak_interval_share(self) -> float:
        """The share of the demand in its peak interval (the weights ``peakedness`` ** [0, 1, .., 0]
        over their sum, taken relative to the peak so that no weight overflows)."""
        n = self.n_demand_intervals
        exponents = [min(k, n - 1 - k) for k in range(n)]
        top = max(exponents)
        return 1.0 / sum(self.peakedness ** (e - top) for e in exponents)

    def feeder_demand_shares(self) -> tuple[float, ...]:
        """Each feeder's share of the exogenous demand, in feeder index order (they sum to 1)."""
        weights = [self.feeder_skew if side == self.skewed_side else 1.0 for side in self.site.feeder_sides()]
        total = sum(weights)
        return tuple(w / total for w in weights)

    # -- derived demand and control ---------------------------------------------------
    def rate_bounds_veh_h(self) -> tuple[np.ndarray, np.ndarray]:
        """The lower and upper metering rate of each meter [veh/h], in gate order: the scenario's
        bounds times each gate's weight (:attr:`site.meter_weights`: 1 on the grid)."""
        weights = np.asarray(self.site.meter_weights, dtype=float)
        return self.min_rate_veh_h * weights, self.max_rate_veh_h * weights

    @property
    def demand_interval_s(self) -> float:
        return self.demand_duration_s / self.n_demand_intervals

    @property
    def total_endogenous_trips(self) -> float:
        """Expected endogenous trips (inside -> inside) at this demand scale [veh]."""
        return self.endogenous_trips * self.demand_scale

    @property
    def total_exogenous_trips(self) -> float:
        """Expected exogenous trips (feeders -> inside) at this demand scale [veh] (an imported
        site: the vehicles its metered gates carried in the import's run, times the scale)."""
        if isinstance(self.site, ImportedSite):
            return sum(g.vehicles for g in self.site.metered_gates) * self.demand_scale
        return self.exogenous_trips * self.demand_scale

    @property
    def total_trips(self) -> float:
        """Expected trips of an episode [veh] (an imported site: its trips times the scale)."""
        if isinstance(self.site, ImportedSite):
            return self.site.demand_vehicles * self.demand_scale
        return self.total_endogenous_trips + self.total_exogenous_trips

    @property
    def n_control_cycles(self) -> int:
        """Control cycles until the episode cap."""
        return math.ceil(self.episode_cap_s / self.control_cycle_s - 1e-9)

    # -- identity ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Every field, the site's beside the settings (one flat object, as before the site had a
        type of its own), except those added after 0.2 while they hold the value every earlier
        scenario had (so that scenario's identity is unchanged). An imported site is one object under
        ``site``, beside the settings that apply to it."""
        if isinstance(self.site, ImportedSite):
            out = {"name": self.name, "site": self.site.to_dict()}
            out.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in _NOT_IMPORTED})
            return out
        out = {"name": self.name, **self.site.to_dict()}
        out.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("name", "site")})
        if self.feeder_skew == _ADDED_LATER["feeder_skew"]:
            for name in _ADDED_LATER:
                del out[name]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scenario:
        """The scenario of a :meth:`to_dict` object; unknown fields are refused with the allowed ones."""
        if not isinstance(data, dict):
            raise ValueError(f"a scenario must be a JSON object; got {type(data).__name__}")
        _check_known(data)
        if "site" in data:
            if not isinstance(data["site"], dict):
                raise ValueError(
                    "Scenario.site must be an imported site's object (kind, name, fingerprint, folder); "
                    f"got {data['site']!r:.80}"
                )
            grid = sorted(set(data) & set(GRID_FIELDS))
            if grid:
                raise ValueError(f"{grid} are fields of the grid site; this scenario's site is imported")
            return cls(**{**data, "site": _imported_site(data["site"])})
        site = GridSite(**{k: v for k, v in data.items() if k in GRID_FIELDS})
        return cls(site=site, **{k: v for k, v in data.items() if k not in GRID_FIELDS})

    def replace(self, **changes: Any) -> Scenario:
        """A variant of this scenario (a site field changes the site); unknown fields are refused,
        values validated."""
        _check_known(changes)
        site_changes = {k: v for k, v in changes.items() if k in GRID_FIELDS}
        rest = {k: v for k, v in changes.items() if k not in GRID_FIELDS}
        if site_changes and isinstance(rest.get("site", self.site), ImportedSite):
            raise ValueError(
                f"{sorted(site_changes)} are fields of the grid site; this scenario's site is imported "
                "(change it with `perimeter-dual network import`)"
            )
        if site_changes:
            rest["site"] = dataclasses.replace(rest.get("site", self.site), **site_changes)
        if "name" not in rest and self.name == self.site.name:  # the site's name follows the site
            rest["name"] = None
        return dataclasses.replace(self, **rest)

    def fingerprint(self) -> str:
        """A content hash of every field (hex, 16 chars): identifies results and calibrations."""
        identity = self.to_dict()
        if isinstance(self.site, ImportedSite):  # where its folder lies is not what the site is
            identity["site"] = {k: v for k, v in identity["site"].items() if k != "directory"}
        canonical = json.dumps(identity, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]


_NOT_IMPORTED = ("name", "site", *_GRID_DEMAND)


def _imported_site(data: dict[str, Any]) -> ImportedSite:
    """The imported site a scenario's dict names: loaded from its folder and checked to be the one
    the dict was made on."""
    if data.get("kind") != "imported" or not isinstance(data.get("directory"), str):
        raise ValueError(f"Scenario.site must name an imported site's kind and folder; got {data!r}")
    site = load_site(data["directory"])
    if site.fingerprint() != data.get("fingerprint"):
        raise ValueError(
            f"Scenario.site: the site in {data['directory']} is not the one this scenario was made on "
            f"(fingerprint {site.fingerprint()}, recorded {data.get('fingerprint')})"
        )
    return site


def _known_fields() -> list[str]:
    return sorted({f.name for f in dataclasses.fields(Scenario)} | set(GRID_FIELDS))


def _check_known(data: dict[str, Any]) -> None:
    unknown = sorted(set(data) - set(_known_fields()))
    if unknown:
        raise ValueError(f"unknown scenario field(s) {unknown}; allowed: {_known_fields()}")


DEFAULT_SCENARIO = Scenario()
