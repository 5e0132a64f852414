"""What one SUMO episode runs on: the plant's options, the episode's files (routes, detectors,
sumocfg) written from the scenario and the replication seed, and the private directory that
holds them (swept when its process is gone)."""

from __future__ import annotations

import os
import re
import shutil
import socket
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from micro.meso import MesoParameters, shipped_meso_parameters
from micro.network import NetworkFiles, SignalTiming, build_network
from perimeter_dual.core.demand import EXOGENOUS, Trips, replication_rng, sample_trips
from perimeter_dual.core.scenario import Scenario

__all__ = [
    "MODES",
    "EpisodeFiles",
    "MicroOptions",
    "behaviour_args",
    "episode_directory",
    "remove_orphaned_episode_directories",
    "write_episode_files",
]

#: The SUMO plant's modes: microscopic, and SUMO's mesoscopic model.
MODES = ("micro", "meso")
#: An episode's private directory: ``perimeter-dual-<mode>-<host>-<pid>-<random>`` in the system's
#: temporary directory (kept files: ``perimeter-dual-<mode>-kept-<random>``, never swept).
_EPISODE_DIR = "perimeter-dual-{mode}-{host}-"
#: SUMO's default passenger car, except lcKeepRight = 0: in town there is no keep-right rule,
#: drivers use both lanes (with the default 1 the right lane carries most queues; see README).
_CAR = 'vClass="passenger" length="5" minGap="2.5" accel="2.6" decel="4.5" sigma="0.5" tau="1" lcKeepRight="0"'


@dataclass(frozen=True)
class MicroOptions:
    """Options of the SUMO plant (everything that is not the scenario).

    Routing: every trip is routed by SUMO at insertion on travel times disturbed by a random
    factor drawn per edge from [1, ``routing_random_factor``) (stochastic route choice, seeded
    per replication); with ``rerouting_period_s`` > 0 every vehicle also re-plans its route that
    often on smoothed current travel times (SUMO's rerouting device), as drivers do in
    congestion.

    ``time_to_teleport_s``: a vehicle stuck that long is teleported (counted, never hidden);
    <= 0 disables teleports (in meso, :attr:`~micro.meso.MesoParameters.time_to_teleport_s`
    replaces it where set). ``meter_green_s``: green per release slot [s] (one vehicle per
    lane). ``stall_cycles``: the episode ends with status STALLED after that many control
    cycles without any arrival while vehicles are present. ``cache_dir``: network cache (default
    ``~/.cache/perimeter-dual`` or ``$PERIMETER_DUAL_CACHE``). ``keep_files``: keep the episode's
    run directory (trips, tripinfo, a .sumocfg) after close, for inspection in sumo-gui.
    ``time_to_impatience_s``: SUMO's junction impatience (minor-road vehicles that waited this
    long start to force their way in). ``inner_origin``: where inner trips enter, "connector"
    (on their 1-lane connector, merging into the grid; the study's layout) or "link" (inserted
    straight onto the grid edge the connector joins, when there is room, as Aimsun's centroids do).
    ``meso``: the meso model's parameters (:class:`~micro.meso.MesoParameters`; None: the
    shipped calibration, :func:`~micro.meso.shipped_meso_parameters`); micro ignores them.
    """

    routing_random_factor: float = 2.0
    rerouting_period_s: float = 120.0
    time_to_teleport_s: float = 300.0
    time_to_impatience_s: float = 180.0
    meter_green_s: float = 1.0
    stall_cycles: int = 6
    step_length_s: float = 1.0
    cache_dir: Path | None = None
    keep_files: bool = False
    signal_timing: SignalTiming = field(default_factory=SignalTiming)
    inner_origin: str = "link"
    meso: MesoParameters | None = None

    def __post_init__(self) -> None:
        if not self.routing_random_factor >= 1.0:
            raise ValueError(f"routing_random_factor must be >= 1; got {self.routing_random_factor}")
        if not self.rerouting_period_s >= 0:
            raise ValueError(f"rerouting_period_s must be >= 0 s; got {self.rerouting_period_s}")
        if not self.meter_green_s >= 1.0:
            raise ValueError(f"meter_green_s must be >= 1 s; got {self.meter_green_s}")
        if not (isinstance(self.stall_cycles, int) and self.stall_cycles >= 1):
            raise ValueError(f"stall_cycles must be an integer >= 1; got {self.stall_cycles!r}")
        if self.inner_origin not in ("connector", "link"):
            raise ValueError(f"inner_origin must be 'connector' or 'link'; got {self.inner_origin!r}")
        if not self.step_length_s > 0:
            raise ValueError(f"step_length_s must be > 0 s; got {self.step_length_s}")


