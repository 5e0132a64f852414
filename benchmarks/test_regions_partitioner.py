"""The partitioner on a real network (issue 35): ingolstadt21's central site (the committed one,
docs/results/sites/ingolstadt21-central), one loading run at twice its demand (seed 101, every
meter green), its edges cut into 2, 3 and 4 connected regions by ``micro.site_partitioner``, each
cut's within-region share of the density variance against the hand-drawn south / north split of
docs/results/regions/ingolstadt21-central-2 on the same densities. Each cut must be a partition
the package accepts (connected regions of at least 4 edges), and the cut into 2 must leave less
of the variance within its regions than the hand-drawn 2. Writes
``benchmarks/results/regions_partitioner.{json,md}`` (docs/results/regions/ingolstadt21-found
holds a copy). About 5 minutes here."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.micro, pytest.mark.slow]

DOCS = Path(__file__).resolve().parents[1] / "docs" / "results"


def test_the_partitioner_cuts_ingolstadt21_into_regions_of_lower_variance_than_the_hand_drawn_split(
    tmp_path: Path, write_result
) -> None:
    from micro.site_partition import partition_site, read_partition
    from micro.site_partitioner import cuts_markdown, edge_densities, find_regions, partition_quality
    from micro.site_region import RegionSpec
    from perimeter_dual.core.imported_site import load_site

    site = load_site(DOCS / "sites" / "ingolstadt21-central")
    hand = read_partition(DOCS / "regions" / "ingolstadt21-central-2" / "partition", site)
    densities = edge_densities(site, 2.0, 101)
    given = partition_quality(densities, [r.edges for r in hand.regions])
    cuts = {}
    for k in (2, 3, 4):
        start = time.perf_counter()
        found = find_regions(site, densities, k)
        seconds = time.perf_counter() - start
        specs = []
        for r, edges in enumerate(found):
            path = tmp_path / f"k{k}-region-{r + 1}.edges.txt"
            path.write_text("\n".join(edges) + "\n")
            specs.append((f"region-{r + 1}", RegionSpec(edges=path)))
        partition = partition_site(site, specs)  # refuses a region that is not connected or too small
        cuts[str(k)] = {
            "quality": partition_quality(densities, found),
            "find_s": seconds,
            "boundary_edges": sum(len(e) for _, _, e in partition.boundaries),
        }
    path = write_result(
        "regions_partitioner",
        {
            "site": site.fingerprint(),
            "scale": 2.0,
            "seed": 101,
            "hand_drawn": {"quality": given, "boundary_edges": sum(len(e) for _, _, e in hand.boundaries)},
            "cuts": cuts,
        },
    )
    path.with_suffix(".md").write_text(cuts_markdown(json.loads(path.read_text())))
    assert cuts["2"]["quality"]["within_variance_share"] < given["within_variance_share"]
    shares = [cuts[k]["quality"]["within_variance_share"] for k in ("2", "3", "4")]
    assert shares[2] <= shares[0]  # more regions leave no more of the variance within them
