"""The composition root: the only place that builds plants and controllers from names."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calibration.builders import Builders
from perimeter_dual.controllers import (
    FixedRate,
    NoControl,
    PIController,
    PIGains,
    QueueBalancedPI,
    pi_gains_from_mfd,
)
from perimeter_dual.core.scenario import Scenario
from perimeter_dual.core.store import run_key
from perimeter_dual.core.types import BatchPlant, Controller, Plant
from perimeter_dual.core.versions import versions

if TYPE_CHECKING:
    from macro.calibration_file import ResolvedCalibration
    from macro.ntm import RegionModel

    #: What the builders take as a calibration: a name ("shipped", "placeholder"), a file, a
    #: resolved calibration, a region model itself (calibration's candidates under fit), or None
    #: for the default.
    CalibrationLike = str | Path | ResolvedCalibration | RegionModel | None

__all__ = [
    "BUILDERS",
    "CONTROLLERS",
    "PLANTS",
    "RunSpec",
    "build_batch_macro_plant",
    "build_controller",
    "build_plant",
    "plant_model_version",
    "region_model_for",
    "resolve_calibration",
    "result_versions",
]

PLANTS = ("macro", "micro", "meso")
#: What a key holds in place of a file's path: the file is keyed by its SHA-256 alone.
FILE_IN_KEY = "<file: keyed by its sha256>"
CONTROLLERS = ("npc", "fixed", "pi", "pi-balanced", "bang-bang", "mpc", "mpc-gates", "ppo")


@dataclass(frozen=True)
class RunSpec:
    """One episode, fully described: what a worker process needs to run it, and its key.

    ``scenario``: the scenario's fields. ``calibration``: the calibration of the macro model,
    the MPC and the PI set-point: "shipped", "placeholder", a file's path, or None for the
    default (:data:`macro.calibration_file.DEFAULT_CALIBRATION`: the shipped calibration where
    it fits the scenario's network). ``controller_options``: e.g.
    ``{"rate_veh_h": 150}`` for "fixed", ``{"horizon_cycles": 20}`` for "mpc",
    ``{"policy": "path/to/policy.zip"}`` for "ppo". ``plant_options``: ``{"meso": {...}}``
    (meso only: :class:`micro.meso.MesoParameters` fields; empty: the shipped meso calibration).
    """

    plant: str
    controller: str
    seed: int
    scenario: dict[str, Any]
    calibration: str | None = None
    controller_options: dict[str, Any] = field(default_factory=dict)
    plant_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS}; got {self.plant!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}; got {self.controller!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer; got {self.seed!r}")
        # validated, and canonical: a scenario given as {"peakedness": 2} keys as the one with 2.0
        object.__setattr__(self, "scenario", Scenario.from_dict(self.scenario).to_dict())
        object.__setattr__(self, "plant_options", _canonical_plant_options(self.plant, self.plant_options))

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
        plant model version makes a new run; a file moved or copied elsewhere keeps its runs."""
        from macro.calibration_file import CALIBRATION_NAMES

        hashes = {"calibration": _calibration_sha256(self.calibration, self.scenario_spec)}
        spec = self.to_dict()
        if self.calibration is not None and str(self.calibration) not in CALIBRATION_NAMES:
            spec["calibration"] = FILE_IN_KEY
        policy = self.controller_options.get("policy")
        if policy is not None:
            hashes["policy"] = _file_sha256(policy)
            spec["controller_options"] = {**self.controller_options, "policy": FILE_IN_KEY}
        return {**spec, "file_sha256": hashes, "versions": result_versions(self.plant, self.controller)}

    def key(self) -> str:
        """The store key of this run (see :meth:`store_spec`)."""
        return run_key(self.store_spec())

    @property
    def scenario_spec(self) -> Scenario:
        return Scenario.from_dict(self.scenario)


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


def _file_sha256(path: str) -> str:
    """Hex SHA-256 of a file's bytes ("missing" when there is none: the run will say so)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return "missing"


def _calibration_sha256(calibration: str | None, scenario: Scenario) -> str:
    """The SHA-256 of the calibration as resolved for ``scenario`` ("default" and "shipped" included;
    "placeholder" for the placeholder model); of the file's bytes when it cannot be resolved, or
    "missing" without a file (the run will say why)."""
    try:
        return resolve_calibration(calibration, scenario).sha256
    except ValueError:  # not a usable calibration: key it by its bytes, if it has any
        return _file_sha256(str(calibration))


def plant_model_version(plant: str) -> int:
    """The model version of a plant: a constant its package bumps when the plant's dynamics change."""
    if plant == "macro":
        from macro.plant import MODEL_VERSION
    elif plant in ("micro", "meso"):
        from micro.plant import MODEL_VERSION
    else:
        raise ValueError(f"plant must be one of {PLANTS}; got {plant!r}")
    return int(MODEL_VERSION)


#: Libraries whose version shapes a run's numbers, by plant and by controller.
_PLANT_LIBRARIES = {"macro": (), "micro": ("eclipse-sumo", "libsumo"), "meso": ("eclipse-sumo", "libsumo")}
_CONTROLLER_LIBRARIES = {
    "mpc": ("casadi",),
    "mpc-gates": ("casadi",),
    "bang-bang": ("casadi",),
    "ppo": ("stable-baselines3", "torch"),
}


def result_versions(plant: str, controller: str) -> dict[str, Any]:
    """The versions a run's key holds: the package's, the plant's model version and the
    libraries the plant and the controller run on (SUMO for micro/meso, CasADi, SB3 and torch)."""
    installed = versions()
    libraries = _PLANT_LIBRARIES[plant] + _CONTROLLER_LIBRARIES.get(controller, ())
    out = {
        "perimeter-dual": installed["perimeter-dual"],
        "plant_model": plant_model_version(plant),
        **{name: installed.get(name, "absent") for name in libraries},
    }
    if plant == "meso":  # a recalibrated meso plant is another plant: its runs go stale
        from micro.meso import shipped_meso_parameters

        out["meso_shipped"] = shipped_meso_parameters().fingerprint()
    return out


def resolve_calibration(
    calibration: str | Path | ResolvedCalibration | None, scenario: Scenario
) -> ResolvedCalibration:
    """A calibration name resolved once into its region model and content hash (see
    :func:`macro.calibration_file.resolve`; None: the default, the shipped calibration where it
    fits the scenario's network). An already resolved calibration is returned as it is."""
    from macro.calibration_file import ResolvedCalibration, resolve

    if isinstance(calibration, ResolvedCalibration):
        return calibration
    return resolve(calibration, scenario)


def region_model_for(scenario: Scenario, calibration: CalibrationLike) -> RegionModel:
    """The macro region model of a calibration (see :func:`resolve_calibration`); a region model
    is its own."""
    from macro.ntm import RegionModel

    if isinstance(calibration, RegionModel):
        return calibration
    return resolve_calibration(calibration, scenario).model


def build_plant(
    name: str, scenario: Scenario, *, calibration: CalibrationLike = None, meso: dict[str, Any] | None = None
) -> Plant:
    """The plant ``name`` ("macro", "micro", "meso") for ``scenario``; the macro plant's region model
    is ``calibration``'s (None: the default calibration); the meso plant's parameters are ``meso``
    (:class:`micro.meso.MesoParameters` fields; None: the shipped meso calibration). Nothing
    starts until ``reset``."""
    if meso is not None and name != "meso":
        raise ValueError(f"meso parameters are for plant 'meso'; got plant {name!r}")
    if name == "macro":
        from macro.plant import MacroPlant

        return MacroPlant(scenario, region_model_for(scenario, calibration))
    if name in ("micro", "meso"):
        from micro import MesoParameters, MicroOptions, MicroPlant

        options = MicroOptions(meso=None if meso is None else MesoParameters.from_dict(meso))
        return MicroPlant(scenario, mode=name, options=options)
    raise ValueError(f"unknown plant {name!r}; allowed: {', '.join(PLANTS)}")


def build_batch_macro_plant(scenario: Scenario, calibration: CalibrationLike = None) -> BatchPlant:
    """An empty batched macro plant (:class:`macro.plant.BatchMacroPlant`) with ``calibration``'s model."""
    from macro.plant import BatchMacroPlant

    return BatchMacroPlant(scenario, region_model_for(scenario, calibration))


def build_controller(
    name: str,
    scenario: Scenario,
    *,
    calibration: CalibrationLike = None,
    options: dict[str, Any] | None = None,
) -> Controller:
    """The controller ``name`` with its ``options``; PI's set-point, the MPC's and bang-bang's model
    come from ``calibration`` (None: the default calibration). Unknown options are refused.

    Options: "fixed" ``rate_veh_h``; "pi" and "pi-balanced" (PI's total split over the gates by
    queue balancing) ``setpoint_veh`` (an absolute set-point instead of the calibration's critical
    accumulation), ``setpoint_fraction``, ``closed_loop_pole``; "mpc"
    ``horizon_cycles``, ``accumulation_correction`` (offset-free prediction, see :mod:`macro.mpc`);
    "mpc-gates" those and ``spillback_weight``; "ppo" ``policy`` (a file)."""
    options = dict(options or {})
    if name == "npc":
        _no_options(name, options)
        return NoControl()
    if name == "fixed":
        rate = options.pop("rate_veh_h", 0.5 * (scenario.min_rate_veh_h + scenario.max_rate_veh_h))
        _no_options(name, options)
        return FixedRate(rate)
    if name in ("pi", "pi-balanced"):
        setpoint = options.pop("setpoint_veh", None)
        fraction = options.pop("setpoint_fraction", 1.0)
        pole = options.pop("closed_loop_pole", 0.8)
        _no_options(name, options)
        gains = pi_gains_for(scenario, calibration, setpoint, setpoint_fraction=fraction, closed_loop_pole=pole)
        return PIController(gains) if name == "pi" else QueueBalancedPI(gains)
    if name == "bang-bang":
        _no_options(name, options)
        from macro.mpc import BangBangController

        return BangBangController(model=region_model_for(scenario, calibration))
    if name == "mpc":
        from macro.mpc import MPCController

        mpc_options = _mpc_options(options)
        _no_options(name, options)
        return MPCController(model=region_model_for(scenario, calibration), options=mpc_options)
    if name == "mpc-gates":
        from macro.mpc_gates import GateClassMPC

        mpc_options = _mpc_options(options)
        weight = options.pop("spillback_weight", 1.0)
        _no_options(name, options)
        model = region_model_for(scenario, calibration)
        return GateClassMPC(model=model, options=mpc_options, spillback_weight=weight)
    if name == "ppo":
        policy = options.pop("policy", None)
        _no_options(name, options)
        if policy is None:
            raise ValueError("controller 'ppo' needs a policy file: --policy FILE (made by `perimeter-dual train`)")
        if not Path(policy).is_file():
            raise ValueError(f"--policy {policy}: no such file")
        from perimeter_dual.rl.controller import PPOController

        return PPOController.from_file(policy)
    raise ValueError(f"unknown controller {name!r}; allowed: {', '.join(CONTROLLERS)}")


def pi_gains_for(
    scenario: Scenario,
    calibration: CalibrationLike,
    setpoint_veh: float | None = None,
    *,
    setpoint_fraction: float = 1.0,
    closed_loop_pole: float = 0.8,
) -> PIGains:
    """PI's gains on ``scenario``: the set-point ``setpoint_veh`` or (None) the critical
    accumulation of ``calibration``'s region model, by :func:`pi_gains_from_mfd` (the "pi" and
    "pi-balanced" controllers, and the PI law a pi-residual policy corrects)."""
    if setpoint_veh is None:
        setpoint_veh = region_model_for(scenario, calibration).critical_accumulation_veh
    return pi_gains_from_mfd(
        float(setpoint_veh),
        scenario.control_cycle_s,
        setpoint_fraction=setpoint_fraction,
        closed_loop_pole=closed_loop_pole,
    )


#: The composition root's builders, as calibration takes them (its loading runs and replays).
BUILDERS = Builders(plant=build_plant, batch_macro_plant=build_batch_macro_plant, controller=build_controller)


def _mpc_options(options: dict[str, Any]) -> Any:
    """The MPC's options from a controller's: ``horizon_cycles`` and ``accumulation_correction``
    (taken out of ``options``; the rest of :class:`macro.mpc.MPCOptions` at its defaults)."""
    from macro.mpc import MPCOptions

    defaults = MPCOptions()
    return MPCOptions(
        horizon_cycles=options.pop("horizon_cycles", defaults.horizon_cycles),
        accumulation_correction=options.pop("accumulation_correction", defaults.accumulation_correction),
    )


def _no_options(name: str, options: dict[str, Any]) -> None:
    if options:
        raise ValueError(f"controller {name!r} takes no option(s) {sorted(options)}")
