"""The one registry: names to the builders of plants and controllers, and the names of PPO's
state and action designs.

Each entry holds its builder as an *entry point*, ``"package.module:attribute"``, imported on
first use (as Gymnasium's ``register``/``make``), so this module sits at the bottom of the
stack and imports nothing above it. The CLI's choices, the composition root
(:mod:`perimeter_dual.experiments.factory`), RL training, ``compare`` and the tables all read it.

A researcher adds a controller in one call::

    from perimeter_dual.core.registry import register_controller
    register_controller("my-pi", "mypackage.control:build_my_pi", summary="PI with a twist")

after which ``compare``, ``run_specs`` and the tables know it. For the command line, a package
declares it as an entry point (:data:`ENTRY_POINT_GROUPS`; the CLI reads them at start, see
:meth:`Registry.load_installed`), and ``perimeter-dual evaluate --controller my-pi`` runs it.
A builder is called as

- plant: ``builder(scenario, *, calibration, options) -> Plant`` (nothing starts until ``reset``);
- controller: ``builder(scenario, *, calibration, options) -> Controller``;
- regions-controller (several regions, :mod:`perimeter_dual.controllers.regions`): ``builder()``
  -> an object with ``reset(plant)`` and ``act(observation)``, on the macro and the micro
  multi-region plants alike (:func:`register_regions_controller`),

where ``calibration`` is what :mod:`macro.calibration_file` resolves (a name, a file, a resolved
calibration or a region model; None: the default) and ``options`` a dict the builder checks,
refusing any key it does not know (:func:`take_options`).

Entries registered after import (anything but the built-ins) travel to worker processes with
the jobs (:meth:`Registry.added` and :meth:`Registry.restore`), so a spawned worker knows them.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from perimeter_dual.core.scenario import Scenario

if TYPE_CHECKING:
    from perimeter_dual.core.types import Controller, Plant

__all__ = [
    "ENTRY_POINT_GROUPS",
    "KINDS",
    "REGISTRY",
    "Entry",
    "Registry",
    "build_controller",
    "build_plant",
    "build_regions_controller",
    "check_state_design",
    "register_controller",
    "register_plant",
    "register_regions_controller",
    "register_state_design",
    "take_options",
]

#: What the registry holds: plants, controllers, PPO's state designs and its action designs, and
#: the controllers of several regions.
KINDS: tuple[str, ...] = ("plant", "controller", "state", "action", "regions-controller")
_BUILT = ("plant", "controller", "regions-controller")
#: The entry-point groups where other distributions declare plants and controllers.
ENTRY_POINT_GROUPS = {"plant": "perimeter_dual.plants", "controller": "perimeter_dual.controllers"}


@dataclass(frozen=True)
class Entry:
    """One registered name.

    ``entry_point``: ``"package.module:attribute"`` (imported on first use) or the object itself
    (a builder for plants and controllers; None for state and action designs, which
    :mod:`perimeter_dual.rl.spaces` implements). ``summary``: one line for the CLI's help and the
    docs. ``libraries``: the distributions whose versions shape this entry's numbers (a run's key
    holds them). ``model_version``: a plant's ``"package.module:ATTRIBUTE"`` holding an int its
    package bumps when the plant's dynamics change.
    ``calibrated``: a plant or controller that reads a calibration (the macro model; PI's
    set-point, the MPCs' and bang-bang's model); the others take none.
    ``builtin``: shipped with the package (its key holds no entry point).
    """

    kind: str
    name: str
    entry_point: str | Callable[..., Any] | None
    summary: str
    libraries: tuple[str, ...] = ()
    model_version: str | None = None
    calibrated: bool = False
    builtin: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"registry kind must be one of {', '.join(KINDS)}; got {self.kind!r}")
        if not isinstance(self.name, str) or not self.name or self.name != self.name.strip():
            raise ValueError(f"a registered {self.kind} name must be a non-empty string; got {self.name!r}")
        if isinstance(self.entry_point, str) and ":" not in self.entry_point:
            raise ValueError(
                f"{self.kind} {self.name!r}: entry point must be 'package.module:attribute'; got {self.entry_point!r}"
            )
        if self.kind in _BUILT and not (isinstance(self.entry_point, str) or callable(self.entry_point)):
            raise ValueError(
                f"{self.kind} {self.name!r} needs a builder: 'package.module:attribute' or a callable; "
                f"got {self.entry_point!r}"
            )
        if not isinstance(self.summary, str) or not self.summary:
            raise ValueError(f"{self.kind} {self.name!r}: summary must be a non-empty string")

    def load(self) -> Any:
        """The builder (importing its module on first use)."""
        return _load(self.entry_point) if isinstance(self.entry_point, str) else self.entry_point

    def load_model_version(self) -> int:
        """A plant's model version (0 where the entry names none)."""
        return 0 if self.model_version is None else int(_load(self.model_version))

    @property
    def key_entry_point(self) -> str | None:
        """What a run's key holds of this entry: nothing for a built-in (its keys stay as they
        were), the entry point for an added one (a builder registered under the same name
        elsewhere makes other runs)."""
        if self.builtin:
            return None
        ep = self.entry_point
        return ep if isinstance(ep, str) else f"{getattr(ep, '__module__', '?')}:{getattr(ep, '__qualname__', ep)}"


