"""Who waits where in a multi-region episode (issue 35): each outer gate's and each boundary's
figures, from the observations and actions of the episode loop, computed alike on both plants.

Per **outer gate**: its waiting [veh h] (the queue at the end of each cycle, trapezoid over the
cycles from an empty queue, as :mod:`perimeter_dual.core.fairness` does for the study's
feeders), its peak queue [veh], the vehicles that reached it, and their mean delay [min per
vehicle] = waiting / vehicles. Across the gates that some vehicle reached: the Gini and Jain
indices of those delays (0 and 1 when every gate waits alike; a delay under
:data:`NO_DELAY_MIN` counts as none).

Per **boundary** between regions: the vehicles moved across it, its mean control u over the
cycles the episode ran (on SUMO the green share of its meters), and on SUMO the vehicles halted
at its meters: their vehicle-hours and peak. The macro model has no queue at a boundary (a
vehicle held there stays in its region's n_ij): those two are null on it.

On SUMO the plant counts a vehicle from its progress along its route at each cycle's end, so a
trip that begins and ends between two cycle ends (a short one that passed without waiting) is
in none of its counts: 2 % of the trips on the 3 x 3 test grid at x2, so the gates' arrivals
are that much low and their mean delays that much high.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from perimeter_dual.core.fairness import gini_index, jain_index

__all__ = ["InterfaceLog", "gate_fairness", "interface_table_lines"]


def _listed(values: np.ndarray) -> list[float | None]:
    """A row as strict-JSON numbers (NaN as null)."""
    return [float(v) if math.isfinite(v) else None for v in values]


class InterfaceLog:
    """Collects one batch of episodes' gate and boundary figures (see the module docstring) and,
    in ``first_accumulation``, each region's accumulation per cycle of the batch's first episode
    (the comparisons' figure): pass :meth:`observe` and :meth:`act` to
    :func:`~perimeter_dual.controllers.regions.run_regions_episode`."""

    def __init__(self, u_bounds: Sequence[float]) -> None:
        self.u_bounds = (float(u_bounds[0]), float(u_bounds[1]))
        self._last: Any = None
        self.first_accumulation: list[np.ndarray] = []

    def observe(self, obs: Any) -> None:
        self.first_accumulation.append(np.array(obs.region_accumulation_veh[0], dtype=float))
        q, bq = np.asarray(obs.gate_queue_veh, float), np.asarray(obs.boundary_queue_veh, float)
        if self._last is None:
            self.waiting, self.peak = np.zeros_like(q), q.copy()
            self.boundary_waiting, self.boundary_peak = np.zeros_like(bq), bq.copy()
            self.moved, self.u_sum = np.zeros_like(bq), np.zeros_like(bq)
            self.cycles = np.zeros(q.shape[0])
        else:
            dt_h = (obs.time_s - self._last.time_s) / 3600.0
            self.waiting += 0.5 * (np.asarray(self._last.gate_queue_veh, float) + q) * dt_h
            self.boundary_waiting += 0.5 * (np.asarray(self._last.boundary_queue_veh, float) + bq) * dt_h
            self.peak, self.boundary_peak = np.maximum(self.peak, q), np.maximum(self.boundary_peak, bq)
            self.moved += np.asarray(obs.transfer_veh, float)
        self.arrived = np.asarray(obs.gate_arrived_veh, float).copy()
        self._last = obs

    def act(self, gate_rate_veh_h: Any, boundary_control: Any) -> None:
        running = ~np.asarray(self._last.done, bool)
        if boundary_control is None:
            u = np.ones_like(self.u_sum)
        else:
            u = np.clip(np.broadcast_to(np.asarray(boundary_control, float), self.u_sum.shape), *self.u_bounds)
        self.u_sum += u * running[:, None]
        self.cycles += running

    def episodes(self) -> list[dict[str, Any]]:
        """Per episode of the batch, its figures as a JSON-ready dict."""
        return [self._episode(e) for e in range(self.waiting.shape[0])]

    def _episode(self, e: int) -> dict[str, Any]:
        arrived, waiting = self.arrived[e], self.waiting[e]
        reached = arrived > 0
        delay = np.where(reached, 60.0 * waiting / np.maximum(arrived, 1e-12), np.nan)
        total = float(arrived.sum())
        return {
            "gates": {
                "waiting_veh_h": _listed(waiting),
                "peak_queue_veh": _listed(self.peak[e]),
                "arrived_veh": _listed(arrived),
                "mean_delay_min": _listed(delay),
            },
            "gate_delay_min": 60.0 * float(waiting.sum()) / total if total > 0 else None,
            "boundaries": {
                "moved_veh": _listed(self.moved[e]),
                "mean_u": _listed(self.u_sum[e] / max(self.cycles[e], 1.0)),
                "waiting_veh_h": _listed(self.boundary_waiting[e]),
                "peak_queue_veh": _listed(self.boundary_peak[e]),
            },
        }


#: A mean delay below this [min per vehicle] (0.06 s) counts as none in the fairness indices: a
#: solver's or a float's residue, not a queue.
NO_DELAY_MIN = 1e-3


def _waited(delay_min: np.ndarray) -> np.ndarray:
    return np.where(delay_min < NO_DELAY_MIN, 0.0, delay_min)


def gate_fairness(figures: dict[str, Any]) -> tuple[float, float]:
    """The Gini and Jain indices of one episode's gate delays (its :meth:`InterfaceLog.episodes`
    entry; the gates no vehicle reached left out; NaN when none was reached)."""
    delays = np.array([d for d in figures["gates"]["mean_delay_min"] if d is not None], dtype=float)
    if delays.size == 0:
        return math.nan, math.nan
    return gini_index(_waited(delays)), jain_index(_waited(delays))


def _mean(values: Sequence[float | None]) -> float:
    kept = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(kept)) if kept else math.nan


def _cell(value: float, spec: str) -> str:
    return "-" if not math.isfinite(value) else f"{value:{spec}}"


def _gate_row(name: str, per_seed: list[dict[str, Any]]) -> str:
    gates = [p["gates"] for p in per_seed]
    worst = [max((d for d in g["mean_delay_min"] if d is not None), default=None) for g in gates]
    cells = [
        _cell(_mean([sum(v for v in g["waiting_veh_h"] if v is not None) for g in gates]), ",.1f"),
        _cell(_mean([p["gate_delay_min"] for p in per_seed]), ".2f"),
        _cell(_mean(worst), ".2f"),
        _cell(_mean([gate_fairness(p)[0] for p in per_seed]), ".2f"),
        _cell(_mean([gate_fairness(p)[1] for p in per_seed]), ".2f"),
        _cell(_mean([max((v for v in g["peak_queue_veh"] if v is not None), default=None) for g in gates]), ",.0f"),
    ]
    return f"| {name} | " + " | ".join(cells) + " |"


def _boundary_row(name: str, per_seed: list[dict[str, Any]], n_boundaries: int, queues: bool) -> str:
    cells = []
    for b in range(n_boundaries):
        u = _mean([p["boundaries"]["mean_u"][b] for p in per_seed])
        moved = _mean([p["boundaries"]["moved_veh"][b] for p in per_seed])
        cell = f"{_cell(u, '.2f')} / {_cell(moved, ',.0f')}"
        if queues:
            cell += f" / {_cell(_mean([p['boundaries']['waiting_veh_h'][b] for p in per_seed]), ',.1f')}"
        cells.append(cell)
    return f"| {name} | " + " | ".join(cells) + " |"


def interface_table_lines(doc: dict[str, Any], names: Sequence[str]) -> list[str]:
    """The gates' and the boundaries' tables of a comparison document (means over the seeds a
    controller has figures for), or one line saying its runs kept none."""
    kept = {n: [v for v in doc["runs"][n].get("interfaces", {}).values() if v] for n in names}
    kept = {n: v for n, v in kept.items() if v}
    if not kept or "boundaries" not in doc:
        return ["", "Per gate and per boundary: not kept in these runs (stored before they were; rerun to add them)."]
    regions, boundaries = doc["regions"], doc["boundaries"]
    queues = doc.get("plant") == "micro"
    lines = [
        "",
        "At the outer gates (mean over seeds; delay per vehicle that reached a gate; Gini and Jain of the"
        " gates' delays):",
        "",
        "| controller | waiting [veh h] | mean delay [min] | worst gate [min] | Gini | Jain | peak queue [veh] |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [_gate_row(n, v) for n, v in kept.items()]
    what = "mean u / moved [veh] / halted at its meters [veh h]" if queues else "mean u / moved [veh]"
    labels = [f"{regions[i]} → {regions[h]}" for i, h in boundaries]
    lines += ["", f"At the boundaries ({what}):", "", "| controller | " + " | ".join(labels) + " |"]
    lines.append("|---|" + "---:|" * len(labels))
    lines += [_boundary_row(n, v, len(boundaries), queues) for n, v in kept.items()]
    missing = [n for n in names if n not in kept]
    if missing:
        lines += ["", f"Per gate and per boundary: not kept in the runs of {', '.join(missing)}."]
    return lines
