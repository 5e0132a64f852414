"""The study's tables from episode records, as Markdown and CSV."""

from __future__ import annotations

import csv
import io
import math
import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence
from typing import Any

from perimeter_dual.core.fidelity import gap_cells, gap_header, mean_gap, trajectory_gap
from perimeter_dual.core.paired import PairedDifference, paired_difference
from perimeter_dual.core.records import EpisodeRecord

__all__ = [
    "STUDY_STATE_DESIGN",
    "PairedDifference",
    "controller_label",
    "fairness_table",
    "fidelity_table",
    "group_incomplete",
    "group_state_designs",
    "group_tts",
    "inside_outside_table",
    "paired_difference",
    "paired_table",
    "state_design_of",
    "state_design_table",
    "to_csv",
    "to_markdown",
    "trajectory_pairs",
    "trajectory_table",
    "tts_table",
]

Table = tuple[list[str], list[list[Any]]]

#: The state design of the study's PPO controller: the "ppo" of Tables II and III.
STUDY_STATE_DESIGN = "6d"


def state_design_of(record: EpisodeRecord) -> str | None:
    """A PPO record's state design ("1d", "2d", "6d"); None for the other controllers."""
    return record.state_design if record.controller == "ppo" else None


def controller_label(record: EpisodeRecord) -> str:
    """The controller's name in the tables: its name, except a PPO policy of another state design
    than the study's 6D, which is "ppo-1d" / "ppo-2d" (so Table II's "ppo" is always the 6D policy)."""
    design = state_design_of(record)
    if design is not None and design != STUDY_STATE_DESIGN:
        return f"ppo-{design}"
    return record.controller


def group_tts(records: Iterable[EpisodeRecord], key: str = "tts_h") -> dict[tuple[str, str], dict[int, float]]:
    """{(plant, controller label): {seed: value}} over the completed episodes (see :func:`controller_label`);
    truncated, stalled and failed ones are in :func:`group_incomplete` or nowhere."""
    out: dict[tuple[str, str], dict[int, float]] = defaultdict(dict)
    for r in records:
        if r.is_complete:
            out[(r.plant, controller_label(r))][r.seed] = float(getattr(r, key))
    return out


def group_incomplete(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str], dict[int, tuple[float, str]]]:
    """{(plant, controller label): {seed: (TTS lower bound [h], status)}} over the truncated and stalled episodes."""
    out: dict[tuple[str, str], dict[int, tuple[float, str]]] = defaultdict(dict)
    for r in records:
        if r.is_incomplete:
            out[(r.plant, controller_label(r))][r.seed] = (r.tts_h, str(r.status))
    return out


def group_state_designs(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str], dict[int, float]]:
    """{(plant, state design): {seed: TTS [h]}} over the completed PPO episodes."""
    out: dict[tuple[str, str], dict[int, float]] = defaultdict(dict)
    for r in records:
        design = state_design_of(r)
        if design is not None and r.is_complete:
            out[(r.plant, design)][r.seed] = r.tts_h
    return out


def _mean(values: Sequence[float]) -> float:
    return sum(values) / len(values) if values else math.nan


def tts_table(records: Sequence[EpisodeRecord], plant: str, controllers: Sequence[str]) -> Table:
    """Table II: TTS [h] per seed and mean, with the improvement against NPC.

    The mean is over the completed episodes only. A truncated or stalled episode shows its TTS
    as a lower bound (">= 1234 (stalled)") and is counted in the "incomplete" column, never
    averaged; a failed one shows "-". With any incomplete seed, the mean says over how many
    seeds it is ("1234 (9 of 10)").
    """
    by, partial = group_tts(records), group_incomplete(records)
    seeds = sorted({s for (p, _), v in [*by.items(), *partial.items()] if p == plant for s in v})
    header = ["controller", *[str(s) for s in seeds], "mean", "incomplete"]
    rows = []
    base = by.get((plant, "npc"), {})
    for c in controllers:
        values, lower = by.get((plant, c), {}), partial.get((plant, c), {})
        if not values and not lower:
            continue
        row: list[Any] = [c, *[_seed_cell(values, lower, base, s, c != "npc") for s in seeds]]
        ran = [s for s in seeds if s in values]
        mean = _mean([values[s] for s in ran])
        cell = f"{mean:.0f}"
        base_mean = _mean([base[s] for s in ran if s in base])
        if c != "npc" and ran and all(s in base for s in ran):
            cell += f" ({100 * (1 - mean / base_mean):.1f}%)"
        if lower:
            cell += f" ({len(ran)} of {len(ran) + len(lower)})"
        rows.append([*row, cell, str(len(lower))])
    return header, rows


def _seed_cell(
    values: dict[int, float], lower: dict[int, tuple[float, str]], base: dict[int, float], seed: int, vs_npc: bool
) -> str:
    if seed in lower:
        tts, status = lower[seed]
        return f">= {tts:.0f} ({status})"
    if seed not in values:
        return "-"
    v = values[seed]
    if vs_npc and seed in base:
        return f"{v:.0f} ({100 * (1 - v / base[seed]):.1f}%)"
    return f"{v:.0f}"


