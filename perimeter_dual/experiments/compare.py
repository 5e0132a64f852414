"""The main job: every controller on every plant, then the study's tables and figures."""

from __future__ import annotations

import importlib.util
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from macro.builders import region_model_for
from perimeter_dual.core.fidelity import plot_trajectory_overlay
from perimeter_dual.core.records import EpisodeRecord
from perimeter_dual.core.registry import REGISTRY
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import ResultStore, atomic_write_json, read_json_object, run_key
from perimeter_dual.core.types import EpisodeStatus
from perimeter_dual.core.versions import versions
from perimeter_dual.experiments.executor import print_progress, run_specs, stored_record
from perimeter_dual.experiments.factory import RunSpec
from perimeter_dual.experiments.figures import plot_meter_queues, plot_mfd, plot_time_series, plot_tts_per_seed
from perimeter_dual.experiments.manifest import LAYOUT_FIELDS, MANIFEST, MANIFEST_FORMAT, check_manifest, write_manifest
from perimeter_dual.experiments.tables import (
    STUDY_STATE_DESIGN,
    Table,
    controller_label,
    fairness_table,
    fidelity_table,
    group_state_designs,
    inside_outside_table,
    paired_table,
    state_design_table,
    to_csv,
    to_markdown,
    trajectory_pairs,
    trajectory_table,
    tts_table,
)

__all__ = [
    "PROFILES",
    "STATE_DESIGNS",
    "Profile",
    "StoredComparison",
    "available_plants",
    "compare",
    "ensure_ppo_policy",
    "load_comparison",
    "ppo_folder",
    "table_i_designs",
    "write_manifest",
    "write_report",
]

#: PPO's state designs (Table I): the registry's (reading a profile imports no torch).
STATE_DESIGNS: tuple[str, ...] = REGISTRY.names("state")


def _check_state_designs(field_name: str, designs: Sequence[str]) -> None:
    if isinstance(designs, str):
        raise ValueError(f"{field_name} must be a sequence of state designs, e.g. ('1d', '6d'); got {designs!r}")
    for design in designs:
        if design not in STATE_DESIGNS:
            raise ValueError(f"{field_name}: unknown state design {design!r}; allowed: {', '.join(STATE_DESIGNS)}")
    if len(set(designs)) != len(designs):
        raise ValueError(f"{field_name}: a state design is named twice; got {tuple(designs)!r}")


@dataclass(frozen=True)
class Profile:
    """How much a comparison runs.

    ``macro_seeds`` / ``sumo_seeds``: replication seeds on the macro plant and on each SUMO
    plant; ``sumo_plants``: the SUMO fidelity levels run; ``ppo_episodes``: the training
    budget of every PPO policy trained on macro (the 6D one of Table II when no policy is
    given, and one per state design). ``state_designs``: the PPO state designs of Table I
    (each a policy trained on macro with that budget; empty: no Table I);
    ``state_design_plants``: the plants their runs go on (those of the comparison's plants).
    """

    name: str
    macro_seeds: tuple[int, ...]
    sumo_seeds: tuple[int, ...]
    sumo_plants: tuple[str, ...] = ("meso", "micro")
    #: train's default budget (kept here so reading a profile does not import torch).
    ppo_episodes: int = 2400
    state_designs: tuple[str, ...] = ()
    state_design_plants: tuple[str, ...] = ("macro",)

    def __post_init__(self) -> None:
        if isinstance(self.ppo_episodes, bool) or not isinstance(self.ppo_episodes, int) or self.ppo_episodes < 1:
            raise ValueError(f"Profile.ppo_episodes must be an integer >= 1; got {self.ppo_episodes!r}")
        _check_state_designs("Profile.state_designs", self.state_designs)
        if isinstance(self.state_design_plants, str):
            raise ValueError(
                f"Profile.state_design_plants must be a sequence of plants; got {self.state_design_plants!r}"
            )
        for plant in self.state_design_plants:
            if plant not in REGISTRY.names("plant"):
                allowed = ", ".join(REGISTRY.names("plant"))
                raise ValueError(f"Profile.state_design_plants: unknown plant {plant!r}; allowed: {allowed}")

    def seeds_on(self, plant: str) -> tuple[int, ...]:
        """The replication seeds of ``plant`` (macro's, or those of every SUMO plant)."""
        return self.macro_seeds if plant == "macro" else self.sumo_seeds


