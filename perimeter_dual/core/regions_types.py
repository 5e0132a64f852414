"""What a multi-region plant shows its controller each cycle, and one episode's accounting: one
pair of types for the macro plant (:class:`macro.regions_plant.RegionsPlant`) and the micro one
(:class:`micro.regions_plant.RegionsMicroPlant`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from perimeter_dual.core.types import EpisodeStatus

__all__ = ["RegionsObservation", "RegionsSummary"]


@dataclass(frozen=True)
class RegionsObservation:
    """What a multi-region controller sees at the start of a cycle (leading axis: the batch).

    ``accumulation_veh``: (B, k, k) n_ij. ``region_accumulation_veh``: (B, k) N_i.
    ``gate_queue_veh``: (B, G). ``inner_backlog_veh``: (B, k). Over the last cycle, per region:
    ``entered_veh`` (B, k) from inner origins and outer gates, ``transfer_in_veh`` and
    ``transfer_out_veh`` (B, k) across boundaries, ``completed_veh`` (B, k); ``transfer_veh``
    (B, n_boundaries). ``trips_generated_veh`` / ``trips_completed_veh``: cumulative (B,).
    ``inner_backlog_od_veh`` (B, k, k) and ``gate_queue_od_veh`` (B, G, k): the backlogs and
    gate queues by destination. ``gate_arrived_veh`` (B, G): cumulative, the vehicles that have
    reached each outer gate (joined its queue). ``boundary_queue_veh`` (B, n_boundaries): the
    vehicles standing at each boundary's meters (on SUMO: halted on its boundary edges); NaN on
    the macro plant, whose model holds a vehicle kept back at a boundary in its region's n_ij.
    ``outside_veh`` (B,): the vehicles on the road but in no region, gate queue or backlog (on SUMO
    those driving outside the regions or waiting to enter there; 0 on the macro plant).
    """

    time_s: float
    accumulation_veh: np.ndarray
    region_accumulation_veh: np.ndarray
    gate_queue_veh: np.ndarray
    inner_backlog_veh: np.ndarray
    entered_veh: np.ndarray
    transfer_in_veh: np.ndarray
    transfer_out_veh: np.ndarray
    transfer_veh: np.ndarray
    completed_veh: np.ndarray
    trips_generated_veh: np.ndarray
    trips_completed_veh: np.ndarray
    done: np.ndarray
    truncated: np.ndarray
    inner_backlog_od_veh: np.ndarray
    gate_queue_od_veh: np.ndarray
    gate_arrived_veh: np.ndarray
    boundary_queue_veh: np.ndarray
    outside_veh: np.ndarray


@dataclass(frozen=True)
class RegionsSummary:
    """One episode's accounting: TTS [veh h] in all, inside each region and outside (gate queues
    and backlogs); trips; the :class:`~perimeter_dual.core.types.EpisodeStatus`; ``extra``: a plant's own
    figures (SUMO's teleports, the meters' releases)."""

    tts_h: float
    tts_inside_h: tuple[float, ...]
    tts_outside_h: float
    trips_generated: float
    trips_completed: float
    simulated_s: float
    status: EpisodeStatus
    extra: Mapping[str, float] = field(default_factory=dict)
