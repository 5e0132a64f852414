"""A site partition's multi-region macro model, calibrated from its SUMO loading runs (issue 35).

From :func:`calibration.regions_mfd.measure_regions_mfd`'s runs:

- each region's MFD G_i(N_i) (trips leaving the region, to another region, out of the network
  or arriving, per hour, against Edie's accumulation), cubic or trapezoid, chosen by the
  held-out seed's RMSE (:func:`calibration.fit.fit_all`); its trip length inside from the
  distance driven per visit; its jam accumulation at its car lanes' storage, the receiving
  limit starting at half of it; each outer gate's and its inner origins' entry capacity from
  the largest entries seen (as a single site region's, :mod:`calibration.site_calibrate`);
- each boundary's capacity from the largest flow seen across it (x 1.25, at least 300 veh/h per
  boundary edge);
- the demand: every trip of the scale-1 runs (mean over their seeds), binned in
  ``demand_bin_s`` by when it first entered a region, split by where (an outer gate, or its
  origin region's inner origins) and by the region it was in last.

Routes between regions are the partition's (fewest region hops). The result is a
:class:`RegionsCalibration` with :meth:`plant`; its dict records the partition's fingerprint and
:meth:`from_dict` refuses another partition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.fit import choose_model, fit_all
from calibration.regions_mfd import RegionsMFD
from calibration.site_calibrate import _samples
from macro.mfd import mfd_from_dict
from macro.ntm import RegionModel
from macro.regions import RegionNetwork
from macro.regions_plant import RegionDemand, RegionsPlant
from micro.partition_loading import DEPARTED_INSIDE, outer_gate_order

__all__ = ["RegionsCalibration", "calibrate_regions"]

_FORMS = ("cubic", "trapezoid")
_BOUNDARY_HEADROOM = 1.25
_MIN_BOUNDARY_VEH_H_PER_EDGE = 300.0


@dataclass(frozen=True)
class RegionsCalibration:
    """The calibrated regions, boundaries and demand of one partition (see the module docstring)."""

    partition_fingerprint: str
    network: RegionNetwork
    demand: RegionDemand
    cycle_s: float
    fits: tuple[dict[str, Any], ...]

    def plant(self, *, demand_scale: float = 1.0, noise_sigma: float = 0.0, u_bounds=(0.1, 1.0)) -> RegionsPlant:
        """The multi-region macro plant of the partition at ``demand_scale`` (12 s sub-steps)."""
        if not (isinstance(demand_scale, (int, float)) and np.isfinite(demand_scale) and demand_scale > 0):
            raise ValueError(f"demand_scale must be a finite number > 0; got {demand_scale!r}")
        d = self.demand
        demand = RegionDemand(d.times_s, d.inner_veh_h * demand_scale, d.gate_veh_h * demand_scale, noise_sigma)
        substep = 12.0 if (self.cycle_s / 12.0).is_integer() else self.cycle_s
        return RegionsPlant(
            self.network, demand, cycle_s=self.cycle_s, substep_s=substep, max_duration_s=d.end_s + 4 * 3600.0,
            u_bounds=u_bounds,
        )  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        net = self.network
        return {
            "partition_fingerprint": self.partition_fingerprint,
            "regions": [{"name": n, "model": m.to_dict()} for n, m in zip(net.names, net.regions)],
            "boundaries": [list(b) for b in net.boundaries],
            "boundary_capacity_veh_h": list(net.boundary_capacity_veh_h),
            "next_region": [list(r) for r in net.next_region],
            "gate_regions": list(net.gate_regions),
            "demand": {
                "times_s": self.demand.times_s.tolist(),
                "inner_veh_h": self.demand.inner_veh_h.tolist(),
                "gate_veh_h": self.demand.gate_veh_h.tolist(),
            },
            "cycle_s": self.cycle_s,
            "fits": list(self.fits),
        }

    @classmethod
    def from_dict(cls, doc: dict[str, Any], partition_fingerprint: str) -> RegionsCalibration:
        """The calibration ``doc`` holds; one line when it is of another partition."""
        if doc.get("partition_fingerprint") != partition_fingerprint:
            raise ValueError(
                f"a calibration of another partition ({str(doc.get('partition_fingerprint'))[:12]}); "
                f"this partition is {partition_fingerprint[:12]}: calibrate it with `regions calibrate`"
            )
        network = RegionNetwork(
            regions=tuple(RegionModel.from_dict(r["model"]) for r in doc["regions"]),
            names=tuple(r["name"] for r in doc["regions"]),
            boundaries=tuple(tuple(b) for b in doc["boundaries"]),
            boundary_capacity_veh_h=tuple(doc["boundary_capacity_veh_h"]),
            next_region=tuple(tuple(r) for r in doc["next_region"]),
            gate_regions=tuple(doc["gate_regions"]),
        )
        d = doc["demand"]
        demand = RegionDemand(np.array(d["times_s"]), np.array(d["inner_veh_h"]), np.array(d["gate_veh_h"]))
        return cls(partition_fingerprint, network, demand, float(doc["cycle_s"]), tuple(doc["fits"]))


def _region_model(name: str, runs: list[Any], heldout_seed: int, storage_veh: float) -> tuple[RegionModel, dict]:
    samples = _samples(runs)
    held = [f"{r.scale:g}/{r.seed}" for r in runs if r.seed == heldout_seed]
    results = fit_all(samples, held, forms=_FORMS)
    best = choose_model(results)
    gate_peak = max((max(map(max, r.gate_inflow_veh_h), default=0.0) for r in runs), default=0.0)
    other = [inflow - sum(gates) for r in runs for inflow, gates in zip(r.inflow_veh_h, r.gate_inflow_veh_h)]
    model = RegionModel(
        mfd=best.mfd,
        trip_length_km=samples.trip_length_km if np.isfinite(samples.trip_length_km) else 0.5,
        jam_accumulation_veh=storage_veh,
        receiving_onset_veh=0.5 * storage_veh,
        entry_capacity_veh_h=max(gate_peak, 600.0),
        inner_entry_capacity_veh_h=max(1.5 * max(other, default=0.0), 1000.0),
        provenance=f"region {name!r}: {best.form} fitted to {len(runs)} SUMO loading runs, seed {heldout_seed} out",
    )
    fit = {
        "region": name,
        "chosen_form": best.form,
        "forms": {r.form: {"heldout_rmse_veh_h": r.heldout_rmse_veh_h, "r2": r.r2} for r in results},
        "critical_accumulation_veh": float(best.critical_accumulation_veh),
        "capacity_veh_h": float(best.capacity_veh_h),
        "mfd": mfd_from_dict(best.mfd.to_dict()).to_dict(),
    }
    return model, fit


def _boundary_capacities(mfd: RegionsMFD) -> list[float]:
    """Per boundary: the largest flow across it in any cycle of any run (its edges are the first
    gates of the receiving region's runs, in boundary order), with headroom."""
    part = mfd.partition
    capacities = []
    for i, h, edges in part.boundaries:
        into_h = [b for b in part.boundaries if b[1] == h]
        start = sum(len(b[2]) for b in into_h[: into_h.index((i, h, edges))])
        peak = max(
            (sum(cycle[start : start + len(edges)]) for run in mfd.runs[h] for cycle in run.gate_inflow_veh_h),
            default=0.0,
        )
        capacities.append(max(_BOUNDARY_HEADROOM * peak, _MIN_BOUNDARY_VEH_H_PER_EDGE * len(edges)))
    return capacities


def _demand(mfd: RegionsMFD, bin_s: float) -> RegionDemand:
    """The scale-1 runs' trips, binned (mean over seeds) into OD flows [veh/h] from the window's start."""
    runs = [run for (scale, _), run in mfd.loading.items() if scale == 1.0]
    if not runs:
        raise ValueError("the loading runs have no run at scale 1: the demand is measured there")
    k, n_gates = mfd.partition.k, len(outer_gate_order(mfd.partition))
    begin, end = mfd.site.demand_window_s
    n_bins = int(np.ceil((end - begin) / bin_s)) + 1
    inner, gate = np.zeros((n_bins + 1, k, k)), np.zeros((n_bins + 1, n_gates, k))
    for run in runs:
        for t in run.trips:
            b = min(max(int((t.entered_s - begin) // bin_s), 0), n_bins - 1)
            if t.gate == DEPARTED_INSIDE:
                inner[b, t.origin, t.destination] += 1
            else:
                gate[b, t.gate, t.destination] += 1
    per_h = 3600.0 / bin_s / len(runs)
    times = np.arange(n_bins + 1) * bin_s
    return RegionDemand(times, inner * per_h, gate * per_h)


def calibrate_regions(
    mfd: RegionsMFD, *, heldout_seed: int | None = None, demand_bin_s: float = 300.0
) -> RegionsCalibration:
    """The partition's multi-region macro model from its loading runs (see the module docstring)."""
    part = mfd.partition
    seeds = sorted({r.seed for r in mfd.runs[0]})
    if len(seeds) < 2:
        raise ValueError(f"calibrating regions needs loading runs of at least 2 seeds (one held out); got {seeds}")
    heldout = seeds[-1] if heldout_seed is None else heldout_seed
    if heldout not in seeds:
        raise ValueError(f"the held-out seed {heldout} is not among the loading runs' seeds {seeds}")
    if any(h < 0 for row in part.next_region for h in row):
        raise ValueError("some region cannot reach another through the regions (next_region holds -1): merge them")
    models, fits = [], []
    for region, runs in zip(part.regions, mfd.runs):
        model, fit = _region_model(region.name, list(runs), heldout, region.storage_veh)
        models.append(model)
        fits.append(fit)
    gate_regions = [r for r, gates in enumerate(part.outer_gates) for _ in gates]
    network = RegionNetwork(
        regions=tuple(models),
        names=tuple(r.name for r in part.regions),
        boundaries=tuple((i, h) for i, h, _ in part.boundaries),
        boundary_capacity_veh_h=tuple(_boundary_capacities(mfd)),
        next_region=part.next_region,
        gate_regions=tuple(gate_regions),
    )
    cycle = mfd.runs[0][0].cycle_s
    return RegionsCalibration(part.fingerprint(), network, _demand(mfd, demand_bin_s), cycle, tuple(fits))
