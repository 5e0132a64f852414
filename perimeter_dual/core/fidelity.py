"""Trajectory fidelity: how closely a model's episode follows a reference plant's, cycle by cycle.

Mean TTS can agree while the states a controller meets do not (the calibrated macro model under
PI: about the same TTS as SUMO, but a region that levels off where SUMO's keeps filling, and
five times the inner insertion backlog). :func:`trajectory_gap` compares two episodes of the
same controller and the same trips (same scenario and replication seed) on two plants: the
accumulation over time (RMSE and peaks), the total meter queue and the inner insertion backlog
(peaks), the trip completion rate (RMSE) and TTS inside and outside the region.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.records import EpisodeRecord

__all__ = ["TrajectoryGap", "gap_cells", "gap_header", "mean_gap", "plot_trajectory_overlay", "trajectory_gap"]


@dataclass(frozen=True)
class TrajectoryGap:
    """``model`` against ``reference`` on one seed. Per quantity the reference's value, the model's,
    and for the series the root-mean-square difference over the control cycles.

    Units: accumulation, queue and backlog [veh]; completion rate [veh/h]; TTS [h]. A peak is
    NaN when the record holds no such series (stored before it was kept).
    """

    seed: int
    accumulation_rmse_veh: float
    peak_accumulation_veh: tuple[float, float]
    peak_meter_queue_veh: tuple[float, float]
    peak_inner_backlog_veh: tuple[float, float]
    completion_rmse_veh_h: float
    tts_inside_h: tuple[float, float]
    tts_outside_h: tuple[float, float]

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def _column(record: EpisodeRecord, name: str, n_cycles: int) -> np.ndarray:
    """A series column padded to ``n_cycles`` with zeros (an episode that is over holds nothing);
    NaN throughout when the record does not hold the column."""
    if record.series is None:
        raise ValueError(f"{record.plant}/{record.controller}/seed {record.seed}: the record holds no time series")
    values = np.asarray(getattr(record.series, name), dtype=float)
    if values.size == 0:
        return np.full(n_cycles, math.nan)
    return np.concatenate([values, np.zeros(n_cycles - values.size)])


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a - b)))) if a.size else math.nan


def _peak(values: np.ndarray) -> float:
    return float(np.max(values)) if values.size and not np.isnan(values).all() else math.nan


def trajectory_gap(reference: EpisodeRecord, model: EpisodeRecord) -> TrajectoryGap:
    """The gap between two episodes of the same controller and seed (see :class:`TrajectoryGap`).

    The shorter episode is padded with zeros after its end: both are aligned by control cycle.
    """
    if reference.seed != model.seed:
        raise ValueError(f"trajectory_gap: the episodes have different seeds ({reference.seed}, {model.seed})")
    n = max(len(r.series.time_s) if r.series is not None else 0 for r in (reference, model))

    def both(name: str) -> tuple[np.ndarray, np.ndarray]:
        return _column(reference, name, n), _column(model, name, n)

    n_ref, n_mod = both("accumulation_veh")
    q_ref, q_mod = both("feeder_queue_veh")
    b_ref, b_mod = both("inner_backlog_veh")
    g_ref, g_mod = both("completion_rate_veh_s")
    return TrajectoryGap(
        seed=reference.seed,
        accumulation_rmse_veh=_rmse(n_ref, n_mod),
        peak_accumulation_veh=(_peak(n_ref), _peak(n_mod)),
        peak_meter_queue_veh=(_peak(q_ref), _peak(q_mod)),
        peak_inner_backlog_veh=(_peak(b_ref), _peak(b_mod)),
        completion_rmse_veh_h=3600.0 * _rmse(g_ref, g_mod),
        tts_inside_h=(reference.tts_inside_h, model.tts_inside_h),
        tts_outside_h=(reference.tts_outside_h, model.tts_outside_h),
    )


def mean_gap(gaps: Sequence[TrajectoryGap]) -> dict[str, float]:
    """The mean over seeds of every quantity: ``<name>`` for an RMSE, ``<name>_reference`` and
    ``<name>_model`` for a pair (e.g. ``peak_meter_queue_veh_model``)."""
    if not gaps:
        raise ValueError("mean_gap: no gaps")
    out: dict[str, float] = {}
    for name, value in gaps[0].to_dict().items():
        if name == "seed":
            continue
        if isinstance(value, (tuple, list)):
            for k, side in enumerate(("reference", "model")):
                out[f"{name}_{side}"] = float(np.mean([getattr(g, name)[k] for g in gaps]))
        else:
            out[name] = float(np.mean([getattr(g, name) for g in gaps]))
    return out


def gap_header(reference: str, model: str) -> list[str]:
    """The columns of a trajectory-fidelity table (after the row's own labels); pairs read "reference / model"."""
    pair = f"{reference} / {model}"
    return [
        "N RMSE [veh]",
        f"peak N [veh] ({pair})",
        f"peak meter queue [veh] ({pair})",
        f"peak inner backlog [veh] ({pair})",
        "completion RMSE [veh/h]",
        f"TTS inside [h] ({pair})",
        f"TTS outside [h] ({pair})",
    ]


def gap_cells(mean: dict[str, float]) -> list[str]:
    """The cells of :func:`gap_header` from a :func:`mean_gap` ("-" where a series was not kept)."""

    def pair(name: str) -> str:
        a, b = mean[f"{name}_reference"], mean[f"{name}_model"]
        return "-" if not (math.isfinite(a) and math.isfinite(b)) else f"{a:.0f} / {b:.0f}"

    return [
        f"{mean['accumulation_rmse_veh']:.0f}",
        *[pair(n) for n in ("peak_accumulation_veh", "peak_meter_queue_veh", "peak_inner_backlog_veh")],
        f"{mean['completion_rmse_veh_h']:.0f}",
        *[pair(n) for n in ("tts_inside_h", "tts_outside_h")],
    ]


#: The overlay's panels: (series column, axis label, factor to the axis unit).
_PANELS = (
    ("accumulation_veh", "accumulation N [veh]", 1.0),
    ("feeder_queue_veh", "total meter queue [veh]", 1.0),
    ("inner_backlog_veh", "inner insertion backlog [veh]", 1.0),
    ("completion_rate_veh_s", "trip completion rate [veh/h]", 3600.0),
)


def plot_trajectory_overlay(
    pairs: Sequence[tuple[EpisodeRecord, EpisodeRecord]], title: str, path: str | Path, labels: tuple[str, str]
) -> Path:
    """One controller's episodes on two plants over time, the reference solid and the model dashed,
    one colour per seed: accumulation, meter queue, inner backlog and completion rate."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (reference, model) in enumerate(pairs):
        for record, style, label in ((reference, "-", labels[0]), (model, "--", labels[1])):
            hours = np.asarray(record.series.time_s, dtype=float) / 3600.0
            for ax, (name, _, factor) in zip(axes.flat, _PANELS):
                values = np.asarray(getattr(record.series, name), dtype=float) * factor
                if values.size == hours.size:
                    ax.plot(
                        hours,
                        values,
                        ls=style,
                        lw=1.1,
                        color=colours[k % len(colours)],
                        label=f"{label}, seed {record.seed}",
                    )
    for ax, (_, axis_label, _) in zip(axes.flat, _PANELS):
        ax.set_ylabel(axis_label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time [h]")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    return save_figure(fig, path)
