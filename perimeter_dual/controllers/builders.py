"""The controllers' builders, as the registry names them (:mod:`perimeter_dual.core.registry`).

Each takes ``(scenario, *, calibration, options)``: PI's set-point, the MPC's and bang-bang's
model come from ``calibration`` (None: the default calibration), and ``options`` holds only
the keys a builder lists, each checked where it enters (a ``bool`` is not a number; rates and
set-points are real, finite and within what the scenario's physics allows).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from macro.builders import CalibrationLike, region_model_for
from perimeter_dual.controllers.bang_bang import BangBangController
from perimeter_dual.controllers.basic import FixedRate, NoControl, PIController, PIGains, pi_gains_from_mfd
from perimeter_dual.controllers.per_gate import QueueBalancedPI
from perimeter_dual.core.imported_site import ImportedSite
from perimeter_dual.core.registry import take_options
from perimeter_dual.core.scenario import Scenario

__all__ = [
    "build_bang_bang",
    "build_fixed",
    "build_mpc",
    "build_mpc_gates",
    "build_npc",
    "build_pi",
    "build_pi_balanced",
    "check_options",
    "pi_gains_for",
    "real_option",
]

Options = Mapping[str, Any] | None


def real_option(
    controller: str, name: str, value: Any, *, low: float, high: float = math.inf, low_open: bool = False
) -> float:
    """``value`` as a float if it is a real, finite number in [low, high] (``(low, high]`` with
    ``low_open``); else one line naming the controller, the option and what is allowed."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and value <= high
    if not ok:
        if math.isfinite(high):
            bound = f"in {'(' if low_open else '['}{float(low)!r}, {float(high)!r}]"
        else:
            bound = f"a finite number {'>' if low_open else '>='} {float(low)!r}"
        raise ValueError(f"controller {controller!r}: option {name} must be {bound}; got {value!r}")
    return float(value)


def build_npc(scenario: Scenario, *, calibration: CalibrationLike = None, options: Options = None) -> NoControl:
    """No perimeter control (no options)."""
    take_options("npc", options, {})
    return NoControl()


def build_fixed(scenario: Scenario, *, calibration: CalibrationLike = None, options: Options = None) -> FixedRate:
    """One rate for every meter in every cycle: ``rate_veh_h`` (default: the middle of the bounds),
    within the scenario's rate bounds [veh/h per meter]."""
    return FixedRate(_fixed_rate(scenario, options))


def _fixed_rate(scenario: Scenario, options: Options) -> float:
    middle = 0.5 * (scenario.min_rate_veh_h + scenario.max_rate_veh_h)
    o = take_options("fixed", options, {"rate_veh_h": middle})
    return real_option(
        "fixed", "rate_veh_h", o["rate_veh_h"], low=scenario.min_rate_veh_h, high=scenario.max_rate_veh_h
    )


_PI_DEFAULTS = {"setpoint_veh": None, "setpoint_fraction": 1.0, "closed_loop_pole": 0.8}


def _pi_options(name: str, scenario: Scenario, options: Options) -> tuple[float | None, float, float]:
    """PI's options checked: the set-point (None: the calibration's critical accumulation), its
    fraction and the closed-loop pole."""
    o = take_options(name, options, _PI_DEFAULTS)
    storage = scenario.site.region_storage_veh
    setpoint = o["setpoint_veh"]
    if setpoint is not None:
        setpoint = real_option(name, "setpoint_veh", setpoint, low=0.0, high=storage, low_open=True)
    fraction = real_option(name, "setpoint_fraction", o["setpoint_fraction"], low=0.0, low_open=True)
    pole = real_option(name, "closed_loop_pole", o["closed_loop_pole"], low=0.0, high=0.999999)
    return setpoint, fraction, pole


def _pi_gains(name: str, scenario: Scenario, calibration: CalibrationLike, options: Options) -> PIGains:
    setpoint, fraction, pole = _pi_options(name, scenario, options)
    if setpoint is not None and isinstance(scenario.site, ImportedSite) and calibration is None:
        # a set-point from the site's measured MFD: held below the region's storage (checked above)
        return pi_gains_from_mfd(setpoint, scenario.control_cycle_s, setpoint_fraction=fraction, closed_loop_pole=pole)
    model = region_model_for(scenario, calibration)
    gains = pi_gains_for(scenario, model, setpoint, setpoint_fraction=fraction, closed_loop_pole=pole)
    if gains.setpoint_veh >= model.jam_accumulation_veh:
        raise ValueError(
            f"controller {name!r}: set-point {gains.setpoint_veh:.0f} veh is at or past the calibration's jam "
            f"accumulation ({model.jam_accumulation_veh:.0f} veh); allowed: setpoint_fraction < "
            f"{model.jam_accumulation_veh / model.critical_accumulation_veh:.2f} of the critical accumulation"
        )
    return gains


