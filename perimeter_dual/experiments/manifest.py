"""A comparison's ``manifest.json`` checked where ``report`` reads it.

The manifest says which tables a comparison has (its plants, controllers, profile and state
designs) and which runs fill them (each with its key and spec). A manifest of the wrong shape
(``"controllers": "pi"``, ``"plants": []``, a run without its key) would make empty or partial
tables in silence, or a traceback: :func:`check_manifest` refuses it with one line naming the
file, the field, what was found and what is allowed.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perimeter_dual.core.registry import REGISTRY
from perimeter_dual.core.store import atomic_write_json
from perimeter_dual.core.versions import versions

if TYPE_CHECKING:
    from perimeter_dual.experiments.compare import Profile
    from perimeter_dual.experiments.factory import RunSpec

__all__ = ["LAYOUT_FIELDS", "MANIFEST", "MANIFEST_FORMAT", "check_manifest", "write_manifest"]

#: The file in a comparison folder that lists its runs (``report`` rebuilds exactly these).
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "perimeter-dual-compare-1"

#: The manifest's fields that :func:`~perimeter_dual.experiments.compare.write_report` takes.
LAYOUT_FIELDS = ("plants", "controllers", "profile", "state_designs")


def _refuse(where: Path, field: str, found: Any, allowed: str) -> None:
    raise ValueError(f"{where}: {field} is {found!r}; allowed: {allowed} (rerun compare to write it again)")


def _names(where: Path, field: str, value: Any, *, known: Sequence[str] | None = None, empty: bool = True) -> None:
    """``value`` is a list of distinct non-empty strings (from ``known`` where given; not empty unless ``empty``)."""
    allowed = "a list of distinct names" + ("" if known is None else f" from {list(known)}")
    allowed += "" if empty else ", at least one"
    if not isinstance(value, list) or (not value and not empty):
        _refuse(where, field, value, allowed)
    for i, name in enumerate(value):
        if not isinstance(name, str) or not name or (known is not None and name not in known):
            _refuse(where, f"{field}[{i}]", name, allowed)
    if len(set(value)) != len(value):
        _refuse(where, field, value, allowed)


def check_manifest(
    manifest: dict[str, Any],
    where: Path,
    manifest_format: str,
    state_designs: Sequence[str],
    profiles: Mapping[str, Profile],
) -> None:
    """Check a manifest's format, layout and runs; ValueError naming the first field that is wrong.

    The layout: ``plants`` a non-empty list of plant names, ``controllers`` a list of controller
    names, ``profile`` a name, ``state_designs`` a list from ``state_designs``. Each run: an
    object with a ``key`` (a string) and a ``spec`` (an object) whose plant is one of ``plants``
    (a run of another plant would be in no table), no two with one key or one spec (a run listed
    twice would count twice in every table). ``profile_seeds``: each plant's seeds, those
    of the profile where it is one of ``profiles`` (a comparison of other seeds is not that
    profile's), and exactly the seeds its runs have.
    """
    if manifest.get("format") != manifest_format:
        _refuse(where, "format", manifest.get("format"), repr(manifest_format))
    missing = [k for k in (*LAYOUT_FIELDS, "profile_seeds", "runs") if k not in manifest]
    if missing:
        raise ValueError(f"{where}: missing field(s) {missing}; rerun compare")
    _names(where, "plants", manifest["plants"], known=REGISTRY.names("plant"), empty=False)
    _names(where, "controllers", manifest["controllers"], known=REGISTRY.names("controller"), empty=False)
    _names(where, "state_designs", manifest["state_designs"], known=state_designs)
    if not isinstance(manifest["profile"], str) or not manifest["profile"]:
        _refuse(where, "profile", manifest["profile"], "a profile's name")
    runs = manifest["runs"]
    if not isinstance(runs, list) or not runs:
        shown = type(runs).__name__ if not isinstance(runs, list) else runs
        _refuse(where, "runs", shown, "a non-empty list of {'key': ..., 'spec': {...}} objects")
    first_of: dict[str, int] = {}
    for i, run in enumerate(runs):
        if not isinstance(run, dict) or not isinstance(run.get("key"), str) or not isinstance(run.get("spec"), dict):
            shown = sorted(run) if isinstance(run, dict) else run
            _refuse(where, f"runs[{i}]", shown, "an object with a 'key' (a string) and a 'spec' (an object)")
        plant = run["spec"].get("plant")
        if plant not in manifest["plants"]:
            _refuse(where, f"runs[{i}].spec.plant", plant, f"one of the manifest's plants {manifest['plants']}")
        for what, identity in (("key", run["key"]), ("spec", json.dumps(run["spec"], sort_keys=True))):
            j = first_of.setdefault(f"{what}:{identity}", i)
            if j != i:  # the run would enter every table twice
                spec = run["spec"]
                raise ValueError(
                    f"{where}: runs[{i}] has the {what} of runs[{j}] ({spec.get('plant')}/{spec.get('controller')}/"
                    f"seed {spec.get('seed')}); allowed: each run listed once (rerun compare to write it again)"
                )
    _check_profile_seeds(where, manifest, profiles)
    _check_coverage(where, manifest)


def _check_profile_seeds(where: Path, manifest: dict[str, Any], profiles: Mapping[str, Profile]) -> None:
    """``profile_seeds`` gives each plant its list of seeds: the named profile's, if it is a known one."""
    recorded, plants = manifest["profile_seeds"], manifest["plants"]
    if not isinstance(recorded, dict) or sorted(recorded) != sorted(plants):
        shown = sorted(recorded) if isinstance(recorded, dict) else recorded
        _refuse(where, "profile_seeds", shown, f"an object of the seeds of each of the manifest's plants {plants}")
    profile = profiles.get(manifest["profile"])
    for plant in plants:
        seeds = recorded[plant]
        ints = isinstance(seeds, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
        if not ints or not seeds or len(set(seeds)) != len(seeds):
            _refuse(where, f"profile_seeds.{plant}", seeds, "a non-empty list of distinct integer seeds")
        if profile is not None and seeds != list(profile.seeds_on(plant)):
            theirs = list(profile.seeds_on(plant))
            _refuse(where, f"profile_seeds.{plant}", seeds, f"the {profile.name!r} profile's {plant} seeds {theirs}")
    run_seeds: dict[str, set[Any]] = {plant: set() for plant in plants}
    for i, run in enumerate(manifest["runs"]):
        seed, plant = run["spec"].get("seed"), run["spec"]["plant"]
        if seed not in recorded[plant]:
            _refuse(where, f"runs[{i}].spec.seed", seed, f"one of the profile's {plant} seeds {recorded[plant]}")
        run_seeds[plant].add(seed)
    for plant in plants:
        if run_seeds[plant] != set(recorded[plant]):
            lacking = sorted(set(recorded[plant]) - run_seeds[plant])
            raise ValueError(
                f"{where}: no run on {plant} has seed(s) {lacking} of profile_seeds.{plant} (runs taken out of the "
                "manifest?); rerun compare to write it again"
            )


def _check_coverage(where: Path, manifest: dict[str, Any]) -> None:
    """Every controller the layout names has runs on every plant it names, on one set of seeds per
    plant: a run taken out of the manifest would leave a seed out of a mean in silence."""
    seeds: dict[tuple[str, str], set[Any]] = {}
    for run in manifest["runs"]:
        spec = run["spec"]
        if spec.get("controller") not in manifest["controllers"]:
            _refuse(where, "a run's spec.controller", spec.get("controller"), f"one of {manifest['controllers']}")
        seeds.setdefault((spec["plant"], spec["controller"]), set()).add(spec.get("seed"))
    for plant in manifest["plants"]:
        by_controller = {c: seeds.get((plant, c), set()) for c in manifest["controllers"]}
        widest = max(by_controller.values(), key=len)
        for controller, found in by_controller.items():
            if found != widest:
                lacking = sorted(widest - found, key=str)
                raise ValueError(
                    f"{where}: {controller} on {plant} has no run for seed(s) {lacking} that the other controllers "
                    "have (a run taken out of the manifest?); rerun compare to write it again"
                )


def write_manifest(out: Path, specs: Sequence[RunSpec], *, profile_seeds: dict[str, list[int]], **layout: Any) -> Path:
    """``out/manifest.json``: the comparison's layout, the profile's seeds on each plant and every
    run it holds (spec and key), so that ``load_comparison`` rebuilds exactly these tables, and
    notices a run gone stale."""
    return atomic_write_json(
        out / MANIFEST,
        {
            "format": MANIFEST_FORMAT,
            **layout,
            "profile_seeds": profile_seeds,
            "runs": [{"key": s.key(), "spec": s.to_dict()} for s in specs],
            "versions": versions(),
        },
    )
