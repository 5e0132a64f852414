"""The study's figures from episode records (matplotlib, headless); each function returns its path."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from perimeter_dual.core.plotting import pyplot, save_figure
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.experiments.tables import controller_label

__all__ = ["plot_generalisation", "plot_meter_queues", "plot_mfd", "plot_time_series", "plot_tts_per_seed"]


def _series(records: Sequence[EpisodeRecord], plant: str, seed: int) -> dict[str, dict[str, np.ndarray]]:
    """{controller: {series name: values}} of one seed, as float arrays."""
    return {
        controller_label(r): {name: np.asarray(values, dtype=float) for name, values in r.series.to_dict().items()}
        for r in records
        if r.plant == plant and r.seed == seed and r.series is not None
    }


def plot_time_series(records: Sequence[EpisodeRecord], plant: str, seed: int, path: str | Path) -> Path:
    """Inner density, feeder density, completion rate and metering rate over time, per controller."""
    plt = pyplot()
    by = _series(records, plant, seed)
    panels = [
        ("inner_density_veh_km", "inner density D_p [veh/km]"),
        ("feeder_density_veh_km", "feeder density D_f [veh/km]"),
        ("completion_rate_veh_s", "trip completion rate [veh/s]"),
        ("metering_rate_veh_h", "metering rate [veh/h per meter]"),
    ]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for ax, (key, label) in zip(axes.flat, panels):
        for controller, s in sorted(by.items()):
            ax.plot(np.asarray(s["time_s"]) / 3600.0, s[key], label=controller, lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time [h]")
    axes[0, 0].legend()
    fig.suptitle(f"{plant} plant, seed {seed}")
    return save_figure(fig, path)


def plot_meter_queues(records: Sequence[EpisodeRecord], plant: str, seed: int, path: str | Path) -> Path:
    """The queue at every meter over time, one heat map per controller (gates by side, in feeder
    index order), with the feeders' storage as the colour scale's marked level."""
    plt = pyplot()
    by = {
        controller_label(r): r
        for r in records
        if r.plant == plant and r.seed == seed and r.series is not None and r.series.meter_queue_veh
    }
    names = sorted(by)
    fig, axes = plt.subplots(len(names) or 1, 1, figsize=(10, 1.2 + 2.2 * max(len(names), 1)), squeeze=False)
    top = max((max(map(max, by[c].series.meter_queue_veh)) for c in names), default=1.0) or 1.0
    for ax, controller in zip(axes[:, 0], names):
        r = by[controller]
        queue = np.asarray(r.series.meter_queue_veh, dtype=float).T
        hours = np.asarray(r.series.time_s, dtype=float) / 3600.0
        image = ax.imshow(
            queue,
            aspect="auto",
            origin="lower",
            cmap="magma_r",
            vmin=0.0,
            vmax=top,
            extent=(0.0, float(hours[-1]), -0.5, queue.shape[0] - 0.5),
            interpolation="nearest",
        )
        storage = r.fairness.storage_veh if r.fairness is not None else None
        bar = fig.colorbar(image, ax=ax, label="queue [veh]")
        if storage is not None and storage < top:
            bar.ax.axhline(storage, color="cyan", lw=1.5)
        ax.set_ylabel(f"{controller}\ngate")
    axes[-1, 0].set_xlabel("time [h]")
    fig.suptitle(f"Queue at each meter, {plant} plant, seed {seed} (cyan: feeder storage)")
    return save_figure(fig, path)


def plot_mfd(records: Sequence[EpisodeRecord], plant: str, seed: int, path: str | Path) -> Path:
    """Production vs inner density: NPC loading/unloading coloured by time, and every controller."""
    plt = pyplot()
    by = _series(records, plant, seed)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    if "npc" in by:
        s = by["npc"]
        d = np.asarray(s["inner_density_veh_km"])
        p = np.asarray(s["production_veh_km_h"])
        peak = int(np.argmax(d)) if d.size else 0
        ax1.scatter(d[: peak + 1], p[: peak + 1], c=np.arange(peak + 1), cmap="winter", s=12, label="loading")
        ax1.scatter(d[peak:], p[peak:], c=np.arange(d.size - peak), cmap="autumn", s=12, label="unloading")
        ax1.legend()
    ax1.set_title("no perimeter control: loading and unloading")
    for controller, s in sorted(by.items()):
        ax2.plot(s["inner_density_veh_km"], s["production_veh_km_h"], ".-", ms=3, lw=0.6, label=controller)
    ax2.set_title("MFD with and without perimeter control")
    ax2.legend()
    for ax in (ax1, ax2):
        ax.set_xlabel("inner density D_p [veh/km]")
        ax.set_ylabel("production [veh km/h]")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{plant} plant, seed {seed}")
    return save_figure(fig, path)


def plot_tts_per_seed(
    records: Sequence[EpisodeRecord], plants: Sequence[str], controllers: Sequence[str], path: str | Path
) -> Path:
    """Per-seed TTS scatter with a box per controller, one panel per plant."""
    plt = pyplot()
    present = [p for p in plants if any(r.plant == p for r in records)]
    fig, axes = plt.subplots(1, max(len(present), 1), figsize=(5 * max(len(present), 1), 4), squeeze=False)
    for ax, plant in zip(axes[0], present):
        data, labels = [], []
        for c in controllers:
            values = [
                r.tts_h for r in records if r.plant == plant and controller_label(r) == c and r.status != "failed"
            ]
            if values:
                data.append(values)
                labels.append(c)
        if data:
            ax.boxplot(data, tick_labels=labels)
            for i, values in enumerate(data):
                ax.scatter(np.full(len(values), i + 1) + np.linspace(-0.1, 0.1, len(values)), values, s=14, zorder=3)
        ax.set_title(f"{plant} plant")
        ax.set_ylabel("TTS [veh h]")
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_generalisation(
    points: dict[str, list[tuple[float, float]]], xlabel: str, title: str, path: str | Path
) -> Path:
    """Mean TTS vs a scenario parameter (demand scale, peakedness), one line per controller."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for controller, xy in sorted(points.items()):
        xy = sorted(xy)
        ax.plot([x for x, _ in xy], [y for _, y in xy], "o-", label=controller)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mean TTS [veh h]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if points:
        ax.legend()
    else:  # no point with a completed episode: say so on the figure, not with an empty legend
        ax.text(0.5, 0.5, "no point with a completed episode", ha="center", va="center", transform=ax.transAxes)
    return save_figure(fig, path)
