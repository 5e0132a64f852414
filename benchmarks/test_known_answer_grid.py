"""The known answer of an imported network (issue 34): the study grid, written out as a SUMO network
with one replication's trips, its own signal programmes and its drivers' SUMO options (routing,
rerouting, impatience: ``network import --signals --sumo-args``), imported with a box around its
region, gives the built-in site's 24 gates, and PI's improvement over NPC on SUMO seeds 1-3
within 2 points of the built-in site's in the same run.

Both sites run PI with the same gains (the shipped calibration's critical accumulation as the
set-point) and the same meter bounds (50-300 veh/h per gate). Each seed's trips are the built-in
site's draw for that seed, imported as a site of their own (three imports), so the two differ
only in what the import changes: the meters (a new signal at 0.6 of each gate, the grid's own
meters held green), PI's split by each gate's traffic, SUMO's seed. About 14 SUMO episodes of
the full grid and 3 gate runs (10-15 minutes on 2 cores); writes ``known_answer_grid.json``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = [pytest.mark.micro, pytest.mark.slow]

SEEDS = (1, 2, 3)


def _imported_grid(folder: Path, seed: int):
    """The default grid's files (network, signal programmes, ``seed``'s trips) imported as a site,
    its drivers given the grid's SUMO options."""
    from micro.episode import MicroOptions, behaviour_args, write_episode_files
    from micro.network import build_network
    from micro.site_import import ImportRequest, import_site
    from micro.site_region import RegionSpec
    from perimeter_dual.core.imported_site import load_site
    from perimeter_dual.core.scenario import Scenario

    scenario = Scenario()
    net = build_network(scenario, cache_dir=folder / "cache")
    files = write_episode_files(scenario, seed, options=MicroOptions(), directory=folder / f"episode-{seed}")
    side = scenario.site.grid_blocks * scenario.site.link_length_m
    request = ImportRequest(
        network=net.net, routes=(files.routes,), region=RegionSpec(bbox=(-50.0, -50.0, side + 50.0, side + 50.0)),
        out=folder / f"site-{seed}", signals=(net.signals,), sumo_args=tuple(behaviour_args(MicroOptions())),
    )  # fmt: skip
    return net.layout, load_site(import_site(request))


def _episodes(scenarios: dict[int, object], options: dict, workers: int = 2) -> dict:
    """NPC's and PI's TTS on each seed's scenario (its SUMO plant), and PI's improvement per seed."""
    from perimeter_dual.experiments.executor import run_specs
    from perimeter_dual.experiments.factory import RunSpec

    specs = [
        RunSpec("micro", c, seed, scenario.to_dict(), None, options if c == "pi" else {})
        for c in ("npc", "pi")
        for seed, scenario in scenarios.items()
    ]
    records = run_specs(specs, workers=workers)
    assert all(r.is_complete for r in records), [(r.controller, r.seed, r.status) for r in records]
    tts = {c: [r.tts_h for r in records if r.controller == c] for c in ("npc", "pi")}
    per_seed = [pi / npc - 1.0 for npc, pi in zip(tts["npc"], tts["pi"])]
    return {"tts_h": tts, "improvement_per_seed": per_seed, "improvement": sum(per_seed) / len(per_seed)}


def test_the_study_grid_imported_gives_the_built_in_answer(write_result, tmp_path: Path) -> None:
    from macro.calibration_file import resolve
    from perimeter_dual.core.scenario import Scenario

    built_in = Scenario()
    imported = {}
    for seed in SEEDS:
        layout, site = _imported_grid(tmp_path, seed)
        assert [g.edge for g in site.gates] == sorted(layout.feeder_dn_edges) and site.n_feeders == 24
        imported[seed] = Scenario(name=f"grid-seed-{seed}", site=site, max_rate_veh_h=built_in.max_rate_veh_h)
    setpoint = resolve("shipped", built_in).model.critical_accumulation_veh
    numbers = {
        "seeds": list(SEEDS),
        "setpoint_veh": setpoint,
        "metered_gates": 24,
        "built_in": _episodes(dict.fromkeys(SEEDS, built_in), {"setpoint_veh": setpoint}),
        "imported": _episodes(imported, {"setpoint_veh": setpoint}),
    }
    numbers["difference_points"] = 100.0 * (numbers["imported"]["improvement"] - numbers["built_in"]["improvement"])
    write_result("known_answer_grid", numbers)
    assert abs(numbers["difference_points"]) <= 2.0, numbers
