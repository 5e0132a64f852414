"""Regions of a site found from a SUMO loading run (issue 35): connected regions of low
within-region density variance, by a normalized cut over the road graph (in the spirit of Ji and
Geroliminis 2012).

1. **Densities** (:func:`edge_densities`): one loading run of the site (every meter green, its
   demand at a scale), each car edge's density [veh/km per lane] from edgeData, averaged over
   the intervals when the site's region holds at least half its peak accumulation (the loaded
   period, where regions differ).
2. **Cut** (:func:`find_regions`): the site region's edges are the graph's nodes, two edges
   adjacent when they share a junction, weighted exp(-(d_a - d_b)^2 / (2 s^2)) with s the
   densities' standard deviation; the k eigenvectors of the normalized Laplacian's smallest
   eigenvalues, each row scaled to unit length, clustered by seeded k-means (k-means++ start,
   several seeds); two more starts cluster the densities alone and the edges' midpoints (compact
   regions). Each cluster keeps its largest connected piece; smaller pieces join the
   neighbouring region they share most junctions with, until every region is one piece and
   holds at least :data:`~micro.site_partition.MIN_EDGES_PER_REGION` edges.
3. **Boundary adjustment** (as Ji and Geroliminis adjust their cut): an edge on a boundary moves
   to the neighbouring region when that lowers the sum of within-region squared deviations and
   leaves its own region connected and large enough, the largest gain first, until no move
   gains. Of every start (three kinds, :data:`_KMEANS_STARTS` seeds each) the one with the lowest
   within-region variance is kept.
4. **Quality** (:func:`partition_quality`): the share of the densities' variance left within
   the regions (sum over regions of its edges' squared deviations from the region's mean, over
   the total's; 0 is homogeneous regions, 1 no better than one region) and each region's mean
   density and spread.

``perimeter-dual regions partition SITE --find K --out P`` writes the regions as edge lists and
the partition (:func:`micro.site_partition.partition_site`, which checks it as any partition).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from micro.site_partition import MIN_EDGES_PER_REGION
from perimeter_dual.core.imported_site import ImportedSite

__all__ = ["cuts_markdown", "edge_densities", "find_regions", "partition_quality"]

_KMEANS_STARTS = 10


def edge_densities(site: ImportedSite, scale: float, seed: int, *, cycle_s: float = 96.0) -> dict[str, float]:
    """Each site-region car edge's mean density [veh/km per lane] over the loaded intervals of
    one loading run (see the module docstring)."""
    from micro.site_loading import _simulated

    with _simulated(site, scale, seed, cycle_s, 3 * 3600.0) as run:
        region = set(site.region_edges)
        lane_km = {e: run.net.getEdge(e).getLength() * run.net.getEdge(e).getLaneNumber() / 1000.0 for e in region}
        seconds: dict[str, dict[float, float]] = {e: {} for e in region}
        for _, elem in ET.iterparse(run.folder / "edgedata.xml"):
            if elem.tag != "interval":
                continue
            begin = float(elem.get("begin", "0"))
            for edge in elem.iter("edge"):
                eid = edge.get("id", "")
                if eid in seconds:
                    seconds[eid][begin] = float(edge.get("sampledSeconds", "0"))
            elem.clear()
    starts = sorted({t for per in seconds.values() for t in per})
    if not starts:
        raise ValueError(f"the loading run (scale {scale:g}, seed {seed}) put no vehicle in the site's region")
    held = np.array([sum(per.get(t, 0.0) for per in seconds.values()) for t in starts])
    loaded = [t for t, h in zip(starts, held) if h >= 0.5 * held.max()]
    return {
        e: sum(seconds[e].get(t, 0.0) for t in loaded) / (len(loaded) * cycle_s) / max(lane_km[e], 1e-6)
        for e in sorted(region)
    }


def _road_graph(site: ImportedSite, edges: Sequence[str]) -> tuple[dict[int, dict[int, int]], np.ndarray]:
    """Edge index to its neighbours (edges sharing a junction) and how many junctions they share;
    each edge's midpoint (the mean of its shape's points) [m, network x / y]."""
    from micro.site_region import read_network

    net = read_network(site.network_path).net
    by_node: dict[str, list[int]] = {}
    middles = np.zeros((len(edges), 2))
    for i, eid in enumerate(edges):
        edge = net.getEdge(eid)
        middles[i] = np.mean(np.asarray(edge.getShape(), dtype=float), axis=0)
        for node in {edge.getFromNode().getID(), edge.getToNode().getID()}:
            by_node.setdefault(node, []).append(i)
    near: dict[int, dict[int, int]] = {i: {} for i in range(len(edges))}
    for members in by_node.values():
        for a in members:
            for b in members:
                if a != b:
                    near[a][b] = near[a].get(b, 0) + 1
    return near, middles


def _spectral(near: dict[int, dict[int, int]], density: np.ndarray, k: int) -> np.ndarray:
    """The rows of the k smallest eigenvectors of the normalized Laplacian, unit length."""
    n = density.size
    spread = float(np.std(density)) or 1.0
    w = np.zeros((n, n))
    for a, nbrs in near.items():
        for b in nbrs:
            w[a, b] = np.exp(-((density[a] - density[b]) ** 2) / (2 * spread**2))
    degree = w.sum(axis=1)
    scale = np.where(degree > 0, 1.0 / np.sqrt(np.maximum(degree, 1e-12)), 0.0)
    laplacian = np.eye(n) - scale[:, None] * w * scale[None, :]
    _, vectors = np.linalg.eigh(laplacian)
    rows = vectors[:, :k]
    return rows / np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)


def _kmeans(points: np.ndarray, k: int, rng: np.random.Generator, rounds: int = 100) -> tuple[np.ndarray, float]:
    """Seeded k-means (k-means++ start): the labels and their within-cluster sum of squares."""
    centres = [points[rng.integers(len(points))]]
    for _ in range(1, k):
        d2 = np.min([((points - c) ** 2).sum(axis=1) for c in centres], axis=0)
        centres.append(points[rng.choice(len(points), p=d2 / d2.sum()) if d2.sum() > 0 else rng.integers(len(points))])
    c = np.array(centres)
    labels = np.zeros(len(points), dtype=int)
    for _ in range(rounds):
        labels = np.argmin(((points[:, None, :] - c[None]) ** 2).sum(axis=2), axis=1)
        new = np.array([points[labels == j].mean(axis=0) if np.any(labels == j) else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return labels, float(((points - c[labels]) ** 2).sum())


def _within_sse(labels: np.ndarray, density: np.ndarray, k: int) -> float:
    """The sum over regions of the squared deviations of its edges' densities from its mean."""
    return float(
        sum(((density[labels == r] - density[labels == r].mean()) ** 2).sum() for r in range(k) if np.any(labels == r))
    )


