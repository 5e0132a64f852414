"""The composition root: runs described by names (:class:`RunSpec`) and their keys, and the
builders that calibration is handed (:data:`BUILDERS`). Names become plants and controllers in
the registry (:func:`perimeter_dual.core.registry.build_plant`, ``build_controller``; re-exported
here for the experiments)."""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from calibration.builders import Builders
from macro.builders import build_batch_macro_plant, resolve_calibration
from macro.calibration_file import CALIBRATION_NAMES, PLACEHOLDER, ResolvedCalibration
from perimeter_dual.core.registry import REGISTRY, build_controller, build_plant, take_options
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import run_key, scenario_in_key
from perimeter_dual.core.versions import versions

__all__ = [
    "BUILDERS",
    "FILE_IN_KEY",
    "RunSpec",
    "build_controller",
    "build_plant",
    "plant_model_version",
    "result_versions",
]

#: What a key holds in place of a file's path: the file is keyed by its SHA-256 alone.
FILE_IN_KEY = "<file: keyed by its sha256>"


@dataclass(frozen=True)
class RunSpec:
    """One episode, fully described: what a worker process needs to run it, and its key.

    ``scenario``: the scenario's fields. ``calibration``: the calibration of the macro model,
    the MPC and the PI set-point: "shipped", "placeholder", a file's path, or None for the
    default (:data:`macro.calibration_file.DEFAULT_CALIBRATION`: the shipped calibration where
    it fits the scenario's network); None where neither the plant nor the controller reads one
    (SUMO with npc, fixed or a PPO policy), so the run records none. ``controller_options``: e.g.
    ``{"rate_veh_h": 150}`` for "fixed", ``{"horizon_cycles": 20}`` for "mpc",
    ``{"policy": "path/to/policy.zip"}`` for "ppo". ``plant_options``: ``{"meso": {...}}``
    (meso only: :class:`micro.meso.MesoParameters` fields; empty: the shipped meso calibration).
    A built-in controller's options are checked here, as its builder checks them.
    """

    plant: str
    controller: str
    seed: int
    scenario: dict[str, Any]
    calibration: str | None = None
    controller_options: dict[str, Any] = field(default_factory=dict)
    plant_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        REGISTRY.entry("plant", self.plant)  # unknown names: one line with the allowed ones
        REGISTRY.entry("controller", self.controller)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer; got {self.seed!r}")
        # validated, and canonical: a scenario given as {"peakedness": 2} keys as the one with 2.0
        object.__setattr__(self, "scenario", Scenario.from_dict(self.scenario).to_dict())
        if not self.reads_calibration:  # a calibration nothing reads: the run (and its record) has none
            object.__setattr__(self, "calibration", None)
        _check_controller_options(self.controller, self.scenario_spec, self.controller_options)
        object.__setattr__(self, "plant_options", _canonical_plant_options(self.plant, self.plant_options))

    @property
    def reads_calibration(self) -> bool:
        """Whether the plant or the controller reads the run's calibration (the macro plant; PI, the
        MPCs, bang-bang); a run of neither (SUMO with npc, fixed or a PPO policy) keeps none."""
        return (
            REGISTRY.entry("plant", self.plant).calibrated or REGISTRY.entry("controller", self.controller).calibrated
        )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        if not self.plant_options:  # a run with the default plant keeps the key it always had
            del out["plant_options"]
        return out

    def store_spec(self) -> dict[str, Any]:
        """What the results store keys this run by: :meth:`to_dict` with each file's path replaced
        by :data:`FILE_IN_KEY`, the SHA-256 of the files it reads (the calibration as resolved,
        "shipped" included; a PPO policy), and the versions that shape its numbers
        (:func:`result_versions`). A file rewritten in place, a new package version or a bumped
        plant model version makes a new run; a file moved or copied elsewhere keeps its runs. A
        calibration named otherwise ("shipped", its file's path, "placeholder") that resolves to the
        default's content keys as the default: one calibration, one key."""
        spec = self.to_dict()
        spec["scenario"] = scenario_in_key(spec["scenario"])
        spec["calibration"], calibration_sha256 = self._calibration_in_key()
        hashes = {"calibration": calibration_sha256}
        policy = self.controller_options.get("policy")
        if policy is not None:
            hashes["policy"] = _file_sha256(policy)
            spec["controller_options"] = {**self.controller_options, "policy": FILE_IN_KEY}
        return {**spec, "file_sha256": hashes, "versions": result_versions(self.plant, self.controller)}

    def key(self) -> str:
        """The store key of this run (see :meth:`store_spec`)."""
        return run_key(self.store_spec())

    @functools.cached_property
    def scenario_spec(self) -> Scenario:
        """The scenario as a value (built once)."""
        return Scenario.from_dict(self.scenario)

    def resolved_calibration(self) -> ResolvedCalibration:
        """The run's calibration resolved now (read from disk: a file rewritten in place is seen),
        for its key, or once for its plant and its controller (ValueError when it cannot be read)."""
        return resolve_calibration(self.calibration, self.scenario_spec)

    def _calibration_in_key(self) -> tuple[str | None, str]:
        """How the key names the run's calibration, and its hash: by content, never by name or
        path. The default's content (the shipped file where it fits the network, else the
        placeholder), however it is named or indented, keys as the default (None, and the shipped
        file's SHA-256 as ever); another file by the SHA-256 of its canonical JSON; one that cannot
        be resolved by its bytes ("missing" without a file: the run will say why)."""
        try:
            resolved = self.resolved_calibration()
        except ValueError:  # not a usable calibration: key it by its bytes, if it has any
            name = self.calibration if self.calibration in CALIBRATION_NAMES else FILE_IN_KEY
            return name, _file_sha256(str(self.calibration))
        default = resolved if self.calibration is None else _default_calibration(self.scenario_spec)
        if default is not None and _content_sha256(resolved) == _content_sha256(default):
            return None, default.sha256
        if resolved.path is None:
            return PLACEHOLDER, resolved.sha256
        return FILE_IN_KEY, _content_sha256(resolved)


