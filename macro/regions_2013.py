"""The two-region system of Geroliminis, Haddad and Ramezani (2013), "Optimal perimeter control
for two urban regions with macroscopic fundamental diagrams: a model predictive approach",
IEEE T-ITS 14(1), 348-359: the known answer of the multi-region model.

Both regions have the paper's MFD, G(n) = 1.4877e-7 n^3 - 2.9815e-3 n^2 + 15.0912 n [veh/h]
(capacity about 6.3 veh/s near n = 3,400 veh) and its jam accumulation of 10,000 veh; the two
boundary controls u_12 and u_21 lie in [0.1, 0.9]; the model steps at the paper's sampling time
of 60 s. The paper's model has no receiving limit but n_i <= n_i,jam: here a region accepts
everything up to 9,000 veh and nothing at 10,000 (the receiving fraction of
:class:`macro.ntm.RegionModel`), and the inner origins insert without limit, so the demand
enters as the paper's q_ij do.

The demand profiles (q_11, q_12, q_21, q_22: piecewise linear, 0.25 veh/s at the ends, peaks
of 0.9, 3.25, 1.2 and 1.5 veh/s) and the initial state (n_11 = n_12 = 2,700, n_21 = n_22 =
2,000 veh: region 1 congested, region 2 near critical) are the paper's congested example as
the public do-mpc implementation of the paper reads them (the paper itself was not at hand
offline, see docs/regions.md); demand stops at 120 min and the episode runs until every trip
has ended.
"""

from __future__ import annotations

import numpy as np

from macro.mfd import GEROLIMINIS_2013
from macro.ntm import RegionModel
from macro.regions import RegionNetwork
from macro.regions_plant import RegionDemand, RegionsPlant

__all__ = ["U_BOUNDS", "two_region_2013_demand", "two_region_2013_network", "two_region_2013_plant"]

#: The paper's bounds on u_12 and u_21.
U_BOUNDS = (0.1, 0.9)
_JAM_VEH = 10000.0
_CAPACITY_VEH_H = 30000.0  # above any flow of the example (a boundary passes at most 0.9 G < 21,000 veh/h)


def two_region_2013_network() -> RegionNetwork:
    """Region 1 and region 2 of the paper, with one boundary each way."""
    model = RegionModel(
        mfd=GEROLIMINIS_2013,
        trip_length_km=1.0,
        jam_accumulation_veh=_JAM_VEH,
        receiving_onset_veh=0.9 * _JAM_VEH,
        entry_capacity_veh_h=_CAPACITY_VEH_H,
        inner_entry_capacity_veh_h=_CAPACITY_VEH_H,
        provenance="Geroliminis, Haddad and Ramezani (2013), IEEE T-ITS 14(1): the MFD of both regions",
    )
    return RegionNetwork(
        regions=(model, model),
        names=("region 1", "region 2"),
        boundaries=((0, 1), (1, 0)),
        boundary_capacity_veh_h=(_CAPACITY_VEH_H, _CAPACITY_VEH_H),
        next_region=((0, 1), (0, 1)),
    )


def _profile(knots_min: list[float], values_veh_s: list[float], grid_min: np.ndarray) -> np.ndarray:
    return np.interp(grid_min, knots_min, values_veh_s) * 3600.0


def two_region_2013_demand(noise_sigma: float = 0.0) -> RegionDemand:
    """q_11, q_12, q_21, q_22 [veh/h], piecewise linear over 120 min (see the module docstring)."""
    grid = np.array(sorted({0, 3, 5, 15, 22, 30, 37, 45, 50, 55, 57, 60, 120}), dtype=float)
    q11 = _profile([0, 5, 22, 37, 55, 120], [0.25, 0.25, 0.9, 0.9, 0.25, 0.25], grid)
    q12 = _profile([0, 3, 50, 60, 120], [0.25, 3.25, 3.25, 0.25, 0.25], grid)
    q21 = _profile([0, 5, 30, 55, 60, 120], [0.25, 0.25, 1.2, 1.2, 0.25, 0.25], grid)
    q22 = _profile([0, 3, 15, 45, 57, 120], [0.25, 0.25, 1.5, 1.5, 0.25, 0.25], grid)
    inner = np.stack([np.array([[a, b], [c, d]]) for a, b, c, d in zip(q11, q12, q21, q22)])
    return RegionDemand(
        times_s=grid * 60.0, inner_veh_h=inner, gate_veh_h=np.zeros((grid.size, 0, 2)), noise_sigma=noise_sigma
    )


def two_region_2013_plant(noise_sigma: float = 0.0) -> RegionsPlant:
    """The paper's system as a :class:`~macro.regions_plant.RegionsPlant` (60 s cycle and step)."""
    return RegionsPlant(
        two_region_2013_network(),
        two_region_2013_demand(noise_sigma),
        initial_accumulation_veh=[[2700.0, 2700.0], [2000.0, 2000.0]],
        cycle_s=60.0,
        substep_s=60.0,
        max_duration_s=6 * 3600.0,
        u_bounds=U_BOUNDS,
    )
