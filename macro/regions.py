"""The multi-region network transmission model: k regions, each with its MFD, the vehicles in
region i bound for region j (n_ij), transfers across the boundaries between regions, and
metered gates on the outer perimeter.

The transition :func:`regions_substep` is written once, in operations that numpy and CasADi both
evaluate (:mod:`macro.ops`): the multi-region plant steps it batched over many episodes, the
multi-region MPC optimises over it. Per region it is the single-region NTM of
:mod:`macro.ntm` (the same receiving fraction, inner entry, meter inflow and trip completion of
the region's :class:`~macro.ntm.RegionModel`, hysteresis included), with the region's outflow
split by destination; with one region it *is* :func:`macro.ntm.ntm_substep`
(``tests/test_regions.py`` checks it to the last bit on random states).

In one sub-step of dt, with N_i = sum_j n_ij and G_i the region's trip completion [veh/h]:

- outflow demand of the trips in i bound for j: M_ij = G_i(N_i) dt n_ij / N_i (Geroliminis,
  Haddad and Ramezani 2013, IEEE T-ITS 14(1));
- trips bound for i complete: min(M_ii, n_ii);
- trips bound for j != i move to the next region h on their route (``next_region[i][j]``)
  across the boundary (i, h): u_ih M_ij (at most n_ij), where u_ih in [0, 1] is the boundary's
  control (the share of the transfer demand let through; 1 for an uncontrolled boundary), all
  of it scaled down together when it exceeds what region h accepts, f_h(N_h) C_ih dt, with f_h
  the receiving fraction of region h and C_ih the boundary's capacity [veh/h]; what is not let
  through stays in region i (waiting at the boundary, inside i, as in the 2013 model);
- endogenous trips generated in i enter from its inner origins as in the single-region NTM
  (a backlog b_ij waits outside the network), exogenous trips queue at the perimeter gate of
  their region (q_gj) and enter at the gate's rate, both under f_i(N_i) and split by
  destination in proportion to what waits.

Vehicle-hours inside count sum_ij n_ij; outside, the gate queues and the backlogs.

Shapes with numpy: every per-region quantity is a list over regions of arrays (B,); n, the
backlogs and the endogenous arrivals are lists of lists [i][j] of (B,); the gate queues,
exogenous arrivals and gate rates of region i are lists over j of (B, G_i) (rates: one (B, G_i)
array per region). With CasADi the same lists hold scalars and column vectors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from macro.ntm import RegionModel, StackedRegionModel
from macro.ops import NUMPY_OPS, ArrayOps

__all__ = [
    "RegionNetwork",
    "RegionsStep",
    "regions_substep",
]

#: Below this many vehicles a share of a total is taken against this floor (no 0 / 0).
_SHARE_FLOOR_VEH = 1e-12


@dataclass(frozen=True)
class RegionNetwork:
    """k regions and the boundaries between them.

    ``regions``: one :class:`~macro.ntm.RegionModel` per region. ``names``: one per region.
    ``boundaries``: the directed boundaries (i, h) a trip may cross from region i into region h.
    ``boundary_capacity_veh_h``: what each boundary passes at most when the receiving region is
    below its receiving onset [veh/h], one per boundary. ``next_region``: k x k, the region a trip
    in region i bound for region j enters next (``next_region[i][i] == i``); each hop must be a
    boundary and every route must reach its destination. ``gate_regions``: for each metered
    gate on the outer perimeter, the region it feeds (none: no outer gates).
    """

    regions: tuple[RegionModel, ...]
    names: tuple[str, ...]
    boundaries: tuple[tuple[int, int], ...]
    boundary_capacity_veh_h: tuple[float, ...]
    next_region: tuple[tuple[int, ...], ...]
    gate_regions: tuple[int, ...] = ()
    _gates_of: tuple[tuple[int, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "regions", tuple(self.regions))
        object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        object.__setattr__(self, "boundaries", tuple((int(i), int(h)) for i, h in self.boundaries))
        object.__setattr__(self, "boundary_capacity_veh_h", tuple(float(c) for c in self.boundary_capacity_veh_h))
        object.__setattr__(self, "next_region", tuple(tuple(int(h) for h in row) for row in self.next_region))
        object.__setattr__(self, "gate_regions", tuple(int(r) for r in self.gate_regions))
        self._check_regions()
        self._check_boundaries()
        self._check_routes()
        gates = tuple(tuple(g for g, r in enumerate(self.gate_regions) if r == i) for i in range(self.k))
        object.__setattr__(self, "_gates_of", gates)

    @property
    def k(self) -> int:
        """The number of regions."""
        return len(self.regions)

    def gates_of(self, region: int) -> tuple[int, ...]:
        """The outer gates (their indices in ``gate_regions``) that feed ``region``."""
        return self._gates_of[region]

    def boundary_index(self, i: int, h: int) -> int:
        """The index of the directed boundary (i, h) in ``boundaries``."""
        return self.boundaries.index((i, h))

    def _check_regions(self) -> None:
        if not self.regions:
            raise ValueError("RegionNetwork.regions: need at least one region")
        for r, model in enumerate(self.regions):
            if not isinstance(model, RegionModel):
                raise ValueError(f"RegionNetwork.regions[{r}] must be a RegionModel; got {type(model).__name__}")
        if len(self.names) != self.k or len(set(self.names)) != self.k:
            raise ValueError(f"RegionNetwork.names: need {self.k} distinct names, one per region; got {self.names}")
        for g, r in enumerate(self.gate_regions):
            if not 0 <= r < self.k:
                raise ValueError(f"RegionNetwork.gate_regions[{g}] = {r} is no region (0..{self.k - 1})")

    def _check_boundaries(self) -> None:
        if len(set(self.boundaries)) != len(self.boundaries):
            raise ValueError(f"RegionNetwork.boundaries: a boundary is listed twice in {self.boundaries}")
        for b, (i, h) in enumerate(self.boundaries):
            if not (0 <= i < self.k and 0 <= h < self.k) or i == h:
                raise ValueError(
                    f"RegionNetwork.boundaries[{b}] = ({i}, {h}): need two different regions of 0..{self.k - 1}"
                )
        if len(self.boundary_capacity_veh_h) != len(self.boundaries):
            raise ValueError(
                f"RegionNetwork.boundary_capacity_veh_h: need one per boundary ({len(self.boundaries)}); "
                f"got {len(self.boundary_capacity_veh_h)}"
            )
        for b, c in enumerate(self.boundary_capacity_veh_h):
            if not (math.isfinite(c) and c > 0):
                raise ValueError(f"RegionNetwork.boundary_capacity_veh_h[{b}] must be a finite number > 0; got {c}")

    def _check_routes(self) -> None:
        k = self.k
        if len(self.next_region) != k or any(len(row) != k for row in self.next_region):
            raise ValueError(f"RegionNetwork.next_region must be {k} x {k} (region i, destination j)")
        hops = set(self.boundaries)
        for i in range(k):
            if self.next_region[i][i] != i:
                raise ValueError(f"RegionNetwork.next_region[{i}][{i}] must be {i} (a trip bound for its region stays)")
            for j in range(k):
                seen, here = [i], i
                while here != j:
                    nxt = self.next_region[here][j]
                    if (here, nxt) not in hops:
                        raise ValueError(
                            f"RegionNetwork.next_region[{here}][{j}] = {nxt}: ({here}, {nxt}) is not a boundary"
                        )
                    if nxt in seen:
                        raise ValueError(f"RegionNetwork.next_region: the route from {i} to {j} loops ({[*seen, nxt]})")
                    seen.append(nxt)
                    here = nxt


@dataclass(frozen=True)
class RegionsStep:
    """One sub-step's result; counts in vehicles over the sub-step, lists as in the module
    docstring. ``transfer_veh[b]``: what crossed boundary b; ``completed_veh[i]``: trips that
    ended in region i."""

    accumulation_veh: list[list[Any]]
    gate_queue_veh: list[list[Any]]
    inner_backlog_veh: list[list[Any]]
    gate_inflow_veh: list[Any]
    inner_entered_veh: list[Any]
    completed_veh: list[Any]
    transfer_veh: list[Any]
    trip_completion_veh_h: list[Any]
    vehicle_hours_inside: Any
    vehicle_hours_outside: Any
    peak_accumulation_veh: list[Any] | None = None


def _share(part: Any, total: Any, ops: ArrayOps) -> Any:
    """part / total, with total floored (no 0 / 0; part / part is exactly 1 above the floor)."""
    return part / ops.maximum(total, _SHARE_FLOOR_VEH)


def _region_entries(
    model: RegionModel | StackedRegionModel,
    accepted: Any,
    backlog: list[Any],
    waiting: list[Any],
    gate_rate_veh_h: Any,
    dt_h: float,
    n_now: Any,
    ops: ArrayOps,
) -> tuple[list[Any], list[Any]]:
    """What enters the region in the sub-step, by destination: from its inner origins (the
    backlog, as :func:`macro.ntm.ntm_substep`) and through its outer gates (per gate)."""
    total_backlog = _sum(backlog)
    inner_accepted = accepted if model.receiving_structure == "shared" else model.inner_receiving_fraction(n_now, ops)
    entered = ops.minimum(total_backlog, inner_accepted * (model.inner_entry_capacity_veh_h * dt_h))
    # each destination's share, never more than waits for it: a share computed in floating point
    # may pass a hair more than waits, and a negative remainder would grow (exact with one destination)
    inner = [ops.minimum(entered * _share(b, total_backlog, ops), b) for b in backlog]
    if gate_rate_veh_h is None:
        return inner, []
    total_waiting = _sum(waiting)
    gate_share = ops.per_meter(accepted * (model.entry_capacity_veh_h * dt_h))
    inflow = ops.minimum(total_waiting, ops.minimum(gate_rate_veh_h * dt_h, gate_share))
    return inner, [ops.minimum(inflow * _share(w, total_waiting, ops), w) for w in waiting]


def _sum(values: Sequence[Any]) -> Any:
    """values[0] + values[1] + ... (one value: itself, exactly)."""
    total = values[0]
    for v in values[1:]:
        total = total + v
    return total


def regions_substep(
    accumulation_veh: Sequence[Sequence[Any]],
    gate_queue_veh: Sequence[Sequence[Any]],
    inner_backlog_veh: Sequence[Sequence[Any]],
    endogenous_arrivals_veh: Sequence[Sequence[Any]],
    exogenous_arrivals_veh: Sequence[Sequence[Any]],
    gate_rate_veh_h: Sequence[Any],
    boundary_control: Sequence[Any],
    dt_s: float,
    network: RegionNetwork,
    models: Sequence[RegionModel | StackedRegionModel] | None = None,
    ops: ArrayOps = NUMPY_OPS,
    completion_factor: Sequence[Any] | None = None,
    peak_accumulation_veh: Sequence[Any] | None = None,
) -> RegionsStep:
    """Advance the regions by one sub-step of ``dt_s`` seconds (see the module docstring).

    ``accumulation_veh[i][j]``: n_ij. ``gate_queue_veh[i][j]`` / ``exogenous_arrivals_veh[i][j]``:
    per outer gate of region i (empty lists where it has none). ``gate_rate_veh_h[i]``: the rates
    of region i's gates (the caller passes the entry capacity for an open gate; None where it has
    none). ``boundary_control[b]``: u of boundary b in [0, 1]. ``models``: the region models to
    step (default the network's; a :class:`~macro.ntm.StackedRegionModel` per region for a batch
    whose members differ). ``completion_factor[i]`` multiplies G_i (1: the deterministic MFD).
    ``peak_accumulation_veh[i]``: the peak of N_i so far, for hysteresis; None: loading branch.
    """
    k, dt_h = network.k, dt_s / 3600.0
    models = network.regions if models is None else models
    n = [list(row) for row in accumulation_veh]
    totals = [_sum(row) for row in n]
    accepted = [models[i].receiving_fraction(totals[i], ops) for i in range(k)]
    peaks = (
        None if peak_accumulation_veh is None else [ops.maximum(p, t) for p, t in zip(peak_accumulation_veh, totals)]
    )
    n_next = [list(row) for row in n]
    backlog_next, queue_next, gate_inflow, inner_entered = [], [], [], []
    for i in range(k):
        backlog = [b + e for b, e in zip(inner_backlog_veh[i], endogenous_arrivals_veh[i])]
        waiting = [q + a for q, a in zip(gate_queue_veh[i], exogenous_arrivals_veh[i])]
        rate = gate_rate_veh_h[i] if network.gates_of(i) else None
        inner, inflow = _region_entries(models[i], accepted[i], backlog, waiting, rate, dt_h, totals[i], ops)
        for j in range(k):
            n_next[i][j] = n[i][j] + inner[j]
            if inflow:
                n_next[i][j] = n_next[i][j] + ops.sum_meters(inflow[j])
        backlog_next.append([b - e for b, e in zip(backlog, inner)])
        queue_next.append([w - u for w, u in zip(waiting, inflow)])
        gate_inflow.append(_sum(inflow) if inflow else None)
        inner_entered.append(_sum(inner))
    rates, completed, transfers = _outflows(
        n, totals, accepted, boundary_control, network, models, ops, dt_h, peaks, completion_factor
    )
    for i in range(k):
        n_next[i][i] = n_next[i][i] - completed[i]
    for (i, h), moved in zip(network.boundaries, transfers):
        for j, amount in moved.items():
            n_next[i][j] = n_next[i][j] - amount
            n_next[h][j] = n_next[h][j] + amount
    return RegionsStep(
        accumulation_veh=n_next,
        gate_queue_veh=queue_next,
        inner_backlog_veh=backlog_next,
        gate_inflow_veh=gate_inflow,
        inner_entered_veh=inner_entered,
        completed_veh=completed,
        transfer_veh=[_sum(list(m.values())) if m else 0.0 * totals[0] for m in transfers],
        trip_completion_veh_h=rates,
        vehicle_hours_inside=_vehicle_hours_inside(totals, n_next, dt_h),
        vehicle_hours_outside=_vehicle_hours_outside(
            gate_queue_veh, inner_backlog_veh, queue_next, backlog_next, dt_h, ops
        ),
        peak_accumulation_veh=None
        if peaks is None
        else [models[i].next_peak_veh(peaks[i], _sum(n_next[i]), dt_s, ops) for i in range(k)],
    )


def _outflows(
    n: list[list[Any]],
    totals: list[Any],
    accepted: list[Any],
    boundary_control: Sequence[Any],
    network: RegionNetwork,
    models: Sequence[RegionModel | StackedRegionModel],
    ops: ArrayOps,
    dt_h: float,
    peaks: list[Any] | None,
    completion_factor: Sequence[Any] | None,
) -> tuple[list[Any], list[Any], list[dict[int, Any]]]:
    """Each region's G_i [veh/h], its completed trips and, per boundary, what crosses it by
    destination (after the receiving region's limit)."""
    k = network.k
    rates, completed, demand = [], [], []
    for i in range(k):
        g = models[i].trip_completion_veh_h(totals[i], ops, None if peaks is None else peaks[i])
        rate = g if completion_factor is None else g * completion_factor[i]
        rates.append(rate)
        out = rate * dt_h
        completed.append(ops.minimum(out * _share(n[i][i], totals[i], ops), n[i][i]))
        demand.append(out)
    transfers = []
    for b, (i, h) in enumerate(network.boundaries):
        bound = [j for j in range(k) if j != i and network.next_region[i][j] == h]
        want = {
            j: ops.minimum(boundary_control[b] * demand[i] * _share(n[i][j], totals[i], ops), n[i][j]) for j in bound
        }
        if not want:
            transfers.append({})
            continue
        wanted = _sum(list(want.values()))
        room = accepted[h] * (network.boundary_capacity_veh_h[b] * dt_h)
        scale = ops.minimum(room / ops.maximum(wanted, _SHARE_FLOOR_VEH), 1.0)
        transfers.append({j: w * scale for j, w in want.items()})
    return rates, completed, transfers


def _vehicle_hours_inside(totals: list[Any], n_next: list[list[Any]], dt_h: float) -> Any:
    """Trapezoidal vehicle-hours inside all regions over the sub-step."""
    return _sum([0.5 * (t + _sum(row)) * dt_h for t, row in zip(totals, n_next)])


def _vehicle_hours_outside(
    queue: Sequence[Sequence[Any]],
    backlog: Sequence[Sequence[Any]],
    queue_next: list[list[Any]],
    backlog_next: list[list[Any]],
    dt_h: float,
    ops: ArrayOps,
) -> Any:
    """Trapezoidal vehicle-hours at the outer gates and in the backlogs over the sub-step (summed
    in the single-region NTM's order: queues, backlog, next queues, next backlog)."""
    parts = []
    for i in range(len(backlog)):
        terms = [ops.sum_meters(q) for q in queue[i]] + list(backlog[i])
        terms += [ops.sum_meters(q) for q in queue_next[i]] + list(backlog_next[i])
        parts.append(0.5 * _sum(terms) * dt_h)
    return _sum(parts)
