"""The figure of an imported site: the network, the protected region and its gates."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from micro.site_region import Gate, Network, Region
from perimeter_dual.core.plotting import pyplot, save_figure

__all__ = ["draw_partition", "draw_site"]


def draw_site(
    path: Path,
    network: Network,
    region: Region,
    gates: list[Gate],
    gate_vehicles: dict[str, int],
    metered: set[str],
    *,
    title: str,
) -> Path:
    """The network's car edges in grey, the region's in blue, the metered gates in red and the open
    ones in orange (each labelled with the vehicles it carried in the gate run)."""
    from matplotlib.collections import LineCollection

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 8))
    inside = set(region.edges)
    gate_ids = {g.edge for g in gates}
    shapes = {e.getID(): [p[:2] for p in e.getShape()] for e in network.car_edges()}
    other = [s for e, s in shapes.items() if e not in inside and e not in gate_ids]
    ax.add_collection(LineCollection(other, colors="0.75", linewidths=0.6))
    ax.add_collection(LineCollection([shapes[e] for e in region.edges], colors="tab:blue", linewidths=1.2))
    for gate in gates:
        colour = "tab:red" if gate.edge in metered else "tab:orange"
        xs, ys = zip(*shapes[gate.edge])
        ax.plot(xs, ys, color=colour, linewidth=2.5)
        ax.annotate(str(gate_vehicles.get(gate.edge, 0)), (gate.x, gate.y), fontsize=6, color=colour)
    if region.outline:
        ox, oy = zip(*([*list(region.outline), region.outline[0]]))
        ax.plot(ox, oy, color="tab:blue", linestyle="--", linewidth=0.8)
    ax.plot([], [], color="tab:blue", label=f"region: {len(region.edges)} edges, {region.lane_km:.1f} lane-km")
    ax.plot([], [], color="tab:red", linewidth=2.5, label=f"metered gates ({len(metered)})")
    ax.plot([], [], color="tab:orange", linewidth=2.5, label=f"open gates ({len(gates) - len(metered)})")
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{title}: region and gates (labels: vehicles through each gate in the gate run)", fontsize=9)
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)


def draw_partition(path: Path, network: Network, partition: Any, *, title: str) -> Path:
    """The network's car edges in grey, each region's in its own colour, the boundary edges between
    regions thick and the outer gates in red."""
    from matplotlib.collections import LineCollection

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 8))
    shapes = {e.getID(): [p[:2] for p in e.getShape()] for e in network.car_edges()}
    ax.add_collection(LineCollection(list(shapes.values()), colors="0.8", linewidths=0.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for r, region in enumerate(partition.regions):
        colour = colours[r % len(colours)]
        ax.add_collection(LineCollection([shapes[e] for e in region.edges], colors=colour, linewidths=1.1))
        ax.plot([], [], color=colour, label=f"{region.name}: {len(region.edges)} edges, {region.lane_km:.1f} lane-km")
    crossing = sorted({e for _, _, edges in partition.boundaries for e in edges})
    ax.add_collection(LineCollection([shapes[e] for e in crossing], colors="k", linewidths=2.2))
    outer = sorted({g for gates in partition.outer_gates for g in gates})
    ax.add_collection(LineCollection([shapes[e] for e in outer if e in shapes], colors="tab:red", linewidths=2.2))
    ax.plot([], [], color="k", linewidth=2.2, label=f"boundary edges between regions ({len(crossing)})")
    ax.plot([], [], color="tab:red", linewidth=2.2, label=f"outer gates ({len(outer)})")
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{title}: regions, their boundaries and the outer gates", fontsize=9)
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)
