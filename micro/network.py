"""The study's testbed as a SUMO network, generated from a :class:`Scenario` and cached.

Layout (right-hand traffic, x east, y north)
    * ``J{i}_{j}``: the (grid_blocks + 1)^2 signalised intersections, ``link_length_m`` apart.
    * Grid links: both directions of every block side, ``lanes_per_link`` lanes. A street that
      hosts inner OD points is split by priority nodes ``M...`` where the connectors attach, so
      one 170 m grid link is made of several SUMO edges (``g{a}to{b}_{k}``).
    * Inner OD points ``O{p}``: a dead-end node beside a grid link, joined by two
      ``connector_lanes`` connector edges ``o{p}in`` (origin side) and ``o{p}out`` (destination
      side). A connector is right-in / right-out: it is reached from the right lane of the grid
      link it sits on and merges into that lane, yielding to the grid traffic. That merge is what
      throttles inner trip entry when the grid is congested (as the study's 1-lane connector
      links do in Aimsun); trips that cannot enter wait in SUMO's insertion backlog.
    * Feeders: one inbound 2-lane stub per boundary intersection side (corners have two), from a
      dead-end origin ``F{f}`` through the meter node ``G{f}`` (a traffic light; ``f{f}up`` is the
      queue storage upstream of it, ``f{f}dn`` the storage between meter and region).
      Outgoing traffic does not exist in the study (q11 = q21 = 0), so feeders are one-way.

Signals (see micro/README.md for why)
    Inner intersections run a fixed-time split-phase plan ("incoming" layout): every approach
    gets its own green, so no movement ever yields to another inside a junction. The probe
    found half of all teleports of the naive net were permissive left turners stuck yielding
    inside junctions; split phasing removes that failure by construction.

Everything is cached under :func:`micro.sumo_tools.cache_root` by a content hash of the
inputs (scenario network fields, layout version, SUMO version).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from micro.sumo_tools import cache_root, run_tool, sumo_version
from perimeter_dual.core.scenario import FEEDER_SIDES, METER_POSITION, Scenario

__all__ = ["NetworkFiles", "NetworkLayout", "SignalTiming", "build_network", "check_representable", "layout"]

#: Bumped whenever the generated network changes for the same scenario (10: the file's header
#: carries no generation time, so equal scenarios give byte-equal networks).
LAYOUT_VERSION = "10"

GRID_SPEED_M_S = 13.89  # 50 km/h urban links
CONNECTOR_SPEED_M_S = 8.33  # 30 km/h access roads
CONNECTOR_LENGTH_M = 40.0
#: Where the connectors of a link attach, as a share of its length from its upstream end
#: (several connectors share this upstream part evenly). Near the upstream end, exiting and
#: entering traffic is clear of the queue of the downstream signal ("corner clearance").
CONNECTOR_POSITION = 0.25


@dataclass(frozen=True)
class SignalTiming:
    """The fixed-time split-phase plan of the inner intersections.

    ``yellow_s`` and ``all_red_s`` follow every green; the green of each approach is the cycle's
    remaining time shared equally over the approaches [s].
    """

    yellow_s: float = 3.0
    all_red_s: float = 1.0


@dataclass(frozen=True)
class NetworkLayout:
    """The ids the plant needs, derived from the scenario without touching SUMO.

    ``grid_edges``: every edge inside the region (grid pieces and connectors).
    ``feeder_up_edges`` / ``feeder_dn_edges``: the feeder edges upstream / downstream of the
    meters, in feeder index order. ``meter_tls``: the meter traffic light ids (feeder order).
    ``od_in_edges`` / ``od_out_edges``: connector edges of the inner OD points (origin /
    destination side), in OD point order. ``od_entry_edges``: the grid edge each origin connector
    merges into.
    """

    grid_edges: tuple[str, ...]
    connector_edges: tuple[str, ...]
    feeder_up_edges: tuple[str, ...]
    feeder_dn_edges: tuple[str, ...]
    meter_tls: tuple[str, ...]
    od_in_edges: tuple[str, ...]
    od_out_edges: tuple[str, ...]
    od_entry_edges: tuple[str, ...]
    intersections: tuple[str, ...]
    split_phase_junctions: tuple[str, ...]
    approach_axis: dict[str, str]
    nodes_xml: str
    edges_xml: str
    connections_xml: str


@dataclass(frozen=True)
class NetworkFiles:
    """Paths of a built network (all inside one cache directory)."""

    directory: Path
    net: Path
    signals: Path
    layout: NetworkLayout


def _spread_order(n: int) -> list[int]:
    """A deterministic order of 0..n-1 that spreads any prefix evenly (golden-ratio sequence)."""
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    return sorted(range(n), key=lambda k: ((k + 1) * golden) % 1.0)


def _node(c: tuple[int, int]) -> str:
    return f"J{c[0]}_{c[1]}"


Link = tuple[tuple[int, int], tuple[int, int]]
#: Per junction: (edge id, direction (dx, dy)) of the edges that enter (approaches) or leave (exits) it.
Movements = dict[str, list[tuple[str, tuple[int, int]]]]


@dataclass
class _NetworkXML:
    """The plain-XML pieces of a network as they are built, and the ids the plant needs."""

    nodes: list[str] = field(default_factory=list)
    edges: list[str] = field(default_factory=list)
    connections: list[str] = field(default_factory=list)
    grid_edges: list[str] = field(default_factory=list)
    od_in: dict[int, str] = field(default_factory=dict)
    od_out: dict[int, str] = field(default_factory=dict)
    od_entry: dict[int, str] = field(default_factory=dict)
    approaches: Movements = field(default_factory=dict)
    exits: Movements = field(default_factory=dict)


def check_representable(scenario: Scenario) -> None:
    """ValueError (one line) where the grid of ``scenario`` cannot be built as a SUMO network:
    what :func:`layout` refuses, found without writing it (a SUMO plant checks it when built)."""
    n = scenario.site.intersections_per_side
    if n < 2:
        raise ValueError(f"Scenario.grid_blocks must be >= 1 for a grid; got {scenario.site.grid_blocks}")
    _host_od_points(scenario, _directed_links(n))


def layout(scenario: Scenario) -> NetworkLayout:
    """The plain-XML network of a scenario; ValueError if the scenario cannot be represented."""
    check_representable(scenario)
    n = scenario.site.intersections_per_side
    links = _directed_links(n)
    hosted = _host_od_points(scenario, links)
    xml = _NetworkXML()
    length = float(scenario.site.link_length_m)
    for i in range(n):
        for j in range(n):
            x, y = i * length, j * length
            xml.nodes.append(f'<node id="{_node((i, j))}" x="{x:.2f}" y="{y:.2f}" type="traffic_light"/>')
    for li, link in enumerate(links):
        _add_grid_link(xml, scenario, link, hosted.get(li, []))
    feeder_up, feeder_dn, meters = _add_feeders(xml, scenario)
    split_junctions, axis = _add_turning_movements(xml, scenario)

    def wrap(tag: str, items: list[str]) -> str:
        return f'<?xml version="1.0" encoding="UTF-8"?>\n<{tag}>\n  ' + "\n  ".join(items) + f"\n</{tag}>\n"

    n_od = scenario.site.n_inner_od_points
    return NetworkLayout(
        grid_edges=tuple(xml.grid_edges),
        connector_edges=tuple(e for p in range(n_od) for e in (xml.od_in[p], xml.od_out[p])),
        feeder_up_edges=tuple(feeder_up),
        feeder_dn_edges=tuple(feeder_dn),
        meter_tls=tuple(meters),
        od_in_edges=tuple(xml.od_in[p] for p in range(n_od)),
        od_out_edges=tuple(xml.od_out[p] for p in range(n_od)),
        od_entry_edges=tuple(xml.od_entry[p] for p in range(n_od)),
        intersections=tuple(_node((i, j)) for i in range(n) for j in range(n)),
        split_phase_junctions=tuple(split_junctions),
        approach_axis=axis,
        nodes_xml=wrap("nodes", xml.nodes),
        edges_xml=wrap("edges", xml.edges),
        connections_xml=wrap("connections", xml.connections),
    )


def _directed_links(n: int) -> list[Link]:
    """Directed grid links of an n x n grid: (from node, to node) as grid coordinates."""
    links: list[Link] = []
    for j in range(n):
        for i in range(n - 1):
            links += [((i, j), (i + 1, j)), ((i + 1, j), (i, j))]
    for i in range(n):
        for j in range(n - 1):
            links += [((i, j), (i, j + 1)), ((i, j + 1), (i, j))]
    return links


def _host_od_points(scenario: Scenario, links: list[Link]) -> dict[int, list[int]]:
    """{link index: the OD points whose connectors it hosts}; ValueError where they do not fit."""
    n, n_od, length = (
        scenario.site.intersections_per_side,
        scenario.site.n_inner_od_points,
        float(scenario.site.link_length_m),
    )
    per_link_max = 2
    if n_od > per_link_max * len(links):
        blocks = scenario.site.grid_blocks
        fits = next(b for b in range(blocks + 1, 10**6) if per_link_max * 4 * (b + 1) * b >= n_od)
        raise ValueError(
            f"Scenario.grid_blocks = {blocks} is too small for the SUMO grid's {n_od} inner OD points "
            f"(n_inner_od_points): its {n}x{n} intersections have {len(links)} directed links, each hosting at "
            f"most {per_link_max} OD connectors ({per_link_max * len(links)}); allowed: grid_blocks >= {fits} "
            f"(or n_inner_od_points <= {per_link_max * len(links)}) on the SUMO plants; the macro plant takes any grid"
        )
    # OD point p sits on link order[p % L], slot p // L (0: first, 1: second connector).
    order = _spread_order(len(links))
    hosted: dict[int, list[int]] = {}
    for p in range(n_od):
        hosted.setdefault(order[p % len(links)], []).append(p)
    k_max = max(len(v) for v in hosted.values())
    min_piece_m = 20.0
    if length * CONNECTOR_POSITION / k_max < min_piece_m:
        raise ValueError(
            f"Scenario.link_length_m = {length} m is too short for {k_max} connector(s) per link "
            f"(pieces under {min_piece_m} m)"
        )
    return hosted


def _add_grid_link(xml: _NetworkXML, scenario: Scenario, link: Link, here: list[int]) -> None:
    """One directed grid link, split where the OD points ``here`` connect, with their connectors."""
    a, b = link
    length, lanes = float(scenario.site.link_length_m), scenario.site.lanes_per_link
    dx, dy = b[0] - a[0], b[1] - a[1]
    rx, ry = dy, -dx  # right-hand normal
    k = len(here)
    base = f"g{a[0]}_{a[1]}to{b[0]}_{b[1]}"
    # Split nodes of this direction only, in its upstream part (see CONNECTOR_POSITION).
    mids: list[str] = []
    mid_xy: list[tuple[float, float]] = []
    for s_ in range(k):
        frac = CONNECTOR_POSITION * (s_ + 1) / k
        x, y = (a[0] + frac * dx) * length, (a[1] + frac * dy) * length
        nid = f"M{base[1:]}_{s_}"
        mids.append(nid)
        mid_xy.append((x, y))
        xml.nodes.append(f'<node id="{nid}" x="{x:.2f}" y="{y:.2f}" type="priority"/>')
    chain = [_node(a), *mids, _node(b)]
    pieces = [f"{base}_{m}" for m in range(len(chain) - 1)]
    for m, eid in enumerate(pieces):
        xml.edges.append(
            f'<edge id="{eid}" from="{chain[m]}" to="{chain[m + 1]}" numLanes="{lanes}" '
            f'speed="{GRID_SPEED_M_S}" priority="3"/>'
        )
    xml.grid_edges += pieces
    xml.approaches.setdefault(_node(b), []).append((pieces[-1], (dx, dy)))
    xml.exits.setdefault(_node(a), []).append((pieces[0], (dx, dy)))
    # Through connections at each split point, lane by lane (no turnarounds, no weaving).
    for m in range(1, len(chain) - 1):
        for lane in range(lanes):
            xml.connections.append(
                f'<connection from="{pieces[m - 1]}" to="{pieces[m]}" fromLane="{lane}" toLane="{lane}"/>'
            )
    # Connectors of the OD points hosted on this link, on its right-hand side.
    for slot, p in enumerate(here):
        mid = mids[slot]
        mx, my = mid_xy[slot]
        ox, oy = mx + rx * CONNECTOR_LENGTH_M, my + ry * CONNECTOR_LENGTH_M
        xml.nodes.append(f'<node id="O{p}" x="{ox:.2f}" y="{oy:.2f}" type="dead_end"/>')
        ein, eout = f"o{p}in", f"o{p}out"
        xml.od_in[p], xml.od_out[p] = ein, eout
        for eid, frm, to in ((ein, f"O{p}", mid), (eout, mid, f"O{p}")):
            xml.edges.append(
                f'<edge id="{eid}" from="{frm}" to="{to}" numLanes="{scenario.site.connector_lanes}" '
                f'speed="{CONNECTOR_SPEED_M_S}" priority="1"/>'
            )
        upstream, downstream = pieces[slot], pieces[slot + 1]
        xml.od_entry[p] = downstream
        xml.connections.append(f'<connection from="{upstream}" to="{eout}" fromLane="0" toLane="0"/>')
        xml.connections.append(f'<connection from="{ein}" to="{downstream}" fromLane="0" toLane="0"/>')


def _add_feeders(xml: _NetworkXML, scenario: Scenario) -> tuple[list[str], list[str], list[str]]:
    """The feeder links, each split by its meter; returns the up / down edges and the meter ids."""
    n, length, lanes = (
        scenario.site.intersections_per_side,
        float(scenario.site.link_length_m),
        scenario.site.lanes_per_link,
    )
    feeder_up: list[str] = []
    feeder_dn: list[str] = []
    meters: list[str] = []
    # Side order south, east, north, west (FEEDER_SIDES); index along the side.
    sides = [
        (lambda t: (t, 0), (0, -1)),  # south boundary, feeder comes from the south
        (lambda t: (n - 1, t), (1, 0)),  # east
        (lambda t: (n - 1 - t, n - 1), (0, 1)),  # north
        (lambda t: (0, n - 1 - t), (-1, 0)),  # west
    ]
    f = 0
    for at, (ox_, oy_) in sides:
        for t in range(n):
            c = at(t)
            jx, jy = c[0] * length, c[1] * length
            fx, fy = jx + ox_ * length, jy + oy_ * length
            gx, gy = fx + (jx - fx) * METER_POSITION, fy + (jy - fy) * METER_POSITION
            xml.nodes.append(f'<node id="F{f}" x="{fx:.2f}" y="{fy:.2f}" type="dead_end"/>')
            xml.nodes.append(f'<node id="G{f}" x="{gx:.2f}" y="{gy:.2f}" type="traffic_light" tl="G{f}"/>')
            up, dn = f"f{f}up", f"f{f}dn"
            xml.edges.append(
                f'<edge id="{up}" from="F{f}" to="G{f}" numLanes="{lanes}" speed="{GRID_SPEED_M_S}" priority="3"/>'
            )
            xml.edges.append(
                f'<edge id="{dn}" from="G{f}" to="{_node(c)}" numLanes="{lanes}" '
                f'speed="{GRID_SPEED_M_S}" priority="3"/>'
            )
            for lane in range(lanes):
                xml.connections.append(f'<connection from="{up}" to="{dn}" fromLane="{lane}" toLane="{lane}"/>')
            xml.approaches.setdefault(_node(c), []).append((dn, (-ox_, -oy_)))
            feeder_up.append(up)
            feeder_dn.append(dn)
            meters.append(f"G{f}")
            f += 1
    assert f == scenario.site.n_feeders and len(sides) == len(FEEDER_SIDES)
    return feeder_up, feeder_dn, meters


def _add_turning_movements(xml: _NetworkXML, scenario: Scenario) -> tuple[list[str], dict[str, str]]:
    """The connections at every intersection; returns the split-phase junctions and each
    approach's axis ("ns" / "ew").

    Inside, straight and right only (no left turns, so the two-phase plan has no conflicting
    movements); the boundary intersections keep their lefts and run split phases (one green
    per approach), again without conflicting movements.
    """
    n, lanes = scenario.site.intersections_per_side, scenario.site.lanes_per_link
    boundary = {_node((i, j)) for i in range(n) for j in range(n) if i in (0, n - 1) or j in (0, n - 1)}
    split_junctions: list[str] = []
    axis: dict[str, str] = {}
    for jid, incoming in sorted(xml.approaches.items()):
        outgoing = xml.exits.get(jid, [])
        has_left = False
        for in_edge, d in incoming:
            axis[in_edge] = "ns" if d[0] == 0 else "ew"
            moves = {}
            for out_edge, e in outgoing:
                if e == d:
                    moves["s"] = out_edge
                elif e == (d[1], -d[0]):
                    moves["r"] = out_edge
                elif e == (-d[1], d[0]):
                    moves["l"] = out_edge
            # Lefts only at the boundary intersections (split phases there): without them the
            # perimeter ring, whose one direction has the outside on its right, is a trap.
            allowed = {k: v for k, v in moves.items() if k != "l" or jid in boundary}
            if "l" in allowed:
                has_left = True
            only = len(allowed) == 1
            for kind, out_edge in allowed.items():
                if only or kind == "s":
                    pairs = [(lane, lane) for lane in range(lanes)]
                elif kind == "r":  # a right turn from the rightmost lane
                    pairs = [(0, 0)]
                else:  # a left turn from the leftmost lane
                    pairs = [(lanes - 1, lanes - 1)]
                for fl, tl in pairs:
                    xml.connections.append(
                        f'<connection from="{in_edge}" to="{out_edge}" fromLane="{fl}" toLane="{tl}"/>'
                    )
        if has_left:
            split_junctions.append(jid)
    return split_junctions, axis


def _signal_programmes(net_path: Path, scenario: Scenario, lay: NetworkLayout, timing: SignalTiming) -> str:
    """Split-phase fixed-time plans for the intersections and never-red plans for the meters."""
    import sumolib

    net = sumolib.net.readNet(str(net_path), withPrograms=False)
    cycle = float(scenario.site.signal_cycle_s)
    out: list[str] = []
    for tls_id in lay.intersections:
        tls = net.getTLS(tls_id)
        # linkIndex -> incoming edge id
        link_edge: dict[int, str] = {}
        for in_lane, _out_lane, index in tls.getConnections():
            link_edge[index] = in_lane.getEdge().getID()
        n_links = max(link_edge) + 1
        if tls_id in lay.split_phase_junctions:
            groups = {e: e for e in set(link_edge.values())}  # one phase per approach
        else:
            groups = {e: lay.approach_axis[e] for e in set(link_edge.values())}  # N-S, then E-W
        names = sorted(set(groups.values()))
        n_app = len(names)
        green = cycle / n_app - timing.yellow_s - timing.all_red_s
        if green < 5.0:
            raise ValueError(
                f"signal_cycle_s = {cycle} s is too short for a plan with {n_app} phases (green {green:.1f} s < 5 s)"
            )
        phases: list[str] = []
        for app in names:
            g = "".join("G" if groups.get(link_edge.get(i, ""), None) == app else "r" for i in range(n_links))
            y = "".join("y" if groups.get(link_edge.get(i, ""), None) == app else "r" for i in range(n_links))
            r = "r" * n_links
            phases.append(f'<phase duration="{green:g}" state="{g}"/>')
            phases.append(f'<phase duration="{timing.yellow_s:g}" state="{y}"/>')
            if timing.all_red_s > 0:
                phases.append(f'<phase duration="{timing.all_red_s:g}" state="{r}"/>')
        out.append(
            f'<tlLogic id="{tls_id}" type="static" programID="fixed" offset="0">\n    '
            + "\n    ".join(phases)
            + "\n  </tlLogic>"
        )
    for tls_id in lay.meter_tls:
        n_links = len(net.getTLS(tls_id).getConnections())
        out.append(
            f'<tlLogic id="{tls_id}" type="static" programID="npc" offset="0">\n'
            f'    <phase duration="{cycle:g}" state="{"G" * n_links}"/>\n  </tlLogic>'
        )
    return '<?xml version="1.0" encoding="UTF-8"?>\n<additional>\n  ' + "\n  ".join(out) + "\n</additional>\n"


def _drop_generation_time(net: Path) -> None:
    """Remove the time netconvert writes into the file's header comment ("generated on <time>
    by ..."): the network's bytes, and so the SHA-256 of a site imported from it (which seeds its
    draws), are then the same for every build of one scenario, on any machine."""
    text = net.read_text(encoding="utf-8")
    net.write_text(re.sub(r"<!-- generated on \S+ by ", "<!-- generated by ", text, count=1), encoding="utf-8")


def _content_hash(scenario: Scenario, timing: SignalTiming, lay: NetworkLayout) -> str:
    payload = json.dumps(
        {
            "layout_version": LAYOUT_VERSION,
            "network": scenario.site.fingerprint(),
            "timing": [timing.yellow_s, timing.all_red_s],
            "sumo": sumo_version(),
            "xml": hashlib.sha256((lay.nodes_xml + lay.edges_xml + lay.connections_xml).encode()).hexdigest(),
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def build_network(
    scenario: Scenario, *, timing: SignalTiming | None = None, cache_dir: Path | None = None
) -> NetworkFiles:
    """Generate (or reuse from the cache) the SUMO network of a scenario.

    The network is written by ``netconvert`` from plain node/edge/connection XML into
    ``cache_dir/net-<hash>/`` (default :func:`micro.sumo_tools.cache_root`), atomically, so
    concurrent workers never see a half-written network.
    """
    timing = timing or SignalTiming()
    lay = layout(scenario)
    root = Path(cache_dir) if cache_dir is not None else cache_root()
    directory = root / f"net-{_content_hash(scenario, timing, lay)}"
    net_path, signals_path = directory / "region.net.xml", directory / "signals.add.xml"
    if net_path.is_file() and signals_path.is_file():
        return NetworkFiles(directory=directory, net=net_path, signals=signals_path, layout=lay)
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="build-", dir=root))
    try:
        (tmp / "region.nod.xml").write_text(lay.nodes_xml)
        (tmp / "region.edg.xml").write_text(lay.edges_xml)
        (tmp / "region.con.xml").write_text(lay.connections_xml)
        run_tool(
            "netconvert",
            [
                "--node-files", "region.nod.xml",
                "--edge-files", "region.edg.xml",
                "--connection-files", "region.con.xml",
                "--output-file", "region.net.xml",
                "--no-turnarounds", "true",
                "--no-internal-links", "true",
                "--tls.guess", "false",
                "--default.junctions.keep-clear", "true",
                "--junctions.corner-detail", "5",
                "--offset.disable-normalization", "true",
                "--no-warnings", "true",
            ],
            cwd=tmp,
        )  # fmt: skip
        _drop_generation_time(tmp / "region.net.xml")
        (tmp / "signals.add.xml").write_text(_signal_programmes(tmp / "region.net.xml", scenario, lay, timing))
        (tmp / "scenario.json").write_text(json.dumps(scenario.to_dict(), indent=2, sort_keys=True))
        try:
            os.replace(tmp, directory)
        except OSError:
            # Another process built the same network first: use theirs.
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return NetworkFiles(directory=directory, net=net_path, signals=signals_path, layout=lay)