def build_pi(scenario: Scenario, *, calibration: CalibrationLike = None, options: Options = None) -> PIController:
    """PI on the total inflow, split evenly: ``setpoint_veh`` (absolute, instead of the
    calibration's critical accumulation; below jam), ``setpoint_fraction``, ``closed_loop_pole``."""
    return PIController(_pi_gains("pi", scenario, calibration, options))


def build_pi_balanced(
    scenario: Scenario, *, calibration: CalibrationLike = None, options: Options = None
) -> QueueBalancedPI:
    """PI's total split over the gates by queue balancing (PI's options)."""
    return QueueBalancedPI(_pi_gains("pi-balanced", scenario, calibration, options))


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


def build_bang_bang(
    scenario: Scenario, *, calibration: CalibrationLike = None, options: Options = None
) -> BangBangController:
    """All open below the model's critical accumulation, all shut above (no options)."""
    take_options("bang-bang", options, {})
    return BangBangController(model=region_model_for(scenario, calibration))


def _refuse_imported_site(name: str, scenario: Scenario) -> None:
    if isinstance(scenario.site, ImportedSite):
        raise ValueError(
            f"controller {name!r} does not run on the imported site {scenario.site.name!r} yet: its prediction "
            "reads the grid's demand profile, not a site's trip table"
        )


_MPC_DEFAULTS = {"horizon_cycles": 20, "accumulation_correction": 0.0}


def _mpc_options(name: str, scenario: Scenario, o: dict[str, Any]) -> Any:
    """:class:`~perimeter_dual.controllers.mpc_model.MPCOptions` from a builder's options; a
    horizon longer than the episode is refused with the bound (no solve needs it)."""
    from perimeter_dual.controllers.mpc_model import MPCOptions

    horizon = o["horizon_cycles"]
    cycles = scenario.n_control_cycles
    if isinstance(horizon, int) and not isinstance(horizon, bool) and horizon > cycles:
        raise ValueError(
            f"controller {name!r}: option horizon_cycles must be <= {cycles}, the episode's control cycles "
            f"({scenario.episode_cap_s:g} s / {scenario.control_cycle_s:g} s); got {horizon}"
        )
    return MPCOptions(horizon_cycles=horizon, accumulation_correction=o["accumulation_correction"])


def build_mpc(scenario: Scenario, *, calibration: CalibrationLike = None, options: Options = None) -> Any:
    """The CasADi MPC on the NTM: ``horizon_cycles`` (at most the episode's cycles),
    ``accumulation_correction`` (offset-free prediction, see :mod:`perimeter_dual.controllers.mpc`)."""
    from perimeter_dual.controllers.mpc import MPCController

    _refuse_imported_site("mpc", scenario)
    mpc_options = _mpc_options("mpc", scenario, take_options("mpc", options, _MPC_DEFAULTS))
    return MPCController(model=region_model_for(scenario, calibration), options=mpc_options)


def build_mpc_gates(scenario: Scenario, *, calibration: CalibrationLike = None, options: Options = None) -> Any:
    """The MPC with one rate per class of gates: the MPC's options and ``spillback_weight``."""
    from perimeter_dual.controllers.mpc_gates import GateClassMPC

    _refuse_imported_site("mpc-gates", scenario)
    mpc_options, weight = _mpc_gates_options(scenario, options)
    model = region_model_for(scenario, calibration)
    return GateClassMPC(model=model, options=mpc_options, spillback_weight=weight)


def _mpc_gates_options(scenario: Scenario, options: Options) -> tuple[Any, float]:
    o = take_options("mpc-gates", options, {**_MPC_DEFAULTS, "spillback_weight": 1.0})
    weight = real_option("mpc-gates", "spillback_weight", o.pop("spillback_weight"), low=0.0)
    return _mpc_options("mpc-gates", scenario, o), weight


#: Each built-in controller's options, checked as its builder checks them.
_OPTION_CHECKS: dict[str, Any] = {
    "npc": lambda scenario, options: take_options("npc", options, {}),
    "fixed": _fixed_rate,
    "pi": lambda scenario, options: _pi_options("pi", scenario, options),
    "pi-balanced": lambda scenario, options: _pi_options("pi-balanced", scenario, options),
    "bang-bang": lambda scenario, options: take_options("bang-bang", options, {}),
    "mpc": lambda scenario, options: _mpc_options("mpc", scenario, take_options("mpc", options, _MPC_DEFAULTS)),
    "mpc-gates": _mpc_gates_options,
}


def check_options(name: str, scenario: Scenario, options: Options) -> None:
    """A built-in controller's options checked as its builder checks them, without building it
    (no calibration read, no solver set up): a run refused where it is described, not where it
    starts. What needs the calibration (PI's set-point below its jam) is checked at build."""
    _OPTION_CHECKS[name](scenario, options)