def _load(entry_point: str) -> Any:
    module, _, attribute = entry_point.partition(":")
    target: Any = importlib.import_module(module)
    for part in attribute.split("."):
        target = getattr(target, part)
    return target


class Registry:
    """Names to :class:`Entry`, by kind, in the order they were registered."""

    def __init__(self) -> None:
        self._entries: dict[str, dict[str, Entry]] = {kind: {} for kind in KINDS}

    def register(self, entry: Entry, *, replace: bool = False) -> Entry:
        """Add ``entry``; a name already taken is refused unless ``replace``."""
        taken = self._entries[entry.kind]
        if entry.name in taken and not replace and taken[entry.name] != entry:
            raise ValueError(f"{entry.kind} {entry.name!r} is already registered (pass replace=True to replace it)")
        taken[entry.name] = entry
        return entry

    def unregister(self, kind: str, name: str) -> None:
        """Remove an added entry (a built-in stays)."""
        entry = self.entry(kind, name)
        if entry.builtin:
            raise ValueError(f"{kind} {name!r} is built in and cannot be removed")
        del self._entries[kind][name]

    def names(self, kind: str) -> tuple[str, ...]:
        """Every registered name of ``kind``, in registration order."""
        return tuple(self._kind(kind))

    def entry(self, kind: str, name: str) -> Entry:
        """The entry ``name`` of ``kind``; an unknown name is refused with the allowed ones."""
        entries = self._kind(kind)
        if not isinstance(name, str) or name not in entries:
            raise ValueError(f"unknown {kind} {name!r}; allowed: {', '.join(entries)}")
        return entries[name]

    def entries(self, kind: str) -> tuple[Entry, ...]:
        return tuple(self._kind(kind).values())

    def added(self) -> tuple[Entry, ...]:
        """The entries registered after import (not built in): what a worker process needs."""
        return tuple(e for kind in KINDS for e in self._entries[kind].values() if not e.builtin)

    def restore(self, entries: tuple[Entry, ...]) -> None:
        """Register ``entries`` (from :meth:`added` in another process) where they are missing."""
        for entry in entries:
            self.register(entry, replace=True)

    def load_installed(self) -> tuple[Entry, ...]:
        """Register what other installed distributions declare under the entry-point groups
        :data:`ENTRY_POINT_GROUPS` (``[project.entry-points."perimeter_dual.controllers"]
        my-pi = "mypackage.control:build_my_pi"`` in their pyproject), where the name is free;
        nothing is imported until first use. Returns the entries added."""
        from importlib.metadata import entry_points

        added = []
        for kind, group in ENTRY_POINT_GROUPS.items():
            for point in entry_points(group=group):
                if point.name in self._entries[kind]:
                    continue
                source = point.dist.name if point.dist is not None else "an installed package"
                # an installed controller gets the run's calibration, as every controller did
                calibrated = kind == "controller"
                added.append(
                    self.register(Entry(kind, point.name, point.value, f"from {source}", calibrated=calibrated))
                )
        return tuple(added)

    def _kind(self, kind: str) -> dict[str, Entry]:
        if kind not in self._entries:
            raise ValueError(f"registry kind must be one of {', '.join(KINDS)}; got {kind!r}")
        return self._entries[kind]