@dataclass(frozen=True)
class EpisodeFiles:
    """The files of one episode: a .sumocfg the bare ``sumo`` binary or sumo-gui can run."""

    directory: Path
    sumocfg: Path
    routes: Path
    detectors: Path
    tripinfo: Path
    edgedata: Path
    summary: Path
    sumo_args: tuple[str, ...]


def _routing_seed(scenario: Scenario, seed: int) -> int:
    return int(replication_rng(scenario, seed, "routing").integers(0, 2**31 - 1))


def _write_routes(path: Path, trips: Trips, network: NetworkFiles, inner_origin: str) -> None:
    lay = network.layout
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<routes>",
        # Same car for both kinds; the type name only labels the trip kind in SUMO's outputs.
        f'  <vType id="exo" {_CAR}/>',
        f'  <vType id="endo" {_CAR}/>',
    ]
    for k in range(len(trips)):
        o, d = int(trips.origin[k]), int(trips.destination[k])
        speed = "max"
        if trips.kind[k] == EXOGENOUS:
            vtype, frm = "exo", lay.feeder_up_edges[o]
        elif inner_origin == "connector":
            vtype, frm = "endo", lay.od_in_edges[o]
        else:
            # Straight onto the grid edge, only where the vehicle can enter at its desired
            # speed: no entry into a congested link; the trip waits in the virtual queue.
            vtype, frm, speed = "endo", lay.od_entry_edges[o], "desired"
        lines.append(
            f'  <trip id="{k}" type="{vtype}" depart="{trips.depart_s[k]:.2f}" from="{frm}" '
            f'to="{lay.od_out_edges[d]}" departLane="best" departSpeed="{speed}" arrivalPos="max"/>'
        )
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")


def _write_detectors(
    path: Path, network: NetworkFiles, lanes: int, cycle_s: float, edgedata: Path, induction_loops: bool
) -> None:
    lay = network.layout
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<additional>"]
    for f, edge in enumerate(lay.feeder_dn_edges if induction_loops else ()):
        for lane in range(lanes):
            lines.append(
                f'  <inductionLoop id="m{f}_{lane}" lane="{edge}_{lane}" pos="0.5" period="{cycle_s:g}" file="NUL"/>'
            )
    for edge in lay.grid_edges if induction_loops else ():
        for lane in range(lanes):
            lines.append(
                f'  <inductionLoop id="p_{edge}_{lane}" lane="{edge}_{lane}" pos="0.5" '
                f'period="{cycle_s:g}" file="NUL"/>'
            )
    # Vehicle-seconds on the feeder edges over the whole episode, sampled by SUMO every step.
    feeders = " ".join(lay.feeder_up_edges + lay.feeder_dn_edges)
    lines.append(f'  <edgeData id="feeders" file="{edgedata.name}" edges="{feeders}" excludeEmpty="true"/>')
    lines.append("</additional>")
    path.write_text("\n".join(lines) + "\n")


def behaviour_args(options: MicroOptions) -> list[str]:
    """The SUMO options of the grid's drivers: routing's random factor, impatience and rerouting
    (every vehicle every ``rerouting_period_s``); what an imported copy of the grid is given
    (``network import --sumo-args``) to drive as the grid's plant does."""
    args = [
        "--weights.random-factor", f"{options.routing_random_factor:g}",
        "--time-to-impatience", f"{options.time_to_impatience_s:g}",
    ]  # fmt: skip
    if options.rerouting_period_s > 0:
        args += [
            "--device.rerouting.probability", "1",
            "--device.rerouting.period", f"{options.rerouting_period_s:g}",
            "--device.rerouting.pre-period", "0",
            "--device.rerouting.adaptation-interval", "10",
            "--device.rerouting.adaptation-steps", "18",
        ]  # fmt: skip
    return args