def _move_gains(
    labels: np.ndarray, density: np.ndarray, near: dict[int, dict[int, int]], k: int
) -> list[tuple[float, int, int]]:
    """Every move of a boundary edge to a neighbouring region that lowers the within-region sum
    of squares, as (gain, edge, region), the largest gain first."""
    size = np.bincount(labels, minlength=k)
    mean = np.array([density[labels == r].mean() if size[r] else 0.0 for r in range(k)])
    moves = []
    for a, nbrs in near.items():
        here = int(labels[a])
        if size[here] <= MIN_EDGES_PER_REGION:
            continue
        leave = size[here] / (size[here] - 1) * (density[a] - mean[here]) ** 2
        for there in {int(labels[b]) for b in nbrs} - {here}:
            gain = leave - size[there] / (size[there] + 1) * (density[a] - mean[there]) ** 2
            if gain > 1e-12 * (1.0 + leave):
                moves.append((float(gain), a, there))
    return sorted(moves, key=lambda m: (-m[0], m[1], m[2]))


def _adjust(labels: np.ndarray, density: np.ndarray, near: dict[int, dict[int, int]], k: int) -> np.ndarray:
    """Boundary adjustment: move one boundary edge at a time to the neighbouring region with the
    largest gain in within-region sum of squares, its own region left connected, until none gains."""
    labels = labels.copy()
    for _ in range(20 * len(labels)):
        for _, a, there in _move_gains(labels, density, near, k):
            rest = [i for i in range(len(labels)) if labels[i] == labels[a] and i != a]
            if len(_pieces(rest, near)) == 1:
                labels[a] = there
                break
        else:
            break
    return labels


def _pieces(members: list[int], near: dict[int, dict[int, int]]) -> list[list[int]]:
    """The connected pieces of ``members``, largest first."""
    left, pieces = set(members), []
    while left:
        stack, piece = [left.pop()], []
        while stack:
            a = stack.pop()
            piece.append(a)
            for b in near[a]:
                if b in left:
                    left.remove(b)
                    stack.append(b)
        pieces.append(piece)
    return sorted(pieces, key=len, reverse=True)


