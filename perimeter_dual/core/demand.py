"""The demand definition, written once for both plants and the future-demand state.

Demand is piecewise constant over ``n_demand_intervals`` equal intervals with weights
``r ** [0, 1, .., 4, .., 1, 0]`` (r = peakedness), applied to both the endogenous
(inside -> inside, q22) and the exogenous (feeders -> inside, q12) totals; q11 = q21 = 0.
Every OD pair has the same share in each interval.

OD classes are indexed in the fixed order :data:`OD_CLASSES` = ("11", "12", "21", "22").
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.site_demand import site_trips

__all__ = [
    "ENDOGENOUS",
    "EXOGENOUS",
    "OD_CLASSES",
    "DemandProfile",
    "Trips",
    "interval_weights",
    "replication_rng",
    "sample_trips",
]

OD_CLASSES: tuple[str, ...] = ("11", "12", "21", "22")
#: Trip kind codes used in :class:`Trips`.
EXOGENOUS = 1  # feeder origin -> inner destination (q12)
ENDOGENOUS = 2  # inner origin -> inner destination (q22)


def interval_weights(n_intervals: int, peakedness: float) -> np.ndarray:
    """Weights r^[0, 1, .., k, .., 1, 0] of the demand intervals (not normalised)."""
    if n_intervals < 1:
        raise ValueError(f"n_intervals must be >= 1; got {n_intervals}")
    if not peakedness > 0:
        raise ValueError(f"peakedness must be > 0; got {peakedness}")
    k = np.arange(n_intervals)
    exponent = np.minimum(k, n_intervals - 1 - k)
    return float(peakedness) ** exponent.astype(float)


def replication_rng(scenario: Scenario, seed: int, stream: str) -> np.random.Generator:
    """The random generator of one replication: seeded from the scenario, the seed and a stream.

    Streams keep independent draws apart (trips, MFD scatter, routing...), so adding a draw to
    one of them never changes another.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer; got {seed!r}")
    digest = hashlib.sha256(f"{scenario.fingerprint()}/{stream}".encode()).digest()
    key = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]
    return np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=key))


@dataclass(frozen=True)
class DemandProfile:
    """Demand rates q_ij(t) [veh/s], cumulative demand and future demand of a scenario."""

    scenario: Scenario

    @property
    def weights(self) -> np.ndarray:
        s = self.scenario
        w = interval_weights(s.n_demand_intervals, s.peakedness)
        return w / w.sum()

    @property
    def interval_edges_s(self) -> np.ndarray:
        s = self.scenario
        return np.linspace(0.0, s.demand_duration_s, s.n_demand_intervals + 1)

    def interval_totals(self) -> np.ndarray:
        """Expected trips per interval and OD class [veh], shape (n_intervals, 4)."""
        s = self.scenario
        totals = np.zeros((s.n_demand_intervals, len(OD_CLASSES)))
        totals[:, OD_CLASSES.index("12")] = self.weights * s.total_exogenous_trips
        totals[:, OD_CLASSES.index("22")] = self.weights * s.total_endogenous_trips
        return totals

    def rates(self, t_s: np.ndarray | float) -> np.ndarray:
        """q_ij(t) [veh/s] for each OD class, shape (..., 4); zero outside the profile."""
        t = np.asarray(t_s, dtype=float)
        s = self.scenario
        idx = np.floor(t / s.demand_interval_s).astype(int)
        inside = (t >= 0) & (idx < s.n_demand_intervals)
        per_interval = self.interval_totals() / s.demand_interval_s
        out = per_interval[np.clip(idx, 0, s.n_demand_intervals - 1)]
        return np.where(inside[..., None], out, 0.0)

    def cumulative(self, t_s: np.ndarray | float) -> np.ndarray:
        """Expected trips generated in [0, t] [veh] for each OD class, shape (..., 4)."""
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self.scenario.demand_duration_s)
        edges = self.interval_edges_s
        cum_at_edges = np.vstack([np.zeros(len(OD_CLASSES)), np.cumsum(self.interval_totals(), axis=0)])
        return np.stack([np.interp(t, edges, cum_at_edges[:, j]) for j in range(len(OD_CLASSES))], axis=-1)

    def future_demand(self, t_s: np.ndarray | float, horizon_s: float | None = None) -> np.ndarray:
        """n_ij(t) = integral of q_ij over [t, t + T] [veh], shape (..., 4).

        ``horizon_s`` defaults to the control cycle T.
        """
        horizon = self.scenario.control_cycle_s if horizon_s is None else float(horizon_s)
        if not horizon >= 0:
            raise ValueError(f"horizon_s must be >= 0; got {horizon_s}")
        t = np.asarray(t_s, dtype=float)
        return self.cumulative(t + horizon) - self.cumulative(t)

    def peak_future_demand(self) -> np.ndarray:
        """The largest n_ij over the profile [veh] per OD class: the scale of the 6D state."""
        return self.interval_totals().max(axis=0) / self.scenario.demand_interval_s * self.scenario.control_cycle_s


