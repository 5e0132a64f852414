"""The microscopic plant: the study's testbed in SUMO through libsumo (and SUMO's meso mode).

Public API: :class:`MicroPlant` (the Plant), :class:`MicroOptions`, :func:`build_network`,
:func:`write_episode_files` (a .sumocfg for sumo / sumo-gui), :class:`MesoParameters` and
:func:`shipped_meso_parameters` (the meso mode's calibrated parameters). Nothing starts at import.
"""

from micro.episode import EpisodeFiles, MicroOptions, write_episode_files
from micro.meso import MesoParameters, shipped_meso_parameters
from micro.network import NetworkFiles, NetworkLayout, SignalTiming, build_network, layout
from micro.plant import RECOVERING_DEMAND_SCALE, MicroPlant
from micro.sumo_tools import SumoNotFoundError

__all__ = [
    "RECOVERING_DEMAND_SCALE",
    "EpisodeFiles",
    "MesoParameters",
    "MicroOptions",
    "MicroPlant",
    "NetworkFiles",
    "NetworkLayout",
    "SignalTiming",
    "SumoNotFoundError",
    "build_network",
    "layout",
    "shipped_meso_parameters",
    "write_episode_files",
]