PROFILES = {
    # micro, not meso: at the default demand meso barely congests and no control wins there.
    # Table I on macro only: two more macro trainings keep the quick compare cheap.
    "quick": Profile(
        "quick",
        macro_seeds=tuple(range(1, 11)),
        sumo_seeds=(1, 2, 3),
        sumo_plants=("micro",),
        ppo_episodes=1200,
        state_designs=("1d", "6d"),
        state_design_plants=("macro",),
    ),
    "full": Profile(
        "full",
        macro_seeds=tuple(range(1, 11)),
        sumo_seeds=tuple(range(1, 11)),
        state_designs=STATE_DESIGNS,
        state_design_plants=("macro", "micro"),
    ),
}


def available_plants(profile: Profile | None = None) -> list[str]:
    """macro always; the profile's SUMO plants when the SUMO wheels are installed."""
    plants = ["macro"]
    if importlib.util.find_spec("libsumo") is not None and importlib.util.find_spec("micro.plant") is not None:
        plants += list(profile.sumo_plants if profile is not None else ("meso", "micro"))
    return plants


def ppo_folder(out_dir: str | Path, state: str = STUDY_STATE_DESIGN) -> Path:
    """Where a comparison keeps its PPO policy of ``state``: ``out_dir/ppo`` (6D), ``out_dir/ppo-1d`` or
    ``out_dir/ppo-2d``."""
    _check_state_designs("state", (state,))
    return Path(out_dir) / ("ppo" if state == STUDY_STATE_DESIGN else f"ppo-{state}")


def _policy_done(folder: Path) -> bool:
    return (folder / "policy.zip").is_file() and (folder / "trained.json").is_file()


#: Training settings a reused policy must share with train's defaults (older policies lack them).
_RECIPE_KEYS = ("privileged_critic", "log_std_final", "learning_rate_final")


def ensure_ppo_policy(
    out_dir: str | Path,
    scenario: Scenario,
    episodes: int,
    calibration: str | None = None,
    *,
    state: str = STUDY_STATE_DESIGN,
) -> Path:
    """A PPO policy of state design ``state`` trained on the macro plant (with ``calibration``;
    None: the default calibration) under :func:`ppo_folder` (resumed if interrupted).

    A finished policy is reused only when it was trained for this scenario, state design,
    budget and calibration, with train's default recipe; otherwise a ValueError names what
    differs (a silently different policy would make the comparison's tables mix recipes).
    """
    from perimeter_dual.rl.policy_io import read_metadata
    from perimeter_dual.rl.training import DEFAULT_RECIPE, region_model_fingerprint, train

    folder = ppo_folder(out_dir, state)
    policy = folder / "policy.zip"
    if _policy_done(folder):
        training = read_metadata(policy).training
        wanted = {
            "plant": "macro",
            "state": state,
            "scenario_fingerprint": scenario.fingerprint(),
            "episodes_budget": episodes,
            # the model's parameters, not the calibration's name: a rewritten file is another model
            "region_model_fingerprint": region_model_fingerprint(region_model_for(scenario, calibration)),
        }
        # ...and with this version's training recipe (the default one, which compare uses).
        wanted.update({key: getattr(DEFAULT_RECIPE, key) for key in _RECIPE_KEYS})
        for key, value in wanted.items():
            if training.get(key) != value:
                raise ValueError(
                    f"{policy} was trained with {key}={training.get(key)!r}; this comparison asks for {value!r} "
                    f"(use another output folder, or delete {folder} to train it again)"
                )
        return policy
    print(
        f"training PPO ({state.upper()}) on macro ({calibration or 'default calibration'}), {episodes} episodes, "
        f"into {folder}",
        file=sys.stderr,
        flush=True,
    )
    recipe = DEFAULT_RECIPE.replace(episodes=episodes)
    result = train(
        out_dir=folder, plant="macro", state=state, scenario=scenario, recipe=recipe, calibration=calibration
    )
    atomic_write_json(
        folder / "trained.json",
        {"state": state, "episodes": result.episodes, "episodes_budget": episodes, "wall_s_total": result.wall_s_total},
    )
    return policy