def state_design_table(records: Sequence[EpisodeRecord], plant: str, designs: Sequence[str]) -> Table:
    """Table I: the PPO state designs on ``plant``: TTS [h] per seed, mean, standard deviation
    (sample, over the seeds) and the improvement of the mean against NPC's mean on the same seeds [%].

    One row per design in ``designs`` that has runs on ``plant``, in that order.
    """
    by = group_state_designs(records)
    seeds = sorted({s for (p, _), v in by.items() if p == plant for s in v})
    header = ["state design", *[str(s) for s in seeds], "mean TTS [h]", "std [h]", "vs NPC [%]"]
    base = group_tts(records).get((plant, "npc"), {})
    rows = []
    for design in designs:
        values = by.get((plant, design))
        if not values:
            continue
        ran = [s for s in seeds if s in values]
        mean = _mean([values[s] for s in ran])
        std = statistics.stdev([values[s] for s in ran]) if len(ran) >= 2 else math.nan
        row: list[Any] = [design, *[f"{values[s]:.0f}" if s in values else "-" for s in seeds], f"{mean:.0f}"]
        row.append(f"{std:.0f}" if math.isfinite(std) else "-")
        if all(s in base for s in ran):
            row.append(f"{100 * (1 - mean / _mean([base[s] for s in ran])):.1f}")
        else:
            row.append("-")
        rows.append(row)
    return header, rows


def inside_outside_table(records: Sequence[EpisodeRecord], plant: str, controllers: Sequence[str]) -> Table:
    """Table III: mean TTS inside, outside and total [h] per controller."""
    inside, outside, total = (group_tts(records, k) for k in ("tts_inside_h", "tts_outside_h", "tts_h"))
    header = ["controller", "TTS inside [h]", "TTS outside [h]", "TTS [h]"]
    rows = []
    for c in controllers:
        if (plant, c) not in total:
            continue
        rows.append([c] + [f"{_mean(list(d[(plant, c)].values())):.0f}" for d in (inside, outside, total)])
    return header, rows


def paired_table(
    records: Sequence[EpisodeRecord], plant: str, controllers: Sequence[str], reference: str = "pi"
) -> Table:
    """Each controller against ``reference`` on the seeds both completed (paired by seed, so the
    seed's demand draw cancels): mean TTS difference [h] and [%] of the reference's mean, the
    95 % confidence interval of the mean difference (Student t over the seeds; "-" with fewer
    than two), and on how many seeds it was lower / higher. A negative difference is better.

    Three seeds rarely settle a few per cent on micro (see the research log's PPO section);
    the interval says how much the seeds at hand can tell.
    """
    by = group_tts(records)
    base = by.get((plant, reference), {})
    header = ["controller", "seeds", f"mean - {reference} [h]", f"vs {reference} [%]", "95% CI [h]", "lower / higher"]
    rows = []
    for c in controllers:
        values = by.get((plant, c))
        if c == reference or not values:
            continue
        d = paired_difference(values, base)
        if d is None:
            continue
        interval = f"[{d.low_h:+.0f}, {d.high_h:+.0f}]" if math.isfinite(d.low_h) else "-"
        relative = 100 * d.mean_h / d.reference_mean_h
        rows.append([c, str(len(d.seeds)), f"{d.mean_h:+.0f}", f"{relative:+.1f}", interval, f"{d.lower} / {d.higher}"])
    return header, rows


def fidelity_table(records: Sequence[EpisodeRecord], plants: Sequence[str], controllers: Sequence[str]) -> Table:
    """Macro vs micro: mean TTS per controller and plant, the macro model's error against each
    SUMO plant (mean TTS over the seeds both ran), each plant's ranking, and agreement."""
    by = group_tts(records)
    present = [p for p in plants if any((p, c) in by for c in controllers)]
    means = {(p, c): _mean(list(by[(p, c)].values())) for p in present for c in controllers if (p, c) in by}
    ranks: dict[str, dict[str, int]] = {}
    for p in present:
        ordered = sorted((c for c in controllers if (p, c) in means), key=lambda c: means[(p, c)])
        ranks[p] = {c: i + 1 for i, c in enumerate(ordered)}
    against = [p for p in present if p != "macro"] if "macro" in present else []
    header = [
        "controller",
        *[f"{p} TTS [h]" for p in present],
        *[f"macro vs {p} [%] (same seeds)" for p in against],
        *[f"{p} rank" for p in present],
    ]
    rows = []
    for c in controllers:
        if not any((p, c) in means for p in present):
            continue
        rows.append(
            [c]
            + [f"{means[(p, c)]:.0f}" if (p, c) in means else "-" for p in present]
            + [_macro_error(by, c, p) for p in against]
            + [str(ranks[p].get(c, "-")) for p in present]
        )
    if len(present) >= 2:
        common = [c for c in controllers if all(c in ranks[p] for p in present)]
        orders = {p: sorted(common, key=lambda c, p=p: ranks[p][c]) for p in present}
        agree = len({tuple(o) for o in orders.values()}) == 1
        blank = [""] * (len(present) + len(against))
        rows.append(["ranking agrees", *blank, *[("yes" if agree else "no")] * len(present)])
    return header, rows