def _sumo_args(
    scenario: Scenario, options: MicroOptions, mode: str, network: NetworkFiles, directory: Path, seed: int
) -> list[str]:
    meso = (options.meso if options.meso is not None else shipped_meso_parameters()) if mode == "meso" else None
    teleport_s = options.time_to_teleport_s
    if meso is not None and meso.time_to_teleport_s is not None:
        teleport_s = meso.time_to_teleport_s
    args = [
        "--net-file", str(network.net),
        "--route-files", str(directory / "routes.rou.xml"),
        "--additional-files", f"{network.signals},{directory / 'detectors.add.xml'}",
        "--begin", "0",
        "--step-length", f"{options.step_length_s:g}",
        "--seed", str(_routing_seed(scenario, seed)),
        "--time-to-teleport", f"{teleport_s:g}" if teleport_s > 0 else "-1",
        *behaviour_args(options),
        "--tripinfo-output", str(directory / "tripinfo.xml"),
        "--tripinfo-output.write-unfinished", "true",
        "--summary-output", str(directory / "summary.xml"),
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--duration-log.disable", "true",
    ]  # fmt: skip
    if meso is not None:
        args += ["--mesosim", "true", "--meso-junction-control", "true", *meso.sumo_args()]
    return args


def write_episode_files(
    scenario: Scenario,
    seed: int,
    *,
    mode: str = "micro",
    options: MicroOptions | None = None,
    directory: Path,
    end_s: float | None = None,
    meter_programmes: Path | None = None,
) -> EpisodeFiles:
    """Write the routes, detectors and a ``.sumocfg`` of one episode into ``directory``.

    ``meter_programmes``: an additional file of meter ``tlLogic`` loaded after the network's
    own (as the plant's recorded programmes, for a bare-binary rerun); ``end_s`` ends the run.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
    options = options or MicroOptions()
    network = build_network(scenario, timing=options.signal_timing, cache_dir=options.cache_dir)
    directory.mkdir(parents=True, exist_ok=True)
    routes, detectors = directory / "routes.rou.xml", directory / "detectors.add.xml"
    tripinfo, edgedata = directory / "tripinfo.xml", directory / "feeders.edgedata.xml"
    _write_routes(routes, sample_trips(scenario, seed), network, options.inner_origin)
    _write_detectors(
        detectors,
        network,
        scenario.site.feeder_lanes,
        scenario.control_cycle_s,
        edgedata,
        induction_loops=mode == "micro",
    )
    args = _sumo_args(scenario, options, mode, network, directory, seed)
    if meter_programmes is not None:
        i = args.index("--additional-files")
        args[i + 1] += f",{meter_programmes}"
    if end_s is not None:
        args += ["--end", f"{end_s:g}"]
    sumocfg = directory / "episode.sumocfg"
    _write_sumocfg(sumocfg, args)
    return EpisodeFiles(
        directory=directory,
        sumocfg=sumocfg,
        routes=routes,
        detectors=detectors,
        tripinfo=tripinfo,
        edgedata=edgedata,
        summary=directory / "summary.xml",
        sumo_args=tuple(args),
    )


def _write_sumocfg(path: Path, args: list[str]) -> None:
    entries = []
    it = iter(args)
    for key, value in zip(it, it):
        entries.append(f'    <{key.lstrip("-")} value="{value}"/>')
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<configuration>\n  <options>\n'
        + "\n".join(entries)
        + "\n  </options>\n</configuration>\n"
    )


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "host"


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_orphaned_episode_directories(root: str | Path | None = None) -> list[Path]:
    """Remove the episode directories in ``root`` (default: the system's temporary directory)
    that a process on this host left behind when it died without closing its plant (a worker
    killed at its timeout, a killed Ray actor, a SUMO crash); returns them.

    A directory is removed only if its name carries this host and the pid of a process that no
    longer runs; kept files (``MicroOptions.keep_files``) and other hosts' directories stay.
    """
    root = Path(tempfile.gettempdir() if root is None else root)
    removed = []
    for mode in MODES:
        prefix = _EPISODE_DIR.format(mode=mode, host=_host())
        pattern = re.compile(re.escape(prefix) + r"(\d+)-[A-Za-z0-9_]+$")
        for path in root.glob(prefix + "*"):
            match = pattern.match(path.name)
            if match and path.is_dir() and not _process_alive(int(match.group(1))):
                shutil.rmtree(path, ignore_errors=True)
                removed.append(path)
    return removed


def episode_directory(mode: str, *, keep: bool) -> Path:
    """A new private directory for one episode's files; first removes those of dead processes."""
    remove_orphaned_episode_directories()
    if keep:
        return Path(tempfile.mkdtemp(prefix=f"perimeter-dual-{mode}-kept-"))
    prefix = _EPISODE_DIR.format(mode=mode, host=_host())
    return Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-"))