def _plant_tables(
    records: Sequence[EpisodeRecord], plant: str, controllers: Sequence[str], state_designs: Sequence[str]
) -> list[tuple[str, Table, str]]:
    """(file name, table, title) of each table of ``plant``: II, I where two state designs ran, III,
    the paired one against PI where PI ran beside another controller, and IV (who waits: where
    some episode kept its feeder fairness)."""
    title = f"Table II: TTS [h] per seed, {plant} plant (improvement vs NPC)"
    tables = [(f"tts_{plant}", tts_table(records, plant, controllers), title)]
    by_design = group_state_designs(records)
    if sum((plant, d) in by_design for d in state_designs) >= 2:
        title = f"Table I: PPO state designs, TTS [h] per seed, {plant} plant (improvement of the mean vs NPC)"
        tables.append((f"state_designs_{plant}", state_design_table(records, plant, state_designs), title))
    title = f"Table III: TTS inside and outside, {plant} plant"
    tables.append((f"inside_outside_{plant}", inside_outside_table(records, plant, controllers), title))
    if "pi" in controllers and len(controllers) >= 2:
        title = f"Against PI on the same seeds, {plant} plant (paired; negative = lower TTS than PI)"
        tables.append((f"paired_pi_{plant}", paired_table(records, plant, controllers, reference="pi"), title))
    if any(r.plant == plant and r.feeder_fairness for r in records):  # runs stored before it was kept have none
        title = f"Table IV: who waits, homogeneous and per-gate control, {plant} plant (means over seeds)"
        tables.append((f"fairness_{plant}", fairness_table(records, plant, controllers), title))
    return tables


def _write_table(folder: Path, name: str, table: Table, title: str) -> str:
    """Write ``folder/name.md`` and ``.csv``; returns the Markdown."""
    md = to_markdown(table, title)
    (folder / f"{name}.md").write_text(md)
    (folder / f"{name}.csv").write_text(to_csv(table))
    return md


def _status_notes(records: Sequence[EpisodeRecord]) -> list[str]:
    """One line per kind of episode that did not complete: failed (no TTS), truncated or
    stalled (TTS a lower bound, in no mean)."""
    out = []
    for status, what in (
        (EpisodeStatus.FAILED, "failed (no TTS; in no table)"),
        (EpisodeStatus.TRUNCATED, "truncated at the episode cap (TTS a lower bound, marked >=, in no mean)"),
        (EpisodeStatus.STALLED, "stalled (TTS a lower bound, marked >=, in no mean)"),
    ):
        hit = [r for r in records if r.status == status]
        if hit:
            runs = "; ".join(f"{r.plant}/{controller_label(r)}/seed {r.seed}: {_how_it_ended(r)}" for r in hit)
            out.append(f"**{len(hit)} episode(s) {what}**: {runs}\n")
    return out


def _how_it_ended(record: EpisodeRecord) -> str:
    """The plant's message, or what the record says when the plant gave none: the simulated time
    and the trips left."""
    if record.message:
        return record.message[:200]
    left = record.trips_generated - record.trips_completed
    done = f"{record.simulated_s / 3600.0:.2f} h simulated" if math.isfinite(record.simulated_s) else "no end time kept"
    trips = f", {left:,.0f} of {record.trips_generated:,.0f} trips unfinished" if math.isfinite(left) else ""
    return done + trips