def _macro_error(by: dict, controller: str, plant: str) -> str:
    """The macro model's mean TTS against ``plant``'s over the seeds both completed [%], or "-"."""
    macro, other = by.get(("macro", controller), {}), by.get((plant, controller), {})
    seeds = sorted(set(macro) & set(other))
    if not seeds:
        return "-"
    reference = _mean([other[s] for s in seeds])
    return f"{100.0 * (_mean([macro[s] for s in seeds]) / reference - 1.0):+.1f}" if reference > 0 else "-"


def trajectory_pairs(
    records: Sequence[EpisodeRecord], reference: str, model: str
) -> dict[str, list[tuple[EpisodeRecord, EpisodeRecord]]]:
    """{controller label: [(reference record, model record)]}: the completed episodes with series of
    the same controller and seed on both plants, in seed order."""
    by = {(r.plant, controller_label(r), r.seed): r for r in records if r.is_complete and r.series is not None}
    out: dict[str, list[tuple[EpisodeRecord, EpisodeRecord]]] = defaultdict(list)
    for (plant, label, seed), r in sorted(by.items(), key=lambda kv: (kv[0][1], kv[0][2])):
        if plant == reference and (model, label, seed) in by:
            out[label].append((r, by[(model, label, seed)]))
    return out


def trajectory_table(
    records: Sequence[EpisodeRecord], controllers: Sequence[str], reference: str = "micro", model: str = "macro"
) -> Table:
    """Trajectory fidelity of ``model`` against ``reference`` per controller, the mean over the seeds
    both completed (see :func:`perimeter_dual.core.fidelity.trajectory_gap`): accumulation RMSE and
    peaks, the peak total meter queue, the peak inner insertion backlog, the completion-rate RMSE,
    and TTS inside and outside. Pairs read "reference / model"."""
    pairs = trajectory_pairs(records, reference, model)
    rows = [
        [c, str(len(pairs[c])), *gap_cells(mean_gap([trajectory_gap(a, b) for a, b in pairs[c]]))]
        for c in controllers
        if pairs.get(c)
    ]
    return ["controller", "seeds", *gap_header(reference, model)], rows


def fairness_table(records: Sequence[EpisodeRecord], plant: str, controllers: Sequence[str]) -> Table:
    """Table IV, who waits: per controller on ``plant``, over the completed episodes that kept their
    feeder fairness (:class:`~perimeter_dual.core.fairness.FeederFairness`), the means over seeds of:
    TTS and TTS outside [h], the feeders' mean and worst mean delay [min per trip], the Gini and
    Jain indices of feeder delay, the longest meter queue [veh] and the vehicle-hours spilled back
    past a feeder's storage. "seeds" says how many episodes had fairness (a record stored before
    it was kept has none)."""
    header = [
        "controller",
        "seeds",
        "TTS [h]",
        "outside [h]",
        "feeder delay mean / worst [min]",
        "Gini",
        "Jain",
        "max feeder queue [veh]",
        "spillback [veh h]",
    ]
    rows = []
    for c in controllers:
        done = [r for r in records if r.plant == plant and controller_label(r) == c and r.is_complete]
        kept = [(r, r.fairness) for r in done if r.fairness is not None]
        if not done:
            continue
        if not kept:
            rows.append([c, f"0 of {len(done)}", f"{_mean([r.tts_h for r in done]):.0f}", *["not recorded"] * 6])
            continue
        delays = [[d for d in f.delay_min if math.isfinite(d)] for _, f in kept]
        rows.append(
            [
                c,
                str(len(kept)) if len(kept) == len(done) else f"{len(kept)} of {len(done)}",
                f"{_mean([r.tts_h for r, _ in kept]):.0f}",
                f"{_mean([r.tts_outside_h for r, _ in kept]):.0f}",
                f"{_mean([_mean(d) for d in delays]):.1f} / {_mean([max(d, default=math.nan) for d in delays]):.1f}",
                f"{_mean([f.gini for _, f in kept]):.3f}",
                f"{_mean([f.jain for _, f in kept]):.3f}",
                f"{_mean([f.max_feeder_queue_veh for _, f in kept]):.0f}",
                f"{_mean([f.spillback_veh_h for _, f in kept]):.0f}",
            ]
        )
    return header, rows


def to_markdown(table: Table, title: str | None = None) -> str:
    header, rows = table
    lines = [f"**{title}**", ""] if title else []
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join("---" for _ in header) + "|")
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def to_csv(table: Table) -> str:
    header, rows = table
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()