def take_options(name: str, options: Mapping[str, Any] | None, defaults: Mapping[str, Any]) -> dict[str, Any]:
    """``defaults`` updated by ``options``; a key ``defaults`` lacks is refused with one line
    naming the builder ``name`` and what it takes (python-control's rule: no keyword ignored)."""
    given = dict(options or {})
    unknown = sorted(set(given) - set(defaults))
    if unknown:
        allowed = ", ".join(sorted(defaults)) or "none"
        raise ValueError(f"{name!r} takes no option(s) {unknown}; allowed: {allowed}")
    return {**defaults, **given}


def build_plant(
    name: str, scenario: Scenario, *, calibration: Any = None, options: dict[str, Any] | None = None
) -> Plant:
    """The registered plant ``name`` for ``scenario`` (nothing starts until ``reset``).
    ``calibration``: the macro model's (None: the default); a plant that reads none refuses one.
    ``options``: the plant's own (e.g. ``{"meso": MesoParameters fields}`` on "meso")."""
    _check_scenario(scenario)
    builder = REGISTRY.entry("plant", name).load()
    plant = builder(scenario, calibration=calibration, options=options)
    if not all(callable(getattr(plant, method, None)) for method in ("reset", "step", "summary", "close")):
        raise ValueError(f"plant {name!r}: its builder returned {plant!r}, not a Plant (reset, step, summary, close)")
    return plant


def build_controller(
    name: str, scenario: Scenario, *, calibration: Any = None, options: dict[str, Any] | None = None
) -> Controller:
    """The registered controller ``name`` with its ``options`` (each builder lists and checks its
    own; unknown ones are refused); PI's set-point, the MPC's and bang-bang's model come from
    ``calibration`` (None: the default calibration). See
    :mod:`perimeter_dual.controllers.builders` and :func:`perimeter_dual.rl.controller.build_ppo`."""
    _check_scenario(scenario)
    if options is not None and not isinstance(options, dict):
        raise ValueError(f"controller {name!r}: options must be an object; got {options!r}")
    entry = REGISTRY.entry("controller", name)
    if calibration is not None and not entry.calibrated:
        raise ValueError(
            f"controller {name!r} reads no calibration (a calibration is for the macro model, PI's set-point and "
            f"the MPC's and bang-bang's model); got {calibration!r}: pass None"
        )
    controller = entry.load()(scenario, calibration=calibration, options=options)
    if not all(callable(getattr(controller, method, None)) for method in ("reset", "act")):
        raise ValueError(f"controller {name!r}: its builder returned {controller!r}, not a Controller (reset, act)")
    label = getattr(controller, "name", name)
    if not isinstance(label, str) or not label:
        raise ValueError(f"controller {name!r}: its name must be a non-empty string; got {label!r}")
    return controller


def _check_scenario(scenario: Any) -> None:
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a Scenario; got {type(scenario).__name__} (Scenario.from_dict makes one)")