def _given_policy_state(options: dict[str, Any]) -> None:
    """A given PPO policy is Table II's "ppo": it must be a 6D one."""
    path = options.get("policy")
    if path is None or not Path(path).is_file():
        return  # the factory reports a missing policy
    from perimeter_dual.rl.policy_io import read_metadata

    state = read_metadata(path).state
    if state != STUDY_STATE_DESIGN:
        raise ValueError(
            f"--policy {path} (controller_options['ppo']['policy']) has state design {state!r}: the comparison's "
            f"'ppo' is the study's {STUDY_STATE_DESIGN.upper()} policy (the other designs are trained for Table I)"
        )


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
    state_designs: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run (or resume) the comparison into ``out_dir`` and write its tables and figures.

    PPO: the "ppo" controller runs ``controller_options["ppo"]["policy"]`` (a 6D policy) or,
    when none is given, a 6D policy trained on macro into ``out_dir/ppo``. Table I: for each of
    ``state_designs`` (None: the profile's) a policy trained on macro into
    :func:`ppo_folder` (the 6D one is the "ppo" policy), run as controller "ppo" on the
    comparison's plants that are in ``profile.state_design_plants``. Every policy is trained
    with the profile's budget and with ``calibration``. Each run is stored under its full
    configuration (the policy's path included), so a rerun only runs what is missing.

    Returns the summary, the files written, the records, ``policies`` ({state design: path}),
    ``trained`` (the designs trained or resumed by this call) and ``simulated`` (episodes
    run by this call).
    """
    out = Path(out_dir)
    store = ResultStore(out / "store")
    options = {c: dict(v) for c, v in (controller_options or {}).items()}
    designs, design_plants = table_i_designs(profile, plants, state_designs)

    policies, trained = _comparison_policies(out, scenario, controllers, profile, calibration, options, designs)
    if STUDY_STATE_DESIGN in policies:
        options["ppo"] = {**options.get("ppo", {}), "policy": policies[STUDY_STATE_DESIGN]}
    specs = _comparison_specs(scenario, plants, controllers, profile, calibration, options)
    specs += _comparison_specs(
        scenario, design_plants, [], profile, calibration, {}, [{"policy": policies[d]} for d in designs]
    )
    # The 6D design's runs are Table II's "ppo" runs when both are asked for: run them once.
    specs = list({run_key(s.to_dict()): s for s in specs}.values())
    simulated = 0

    def progress(s: RunSpec, record: EpisodeRecord, done: int, total: int) -> None:
        nonlocal simulated
        simulated += 1
        print_progress(s, record, done, total)

    records = run_specs(specs, workers=workers, store=store, on_done=progress, executor=executor, address=address)
    layout = {
        "plants": list(plants),
        "controllers": list(controllers),
        "profile": profile.name,
        "state_designs": list(designs),
    }
    write_manifest(out, specs, profile_seeds={p: list(profile.seeds_on(p)) for p in plants}, **layout)
    notes = _other_runs_note(store, {s.key() for s in specs})
    result = write_report(out, records, notes=notes, **layout)
    return {**result, "policies": policies, "trained": trained, "simulated": simulated}


def table_i_designs(
    profile: Profile, plants: Sequence[str], state_designs: Sequence[str] | None
) -> tuple[tuple[str, ...], list[str]]:
    """Table I's state designs (``state_designs``, None: the profile's) and the plants they run on.

    Table I compares designs: one alone would be trained and run, then shown in no table, so it
    is refused; so are designs given for a comparison with none of the profile's state-design
    plants (they would be dropped). The profile's own designs are dropped there: no Table I.
    """
    designs = tuple(profile.state_designs if state_designs is None else state_designs)
    _check_state_designs("state_designs", designs)
    if len(designs) == 1:
        raise ValueError(
            f"state_designs (--state-designs) is {list(designs)}: Table I compares designs, so name at least two "
            "(e.g. 1d 6d) or none (one alone would be trained and run, then shown in no table)"
        )
    design_plants = [p for p in plants if p in profile.state_design_plants] if designs else []
    if designs and not design_plants and state_designs is not None:
        raise ValueError(
            f"state_designs (--state-designs) {list(designs)} run on the {profile.name!r} profile's state-design "
            f"plants {list(profile.state_design_plants)}, and the comparison's plants {list(plants)} hold none: "
            "add one of them, or name no state designs"
        )
    return (designs if design_plants else ()), design_plants


def _comparison_policies(
    out: Path,
    scenario: Scenario,
    controllers: Sequence[str],
    profile: Profile,
    calibration: str | None,
    options: dict[str, dict[str, Any]],
    designs: Sequence[str],
) -> tuple[dict[str, str], list[str]]:
    """The PPO policy of each state design the comparison needs ({design: path}; a given 6D
    policy, or one trained on macro, resumed if interrupted) and the designs trained now."""
    if "ppo" in options:
        _given_policy_state(options["ppo"])
    needed = list(designs)
    if "ppo" in controllers and STUDY_STATE_DESIGN not in needed:
        needed.append(STUDY_STATE_DESIGN)
    policies: dict[str, str] = {}
    trained: list[str] = []
    for design in needed:
        if design == STUDY_STATE_DESIGN and "policy" in options.get("ppo", {}):
            policies[design] = str(options["ppo"]["policy"])
            continue
        if not _policy_done(ppo_folder(out, design)):
            trained.append(design)
        policies[design] = str(ensure_ppo_policy(out, scenario, profile.ppo_episodes, calibration, state=design))
    return policies, trained


def _comparison_specs(
    scenario: Scenario,
    plants: Sequence[str],
    controllers: Sequence[str],
    profile: Profile,
    calibration: str | None,
    options: dict[str, dict[str, Any]],
    ppo_options: Sequence[EpisodeRecord] = (),
) -> list[RunSpec]:
    """One run per plant, controller (and PPO policy in ``ppo_options``) and seed of the profile."""
    runs = [(c, options.get(c, {})) for c in controllers] + [("ppo", o) for o in ppo_options]
    return [
        RunSpec(plant, c, seed, scenario.to_dict(), calibration, dict(opts))
        for plant in plants
        for c, opts in runs
        for seed in profile.seeds_on(plant)
    ]


def _other_runs_note(store: ResultStore, keys: set[str]) -> list[str]:
    others = [k for k in store.keys() if k not in keys]
    if not others:
        return []
    return [
        f"The store holds {len(others)} run(s) of other configurations or versions (another scenario, "
        "calibration, policy or package version); they are in none of these tables."
    ]


@dataclass(frozen=True)
class StoredComparison:
    """A comparison read back from its folder: the records its manifest lists that are usable,
    its layout (``write_report``'s keywords), notes on what was left out and why, and how many
    runs were left out (stale or missing)."""

    records: list[EpisodeRecord]
    layout: dict[str, Any]
    notes: list[str]
    left_out: int


def load_comparison(folder: str | Path) -> StoredComparison:
    """The comparison in ``folder`` as its manifest lists it. A run is left out, with a note,
    when it is stale (made from other inputs than the files and versions of today: its key has
    changed; the note names what changed) or missing from the store (or its file unusable).

    Raises ValueError naming the file when the folder holds no readable manifest, or one of the
    wrong shape (:func:`~perimeter_dual.experiments.manifest.check_manifest`).
    """
    folder = Path(folder)
    manifest = read_json_object(folder / MANIFEST)
    check_manifest(manifest, folder / MANIFEST, MANIFEST_FORMAT, STATE_DESIGNS, PROFILES)
    store = ResultStore(folder / "store")
    records, stale, missing, moved = [], [], [], []
    for run in manifest["runs"]:
        try:
            spec = RunSpec(**run["spec"])
        except (TypeError, KeyError, ValueError) as exc:
            raise ValueError(f"{folder / MANIFEST}: a run that is not a run spec ({exc}); rerun compare") from None
        label = f"{spec.plant}/{spec.controller}/seed {spec.seed}"
        record = None
        if spec.key() != run["key"]:
            old = store.stored_spec(run["key"]) or {}
            changed = _changed_fields(old, spec.store_spec())
            if not _moved_files_only(changed, spec.store_spec()):
                stale.append(f"{label} ({', '.join(changed) or 'inputs changed'})")
                continue
            moved.append(label)  # the run is what it was: read it by the content it was run with
            record = _record_of(store, old)
        else:
            record = stored_record(store, spec)
        if record is None:
            missing.append(label)
        else:
            records.append(record)
    notes = _other_runs_note(store, {run["key"] for run in manifest["runs"]})
    rerun = f"rerun `perimeter-dual compare --out {folder}` (it runs only these)"
    if moved:
        notes.append(
            f"{len(moved)} run(s) read a file that is no longer at the path they name (moved, or a relative path "
            "read from another folder); they are tabulated by the content they were run with"
        )
    if stale:
        notes.append(f"**{len(stale)} stale run(s) left out** (made from other inputs; {rerun}): {'; '.join(stale)}")
    if missing:
        notes.append(f"**{len(missing)} run(s) missing or unreadable, left out** ({rerun}): {'; '.join(missing)}")
    layout = {k: manifest[k] for k in LAYOUT_FIELDS}
    return StoredComparison(records, layout, notes, left_out=len(stale) + len(missing))


def _write_trajectory_fidelity(
    out: Path, records: Sequence[EpisodeRecord], controllers: Sequence[str], reference: str, written: dict[str, str]
) -> list[str]:
    """The trajectory-fidelity table of macro against ``reference`` (micro or meso) and one overlay
    figure per controller that ran on both; nothing where no controller did."""
    pairs = trajectory_pairs(records, reference, "macro")
    if not any(pairs.get(c) for c in controllers):
        return []
    name = f"trajectory_{reference}_macro"
    table = trajectory_table(records, controllers, reference=reference, model="macro")
    title = (
        f"Trajectory fidelity: the macro model against {reference} under each controller, same trips "
        "(mean over the seeds both completed)"
    )
    md = _write_table(out / "tables", name, table, title)
    written[name] = str(out / "tables" / f"{name}.md")
    for c in controllers:
        if pairs.get(c):
            path = out / "figures" / f"trajectory_{reference}_macro_{c}.png"
            title = f"{c}: {reference} (solid) and macro (dashed), same trips"
            written[path.stem] = str(plot_trajectory_overlay(pairs[c], title, path, (reference, "macro")))
    return [md]


def _moved_files_only(changed: Sequence[str], new: dict[str, Any]) -> bool:
    """Whether a run's key changed only because a file it read is not found where its spec names
    it (its hash reads "missing"): a moved folder or file, not another input."""
    files = new.get("file_sha256", {})
    return bool(changed) and all(
        name.startswith("file_sha256.") and files.get(name.split(".", 1)[1]) == "missing" for name in changed
    )


def _record_of(store: ResultStore, stored_spec: dict[str, Any]) -> EpisodeRecord | None:
    doc = store.get(stored_spec)
    return None if doc is None else EpisodeRecord.from_json(doc)


def _changed_fields(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """The dotted names of the fields in which two store specs differ (e.g. "file_sha256.policy")."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _changed_fields(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}")
    return out


def write_report(
    out: Path,
    records: Sequence[EpisodeRecord],
    *,
    plants: Sequence[str],
    controllers: Sequence[str],
    profile: str,
    state_designs: Sequence[str] = STATE_DESIGNS,
    notes: Sequence[str] = (),
) -> dict[str, Any]:
    """Write tables (Markdown, CSV), figures and a summary for the given records.

    The summary ends with ``notes`` (runs left out, other runs in the store) and a line for every
    failed, truncated or stalled episode: none is left out or averaged in silence.

    Per plant: Table II (``tts_<plant>``), Table I (``state_designs_<plant>``, the PPO state
    designs among ``state_designs``; written where the records hold PPO runs of at least two
    of them), Table III (``inside_outside_<plant>``), each controller paired against PI by seed
    (``paired_pi_<plant>``, where PI ran), Table IV (``fairness_<plant>``: who waits) and the
    figure of the queue at each meter (where the records keep them); then the fidelity table.
    """
    _check_state_designs("state_designs", state_designs)
    tables_dir, figures_dir = out / "tables", out / "figures"
    tables_dir.mkdir(parents=True, exist_ok=True)
    sections = [f"# perimeter-dual comparison ({profile} profile)\n"]
    written: dict[str, str] = {}
    for plant in plants:
        if not any(r.plant == plant for r in records):
            continue
        for name, table, title in _plant_tables(records, plant, controllers, state_designs):
            sections.append(_write_table(tables_dir, name, table, title))
            written[name] = str(tables_dir / f"{name}.md")
        seed = min(r.seed for r in records if r.plant == plant)
        written[f"time_series_{plant}"] = str(
            plot_time_series(records, plant, seed, figures_dir / f"time_series_{plant}.png")
        )
        written[f"mfd_{plant}"] = str(plot_mfd(records, plant, seed, figures_dir / f"mfd_{plant}.png"))
        if any(r.plant == plant and r.series is not None and r.series.meter_queue_veh for r in records):
            queues = figures_dir / f"meter_queues_{plant}.png"
            written[f"meter_queues_{plant}"] = str(plot_meter_queues(records, plant, seed, queues))
    fid = fidelity_table(records, plants, controllers)
    title = "Macro vs micro: mean TTS [h] and ranking of controllers"
    sections.append(_write_table(tables_dir, "fidelity", fid, title))
    for reference in (p for p in plants if p != "macro" and "macro" in plants):
        sections += _write_trajectory_fidelity(out, records, controllers, reference, written)
    written["tts_per_seed"] = str(plot_tts_per_seed(records, plants, controllers, figures_dir / "tts_per_seed.png"))
    sections += _status_notes(records)
    sections += [f"{note}\n" for note in notes]
    summary = "\n".join(sections)
    (out / "summary.md").write_text(summary)
    atomic_write_json(
        out / "results.json",
        {"versions": versions(), "records": [r.to_json(with_series=False) for r in records]},
    )
    return {"summary": summary, "files": written, "records": list(records)}