def _check_controller_options(controller: str, scenario: Scenario, options: Any) -> None:
    """A built-in controller's options checked where the run is described (an added controller's
    at build): a typo or an out-of-range value is one line now, not a failed run later. A PPO
    policy is a file's path (read when the run starts: a manifest's run may name a moved one)."""
    if not isinstance(options, dict):
        raise ValueError(f"controller_options must be an object; got {options!r}")
    if not REGISTRY.entry("controller", controller).builtin:
        return
    if controller != "ppo":
        from perimeter_dual.controllers.builders import check_options

        check_options(controller, scenario, options)
        return
    policy = take_options("ppo", options, {"policy": None})["policy"]
    if not isinstance(policy, (str, Path)) or not str(policy):
        raise ValueError(
            f"controller 'ppo' needs a policy file: option policy (--policy FILE) is a policy file's path (made by "
            f"`perimeter-dual train`); got {policy!r}"
        )


def _canonical_plant_options(plant: str, options: Any) -> dict[str, Any]:
    """``plant_options`` checked: only {"meso": MesoParameters fields} on the meso plant."""
    if not isinstance(options, dict):
        raise ValueError(f"plant_options must be an object; got {options!r}")
    unknown = sorted(set(options) - {"meso"})
    if unknown or (options and plant != "meso"):
        raise ValueError(f"plant_options: only 'meso' (on plant 'meso') is allowed; got {sorted(options)} on {plant!r}")
    if "meso" not in options:
        return {}
    from micro.meso import MesoParameters

    return {"meso": MesoParameters.from_dict(options["meso"], where="plant_options.meso").to_dict()}


def _default_calibration(scenario: Scenario) -> ResolvedCalibration | None:
    """The default calibration for ``scenario`` (None when the shipped file is unusable)."""
    try:
        return resolve_calibration(None, scenario)
    except ValueError:
        return None


def _content_sha256(calibration: ResolvedCalibration) -> str:
    """The SHA-256 of a calibration file's canonical JSON (keys sorted, no white space): the
    same content re-indented is the same calibration ("placeholder" for the placeholder)."""
    if calibration.path is None:
        return calibration.sha256
    return _canonical_json_sha256(str(calibration.path), calibration.sha256)


@functools.lru_cache(maxsize=64)
def _canonical_json_sha256(path: str, file_sha256: str) -> str:
    """(cached by the file's bytes' hash, which the caller has just read)"""
    canonical = json.dumps(json.loads(Path(path).read_text()), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def _file_sha256(path: str) -> str:
    """Hex SHA-256 of a file's bytes ("missing" when there is none: the run will say so)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return "missing"


def plant_model_version(plant: str) -> int:
    """The model version of a plant: a constant its package bumps when the plant's dynamics change."""
    return REGISTRY.entry("plant", plant).load_model_version()


def result_versions(plant: str, controller: str) -> dict[str, Any]:
    """The versions a run's key holds: the package's, the plant's model version and the
    libraries the plant and the controller run on (their registry entries': SUMO for micro/meso,
    CasADi, SB3 and torch); an added (not built-in) plant or controller adds its entry point."""
    plant_entry, controller_entry = REGISTRY.entry("plant", plant), REGISTRY.entry("controller", controller)
    installed = versions()
    out = {
        "perimeter-dual": installed["perimeter-dual"],
        "plant_model": plant_model_version(plant),
        **{name: installed.get(name, "absent") for name in plant_entry.libraries + controller_entry.libraries},
    }
    for what, entry in (("plant", plant_entry), ("controller", controller_entry)):
        if entry.key_entry_point is not None:
            out[f"{what}_entry_point"] = entry.key_entry_point
    if plant == "meso":  # a recalibrated meso plant is another plant: its runs go stale
        from micro.meso import shipped_meso_parameters

        out["meso_shipped"] = shipped_meso_parameters().fingerprint()
    return out


#: The composition root's builders, as calibration takes them (its loading runs and replays).
BUILDERS = Builders(plant=build_plant, batch_macro_plant=build_batch_macro_plant, controller=build_controller)