def register_controller(
    name: str,
    entry_point: str | Callable[..., Any],
    *,
    summary: str,
    libraries: tuple[str, ...] = (),
    calibrated: bool = True,
    replace: bool = False,
) -> Entry:
    """Register a controller builder (see the module docstring) in :data:`REGISTRY`; ``calibrated``:
    it reads the run's calibration (False: it is given none, and refuses one)."""
    entry = Entry("controller", name, entry_point, summary, libraries=libraries, calibrated=calibrated)
    return REGISTRY.register(entry, replace=replace)


def register_plant(
    name: str,
    entry_point: str | Callable[..., Any],
    *,
    summary: str,
    libraries: tuple[str, ...] = (),
    model_version: str | None = None,
    calibrated: bool = False,
    replace: bool = False,
) -> Entry:
    """Register a plant builder (see the module docstring) in :data:`REGISTRY`; ``calibrated``: it
    reads the run's calibration."""
    entry = Entry(
        "plant", name, entry_point, summary, libraries=libraries, model_version=model_version, calibrated=calibrated
    )
    return REGISTRY.register(entry, replace=replace)


def register_state_design(
    name: str, entry_point: str | Any, *, summary: str, libraries: tuple[str, ...] = (), replace: bool = False
) -> Entry:
    """Register a PPO state design in :data:`REGISTRY`: ``"package.module:attribute"`` (imported on
    first use) or the object itself, with ``dimension`` (an int >= 1) and ``features(observation,
    scales)`` (see :mod:`perimeter_dual.rl.state_designs`); ``train(state=name)`` then trains on it
    and a policy saved with it runs wherever the name is registered."""
    if entry_point is None:
        raise ValueError(f"state design {name!r} needs its object or 'package.module:attribute'; got None")
    if not isinstance(entry_point, str):
        check_state_design(name, entry_point)
    entry = Entry("state", name, entry_point, summary, libraries=libraries)
    return REGISTRY.register(entry, replace=replace)


def register_regions_controller(
    name: str,
    entry_point: str | Callable[..., Any],
    *,
    summary: str,
    libraries: tuple[str, ...] = (),
    replace: bool = False,
) -> Entry:
    """Register a multi-region controller in :data:`REGISTRY`: ``builder()`` returns an object with
    ``reset(plant)`` and ``act(observation) -> (gate_rate_veh_h, boundary_control)`` (see
    :mod:`perimeter_dual.controllers.regions`); ``regions compare`` then runs it on both plants."""
    return REGISTRY.register(Entry("regions-controller", name, entry_point, summary, libraries), replace=replace)


def build_regions_controller(name: str, options: Mapping[str, Any] | None = None) -> Any:
    """A new multi-region controller of registered ``name``, its builder given ``options`` as
    keywords (``ppo-regions``: ``policy``); one line naming the registered ones for another
    name, and one for options its builder does not take."""
    builder = REGISTRY.entry("regions-controller", name).load()
    try:
        return builder(**dict(options or {}))
    except TypeError as exc:
        if options and "argument" in str(exc):
            raise ValueError(f"regions-controller {name!r} takes no option(s) {sorted(options)}") from None
        raise


def check_state_design(name: str, design: Any) -> None:
    """ValueError unless ``design`` has what a state design supplies: ``dimension`` (an int >= 1)
    and ``features``."""
    dimension = getattr(design, "dimension", None)
    if isinstance(dimension, bool) or not isinstance(dimension, int) or dimension < 1:
        raise ValueError(f"state design {name!r}: dimension must be an int >= 1; got {dimension!r}")
    if not callable(getattr(design, "features", None)):
        raise ValueError(f"state design {name!r}: {design!r} has no features(observation, scales)")


