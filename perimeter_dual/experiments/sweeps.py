"""Generalisation sweeps (the study's scalability and peakedness tests): TTS vs a scenario parameter."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_json
from perimeter_dual.experiments.executor import check_specs, print_progress, run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.figures import plot_generalisation
from perimeter_dual.experiments.tables import to_csv, to_markdown

__all__ = ["SWEEP_PARAMETERS", "incomplete_note", "sweep"]

#: The study's generalisation tests: demand factor 0.8..1.2 step 0.1 (times the scenario's own
#: demand scale: 1.0 = the base scenario), peakedness 1.0..3.0 step 0.5.
SWEEP_PARAMETERS: dict[str, tuple[float, ...]] = {
    "demand_scale": (0.8, 0.9, 1.0, 1.1, 1.2),
    "peakedness": (1.0, 1.5, 2.0, 2.5, 3.0),
}
_LABELS = {"demand_scale": "demand factor (x the base scenario's)", "peakedness": "demand peakedness r"}


def _mean_points(records, specs, where, controllers, values):
    """Mean TTS over the completed episodes per (controller, value), and (completed, run) counts:
    a truncated, stalled or failed episode is counted, never averaged."""
    points: dict[str, list[tuple[float, float]]] = {}
    counts: dict[tuple[str, float], tuple[int, int]] = {}
    for c in controllers:
        for value in values:
            ran = [r for r, v, spec in zip(records, where, specs) if v == value and spec.controller == c]
            tts = [r.tts_h for r in ran if r.is_complete]
            counts[(c, value)] = (len(tts), len(ran))
            if tts:
                points.setdefault(c, []).append((value, sum(tts) / len(tts)))
    return points, counts


def sweep(
    out_dir: str | Path,
    *,
    scenario: Scenario,
    plant: str,
    parameter: str,
    values: Sequence[float] | None,
    controllers: Sequence[str],
    seeds: Sequence[int],
    workers: int = 1,
    calibration: str | None = None,
    controller_options: dict[str, dict[str, Any]] | None = None,
    executor: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Run every controller at every value of ``parameter`` (resumable) and write table and figure.

    Controllers keep the settings they have at the base scenario (e.g. PI's set-point from the
    calibration): the sweep tests generalisation, as in the study, not retuning.
    """
    if parameter not in SWEEP_PARAMETERS:
        raise ValueError(f"parameter must be one of {sorted(SWEEP_PARAMETERS)}; got {parameter!r}")
    values = tuple(SWEEP_PARAMETERS[parameter] if values is None else values)
    specs, where = [], []
    for value in values:
        if parameter == "demand_scale":
            variant = scenario.replace(demand_scale=scenario.demand_scale * value)
        else:
            variant = scenario.replace(peakedness=value)
        for c in controllers:
            for seed in seeds:
                options = dict((controller_options or {}).get(c, {}))
                specs.append(RunSpec(plant, c, int(seed), variant.to_dict(), calibration, options))
                where.append(value)
    check_specs(specs)  # a plant or controller that cannot be built (e.g. the MPC on a site): one line
    out = Path(out_dir)
    _refuse_another_base(out / f"sweep_{parameter}_{plant}.json", scenario)  # before any run
    out.mkdir(parents=True, exist_ok=True)
    records = run_specs(
        specs,
        workers=workers,
        store=ResultStore(out / "store"),
        on_done=print_progress,
        executor=executor,
        address=address,
    )
    points, counts = _mean_points(records, specs, where, controllers, values)
    header = [_LABELS[parameter], *controllers]
    rows = []
    for value in values:
        row: list[Any] = [f"{value:g}"]
        for c in controllers:
            y = dict(points.get(c, [])).get(value)
            complete, ran = counts[(c, value)]
            mean = "none" if y is None else f"{y:.0f}"
            row.append(mean + (f" ({complete} of {ran} complete)" if complete < ran else ""))
        rows.append(row)
    table = (header, rows)
    name = f"sweep_{parameter}_{plant}"
    base = {"base_scenario": scenario.to_dict(), "base_scenario_fingerprint": scenario.fingerprint()}
    title = f"Mean TTS [h] vs {_LABELS[parameter]}, {plant} plant, seeds {list(seeds)}"
    md = to_markdown(table, f"{title}; base scenario {scenario.name} ({scenario.fingerprint()})")
    incomplete = incomplete_note(records, counts, parameter)
    if incomplete:
        md += f"\n{incomplete}\n"
    (out / f"{name}.md").write_text(md)
    (out / f"{name}.csv").write_text(to_csv(table))
    figure = plot_generalisation(points, _LABELS[parameter], f"{plant} plant", out / f"{name}.png")
    made_by = {"calibration": calibration, "seeds": list(seeds), "controllers": list(controllers)}
    document = {"parameter": parameter, "plant": plant, **base, **made_by, "points": points}
    atomic_write_json(out / f"{name}.json", document)
    return {"markdown": md, "figure": str(figure), "points": points, "records": records, "incomplete": incomplete}


def incomplete_note(
    records: Sequence[Any], counts: dict[tuple[str, float], tuple[int, int]], parameter: str
) -> str | None:
    """One line naming the sweep's points where an episode did not complete (and how those
    ended); None when every episode completed."""
    short = [f"{c} at {parameter} {v:g}: {done} of {ran}" for (c, v), (done, ran) in counts.items() if done < ran]
    if not short:
        return None
    ended = Counter(str(r.status) for r in records if not r.is_complete)
    how = ", ".join(f"{n} {status}" for status, n in sorted(ended.items()))
    return (
        f"{sum(ended.values())} of {len(records)} episodes did not complete ({how}; their TTS enters no mean); "
        f"complete per point: {'; '.join(short)}"
    )


def _refuse_another_base(path: Path, scenario: Scenario) -> None:
    """A sweep's outputs belong to its base scenario: ``path`` (its JSON) written for another base
    is refused, not overwritten (a file from before bases were recorded is taken as this one's)."""
    if not path.is_file():
        return
    try:
        stored = json.loads(path.read_text()).get("base_scenario_fingerprint")
    except (OSError, ValueError, AttributeError):
        raise ValueError(f"{path}: not a sweep's JSON (damaged?); move it away or choose another --out") from None
    if stored is not None and stored != scenario.fingerprint():
        raise ValueError(
            f"{path}: holds the sweep of another base scenario ({stored}; this one is {scenario.fingerprint()}); "
            "choose another --out, or move it away"
        )