@dataclass(frozen=True)
class Trips:
    """Sampled trips of one replication (sorted by departure time unless drawn with sort=False).

    ``depart_s``: generation time [s]. ``kind``: :data:`EXOGENOUS` or :data:`ENDOGENOUS`.
    ``origin``: feeder index (exogenous) or inner OD point index (endogenous).
    ``destination``: inner OD point index.
    """

    depart_s: np.ndarray
    kind: np.ndarray
    origin: np.ndarray
    destination: np.ndarray

    def __len__(self) -> int:
        return int(self.depart_s.shape[0])

    @property
    def n_exogenous(self) -> int:
        return int(np.count_nonzero(self.kind == EXOGENOUS))

    @property
    def n_endogenous(self) -> int:
        return int(np.count_nonzero(self.kind == ENDOGENOUS))

    def counts_per_bin(self, bin_s: float, n_bins: int, n_feeders: int) -> tuple[np.ndarray, np.ndarray]:
        """Trips generated per time bin: (endogenous (n_bins,), exogenous per feeder (n_bins, n_feeders))."""
        b = np.minimum((self.depart_s // bin_s).astype(int), n_bins - 1)
        endo = self.kind == ENDOGENOUS
        endogenous = np.bincount(b[endo], minlength=n_bins).astype(float)
        flat = b[~endo] * n_feeders + self.origin[~endo]
        exogenous = np.bincount(flat, minlength=n_bins * n_feeders).astype(float).reshape(n_bins, n_feeders)
        return endogenous, exogenous


def _feeder_origins(scenario: Scenario, rng: np.random.Generator, size: int) -> np.ndarray:
    """Feeder indices of ``size`` exogenous trips: uniform, or by the scenario's feeder shares
    when its demand is skewed (a uniform scenario keeps the draws it always had)."""
    if scenario.feeder_skew == 1.0:
        return rng.integers(0, scenario.site.n_feeders, size=size)
    return rng.choice(scenario.site.n_feeders, size=size, p=np.asarray(scenario.feeder_demand_shares()))


def sample_trips(scenario: Scenario, seed: int, *, sort: bool = True) -> Trips:
    """Draw the trips of one replication from the demand definition.

    The number of trips of each interval and OD class is Poisson with the profile's mean (so
    totals vary by about 1% across seeds at the study's demand, as in the study); departure
    times are uniform inside the interval; origins and destinations are uniform over the OD
    points (an endogenous trip never ends where it starts), except that an exogenous trip's
    feeder follows :meth:`Scenario.feeder_demand_shares` (uniform unless the demand is skewed).
    ``sort=False`` skips sorting by departure time (the same trips, in draw order: enough for
    binning). An imported site's trips are its own, scaled by a seeded draw
    (:func:`perimeter_dual.core.site_demand.site_trips`).
    """
    if isinstance(scenario.site, ImportedSite):
        return site_trips(scenario.site, scenario.demand_scale, seed)
    rng = replication_rng(scenario, seed, "trips")
    profile = DemandProfile(scenario)
    edges = profile.interval_edges_s
    counts = rng.poisson(profile.interval_totals())
    depart, kind = [], []
    for j, code in ((OD_CLASSES.index("12"), EXOGENOUS), (OD_CLASSES.index("22"), ENDOGENOUS)):
        n = counts[:, j]
        start = np.repeat(edges[:-1], n)
        depart.append(start + rng.uniform(0.0, scenario.demand_interval_s, size=start.shape[0]))
        kind.append(np.full(start.shape[0], code, dtype=np.int8))
    depart_s = np.concatenate(depart)
    kinds = np.concatenate(kind)
    n_inner = scenario.site.n_inner_od_points
    origin = np.where(
        kinds == EXOGENOUS,
        _feeder_origins(scenario, rng, kinds.shape[0]),
        rng.integers(0, n_inner, size=kinds.shape[0]),
    )
    # Endogenous destinations: uniform over the other n_inner - 1 points.
    raw = rng.integers(0, n_inner - 1, size=kinds.shape[0])
    endogenous_destination = raw + (raw >= origin)
    destination = np.where(kinds == ENDOGENOUS, endogenous_destination, rng.integers(0, n_inner, size=kinds.shape[0]))
    if not sort:
        return Trips(
            depart_s=depart_s, kind=kinds, origin=origin.astype(np.int32), destination=destination.astype(np.int32)
        )
    order = np.argsort(depart_s, kind="stable")
    return Trips(
        depart_s=depart_s[order],
        kind=kinds[order],
        origin=origin[order].astype(np.int32),
        destination=destination[order].astype(np.int32),
    )