def _repair(labels: np.ndarray, near: dict[int, dict[int, int]], k: int) -> np.ndarray:
    """Every region one connected piece of at least the minimum edges: stray pieces and too-small
    regions join the neighbour they share most junctions with."""
    labels = labels.copy()
    for _ in range(10 * len(labels)):
        moved = False
        for region in range(k):
            pieces = _pieces([i for i in range(len(labels)) if labels[i] == region], near)
            strays = pieces[1:] if pieces and len(pieces[0]) >= MIN_EDGES_PER_REGION else pieces
            for piece in strays:
                votes: dict[int, int] = {}
                for a in piece:
                    for b, shared in near[a].items():
                        if labels[b] != region:
                            votes[int(labels[b])] = votes.get(int(labels[b]), 0) + shared
                if votes:
                    labels[piece] = max(sorted(votes), key=votes.__getitem__)
                    moved = True
        if not moved:
            break
    return labels


def find_regions(site: ImportedSite, densities: Mapping[str, float], k: int, *, seed: int = 0) -> list[list[str]]:
    """The site region's edges in ``k`` connected regions of low density variance (see the
    module docstring), largest mean density first; ValueError in one line when the site cannot
    hold ``k`` such regions."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 2:
        raise ValueError(f"a partition needs at least 2 regions; got {k!r}")
    edges = sorted(site.region_edges)
    if k * MIN_EDGES_PER_REGION > len(edges):
        raise ValueError(f"{k} regions need at least {MIN_EDGES_PER_REGION} edges each; the site holds {len(edges)}")
    missing = [e for e in edges if e not in densities]
    if missing:
        raise ValueError(
            f"no density for {len(missing)} of the site's edges (first {missing[0]!r}): measure them again"
        )
    density = np.array([densities[e] for e in edges], dtype=float)
    near, middles = _road_graph(site, edges)
    rng = np.random.default_rng([35, seed])
    starts = [_spectral(near, density, k), density[:, None], (middles - middles.mean(axis=0)) / middles.std()]
    candidates = (
        _adjust(_repair(_kmeans(points, k, rng)[0], near, k), density, near, k)
        for points in starts
        for _ in range(_KMEANS_STARTS)
    )
    labels = min(candidates, key=lambda lab: _within_sse(lab, density, k))
    regions = [[edges[i] for i in range(len(edges)) if labels[i] == r] for r in range(k)]
    regions = [r for r in regions if r]
    if len(regions) < k:
        raise ValueError(f"the cut found only {len(regions)} connected regions of the {k} asked: ask for fewer")
    return sorted(regions, key=lambda r: -float(np.mean([densities[e] for e in r])))


def partition_quality(densities: Mapping[str, float], regions: Sequence[Sequence[str]]) -> dict[str, Any]:
    """The share of the density variance left within ``regions`` and each region's density."""
    every = np.array([densities[e] for r in regions for e in r])
    total = float(((every - every.mean()) ** 2).sum())
    per, within = [], 0.0
    for r in regions:
        d = np.array([densities[e] for e in r])
        within += float(((d - d.mean()) ** 2).sum())
        per.append({"edges": len(r), "mean_density_veh_km_lane": float(d.mean()), "std_veh_km_lane": float(d.std())})
    return {"within_variance_share": within / total if total > 0 else 0.0, "regions": per}


def cuts_markdown(doc: Mapping[str, Any]) -> str:
    """A table of partitions' qualities on one loading run's densities: ``doc`` as
    ``benchmarks/test_regions_partitioner.py`` writes it (the hand-drawn split and each cut)."""
    lines = [
        f"Densities of one loading run at x{doc['scale']:g} (seed {doc['seed']}), site {doc['site']}.",
        "",
        "| partition | regions | edges per region | within-region share of the variance | boundary edges |",
        "|---|---:|---|---:|---:|",
    ]
    rows = [("hand-drawn", doc["hand_drawn"])] + [(f"found, k = {k}", cut) for k, cut in doc["cuts"].items()]
    for name, entry in rows:
        quality = entry["quality"]
        sizes = " / ".join(str(r["edges"]) for r in quality["regions"])
        lines.append(
            f"| {name} | {len(quality['regions'])} | {sizes} | {quality['within_variance_share']:.2f} "
            f"| {entry['boundary_edges']} |"
        )
    return "\n".join(lines) + "\n"