_SUMO = ("eclipse-sumo", "libsumo")
#: The built-ins: (kind, name, entry point, summary, libraries, model version).
_BUILTINS: tuple[tuple[str, str, str | None, str, tuple[str, ...], str | None], ...] = (
    ("plant", "macro", "macro.builders:build_macro_plant", "the MFD/NTM model calibrated from SUMO", (),
     "macro.plant:MODEL_VERSION"),
    ("plant", "micro", "micro.builders:build_micro_plant", "SUMO, microscopic (libsumo)", _SUMO,
     "micro.plant:MODEL_VERSION"),
    ("plant", "meso", "micro.builders:build_meso_plant", "SUMO's mesoscopic mode", _SUMO,
     "micro.plant:MODEL_VERSION"),
    ("controller", "npc", "perimeter_dual.controllers.builders:build_npc", "no perimeter control", (), None),
    ("controller", "fixed", "perimeter_dual.controllers.builders:build_fixed", "one fixed rate", (), None),
    ("controller", "pi", "perimeter_dual.controllers.builders:build_pi", "PI feedback gating", (), None),
    ("controller", "pi-balanced", "perimeter_dual.controllers.builders:build_pi_balanced",
     "PI's total split over the gates by queue balancing", (), None),
    ("controller", "bang-bang", "perimeter_dual.controllers.builders:build_bang_bang",
     "all open below the critical accumulation, all shut above", ("casadi",), None),
    ("controller", "mpc", "perimeter_dual.controllers.builders:build_mpc", "CasADi MPC on the NTM",
     ("casadi",), None),
    ("controller", "mpc-gates", "perimeter_dual.controllers.builders:build_mpc_gates",
     "MPC with one rate per class of gates", ("casadi",), None),
    ("controller", "ppo", "perimeter_dual.rl.controller:build_ppo", "a PPO policy file",
     ("stable-baselines3", "torch"), None),
    ("state", "1d", None, "[D_p]", (), None),
    ("state", "2d", None, "[D_p, D_f]", (), None),
    ("state", "6d", None, "[D_p, D_f, n12, n22, n21, n11]", (), None),
    ("action", "homogeneous", None, "one rate for every gate", (), None),
    ("action", "balanced", None, "one total, split by queue balancing", (), None),
    ("action", "per-class", None, "one rate per class of gates", (), None),
    ("action", "per-gate", None, "one rate per gate", (), None),
    ("action", "pi-residual", None, "PI's rate corrected, split by queue balancing", (), None),
    ("action", "pi-residual-homogeneous", None, "PI's rate corrected, split as PI splits it", (), None),
    ("regions-controller", "npc", "perimeter_dual.controllers.regions:NoControlRegions",
     "every outer gate and boundary open", (), None),
    ("regions-controller", "pi-outer", "perimeter_dual.controllers.regions:OuterPI",
     "single-region PI on the outer perimeter, the boundaries open", (), None),
    ("regions-controller", "greedy", "perimeter_dual.controllers.regions:GreedyRegions",
     "the greedy feedback of Geroliminis, Haddad and Ramezani (2013)", (), None),
    ("regions-controller", "pi-regions", "perimeter_dual.controllers.regions:RegionsPI",
     "one PI loop per boundary and per outer gate", (), None),
    ("regions-controller", "mpc-regions", "perimeter_dual.controllers.regions_mpc:build_mpc_regions",
     "multi-region MPC on the calibrated model (TTS, 10 cycles ahead)", ("casadi",), None),
    ("regions-controller", "ppo-regions", "perimeter_dual.rl.regions_ppo:build_ppo_regions",
     "a multi-region PPO policy (regions train), one action per boundary", ("stable-baselines3", "torch"), None),
)  # fmt: skip


#: The built-ins that read the run's calibration.
_CALIBRATED = {
    ("plant", "macro"),
    *(("controller", name) for name in ("pi", "pi-balanced", "bang-bang", "mpc", "mpc-gates")),
}


def _with_builtins() -> Registry:
    registry = Registry()
    for kind, name, entry_point, summary, libraries, model_version in _BUILTINS:
        calibrated = (kind, name) in _CALIBRATED
        entry = Entry(kind, name, entry_point, summary, libraries, model_version, calibrated, builtin=True)
        registry.register(entry)
    return registry


#: The package's registry (the built-ins, then whatever is registered at run time).
REGISTRY = _with_builtins()
