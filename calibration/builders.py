"""What calibration needs built, handed down by the composition root.

Calibration sits below the composition root (:mod:`perimeter_dual.experiments.factory`), which
hands it the registry's builders. Its loading runs, PI runs and macro replays therefore take a
:class:`Builders`: the root's own builders
(:data:`perimeter_dual.experiments.factory.BUILDERS`), so a loading run builds its plant and its
controller exactly as ``compare`` does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from perimeter_dual.core.types import BatchPlant, Controller, Plant

__all__ = ["Builders"]


@dataclass(frozen=True)
class Builders:
    """The composition root's builders (module-level functions, so worker processes can take them).

    ``plant(name, scenario, *, calibration=None, options=None)``: "macro", "micro" or "meso"
    (options: the plant's own, ``{"meso": ...}`` on "meso").
    ``batch_macro_plant(scenario, calibration)``: the batched macro plant; ``calibration`` may be
    a region model itself (a candidate under fit).
    ``controller(name, scenario, *, calibration=None, options=None)``: "npc", "fixed" (option
    ``rate_veh_h``), "pi" (option ``setpoint_veh``), ...
    """

    plant: Callable[..., Plant]
    batch_macro_plant: Callable[..., BatchPlant]
    controller: Callable[..., Controller]

    def loading_controller(self, job: dict[str, Any]) -> Controller:
        """The controller of a loading job: NPC, a fixed rate (``rate_veh_h``), or PI at
        ``pi_setpoint_veh`` (the fitted critical accumulation, so the job's key changes with it)."""
        from perimeter_dual.core.scenario import Scenario

        name = job["controller"]
        if name == "npc":
            options: dict[str, Any] = {}
        elif name == "fixed":
            options = {"rate_veh_h": float(job["rate_veh_h"])}
        elif name == "pi":
            if job.get("pi_setpoint_veh") is None:
                raise ValueError("loading job: controller 'pi' needs pi_setpoint_veh")
            options = {"setpoint_veh": float(job["pi_setpoint_veh"])}
        else:
            raise ValueError(f"loading job: unknown controller {name!r}; allowed: npc, fixed, pi")
        return self.controller(name, Scenario.from_dict(job["scenario"]), options=options)
