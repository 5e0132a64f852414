"""The main job: every controller on every plant, then the study's tables and figures."""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_json
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.executor import print_progress, run_specs
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.figures import plot_mfd, plot_time_series, plot_tts_per_seed
from perimeter_dual.experiments.tables import fidelity_table, inside_outside_table, to_csv, to_markdown, tts_table

__all__ = ["PROFILES", "Profile", "available_plants", "compare", "write_report"]


@dataclass(frozen=True)
class Profile:
    """How much a comparison runs.

    ``macro_seeds`` / ``sumo_seeds``: replication seeds on the macro plant and on each SUMO
    plant; ``sumo_plants``: the SUMO fidelity levels run; ``ppo_episodes``: the training
    budget of the PPO policy trained on macro when no policy is given.
    """

    name: str
    macro_seeds: tuple[int, ...]
    sumo_seeds: tuple[int, ...]
    sumo_plants: tuple[str, ...] = ("meso", "micro")
    ppo_episodes: int = 1200


PROFILES = {
    # micro, not meso: at the default demand meso barely congests and no control wins there
    "quick": Profile(
        "quick", macro_seeds=tuple(range(1, 11)), sumo_seeds=(1, 2, 3), sumo_plants=("micro",), ppo_episodes=600
    ),
    "full": Profile("full", macro_seeds=tuple(range(1, 11)), sumo_seeds=tuple(range(1, 11))),
}


def available_plants(profile: Profile | None = None) -> list[str]:
    """macro always; the profile's SUMO plants when the SUMO wheels are installed."""
    plants = ["macro"]
    if importlib.util.find_spec("libsumo") is not None and importlib.util.find_spec("micro.plant") is not None:
        plants += list(profile.sumo_plants if profile is not None else ("meso", "micro"))
    return plants


def ensure_ppo_policy(out_dir: str | Path, scenario: Scenario, episodes: int, calibration: str | None = None) -> Path:
    """A PPO (6D) policy trained on the macro plant (with ``calibration``; None: the placeholder
    model) under ``out_dir/ppo`` (resumed if interrupted)."""
    from perimeter_dual.rl.training import train

    folder = Path(out_dir) / "ppo"
    policy = folder / "policy.zip"
    done_marker = folder / "trained.json"
    if policy.is_file() and done_marker.is_file():
        return policy
    result = train(
        out_dir=folder, plant="macro", state="6d", scenario=scenario, episodes=episodes, calibration=calibration
    )
    atomic_write_json(done_marker, {"episodes": result.episodes, "wall_s_total": result.wall_s_total})
    return result.policy_path


def compare(
    out_dir: str | Path,
    *,
    scenario: Scenario,
    plants: Sequence[str],
    controllers: Sequence[str],
    profile: Profile,
    workers: int = 1,
    calibration: str | None = None,
    controller_options: dict[str, dict[str, Any]] | None = None,
    executor: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) the comparison into ``out_dir`` and write its tables and figures."""
    out = Path(out_dir)
    store = ResultStore(out / "store")
    options = controller_options or {}
    specs = [
        RunSpec(
            plant=p,
            controller=c,
            seed=seed,
            scenario=scenario.to_dict(),
            calibration=calibration,
            controller_options=dict(options.get(c, {})),
        )
        for p in plants
        for c in controllers
        for seed in (profile.macro_seeds if p == "macro" else profile.sumo_seeds)
    ]
    records = run_specs(specs, workers=workers, store=store, on_done=print_progress, executor=executor, address=address)
    return write_report(out, records, plants=plants, controllers=controllers, profile=profile.name)


def write_report(
    out: Path, records: Sequence[dict[str, Any]], *, plants: Sequence[str], controllers: Sequence[str], profile: str
) -> dict[str, Any]:
    """Write tables (Markdown, CSV), figures and a summary for the given records."""
    tables_dir, figures_dir = out / "tables", out / "figures"
    tables_dir.mkdir(parents=True, exist_ok=True)
    sections = [f"# perimeter-dual comparison ({profile} profile)\n"]
    written: dict[str, str] = {}
    for plant in plants:
        if not any(r.get("plant") == plant for r in records):
            continue
        for name, table, title in (
            (
                f"tts_{plant}",
                tts_table(records, plant, controllers),
                f"TTS [h] per seed, {plant} plant (improvement vs NPC)",
            ),
            (
                f"inside_outside_{plant}",
                inside_outside_table(records, plant, controllers),
                f"TTS inside and outside, {plant} plant",
            ),
        ):
            md = to_markdown(table, title)
            (tables_dir / f"{name}.md").write_text(md)
            (tables_dir / f"{name}.csv").write_text(to_csv(table))
            sections.append(md)
            written[name] = str(tables_dir / f"{name}.md")
        seed = min(int(r["seed"]) for r in records if r.get("plant") == plant)
        written[f"time_series_{plant}"] = str(
            plot_time_series(records, plant, seed, figures_dir / f"time_series_{plant}.png")
        )
        written[f"mfd_{plant}"] = str(plot_mfd(records, plant, seed, figures_dir / f"mfd_{plant}.png"))
    fid = fidelity_table(records, plants, controllers)
    md = to_markdown(fid, "Macro vs micro: mean TTS [h] and ranking of controllers")
    (tables_dir / "fidelity.md").write_text(md)
    (tables_dir / "fidelity.csv").write_text(to_csv(fid))
    sections.append(md)
    written["tts_per_seed"] = str(plot_tts_per_seed(records, plants, controllers, figures_dir / "tts_per_seed.png"))
    failed = [r for r in records if r.get("status") == "failed"]
    if failed:
        sections.append(
            f"**{len(failed)} episode(s) failed**: "
            + "; ".join(
                f"{r['plant']}/{r['controller']}/seed {r['seed']}: {str(r.get('message', ''))[:200]}" for r in failed
            )
        )
    summary = "\n".join(sections)
    (out / "summary.md").write_text(summary)
    atomic_write_json(
        out / "results.json",
        {"versions": versions(), "records": [{k: v for k, v in r.items() if k != "series"} for r in records]},
    )
    return {"summary": summary, "files": written, "records": list(records)}
