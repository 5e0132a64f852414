"""`network import` and `network show`: a user's SUMO network made a site, and a site shown.

``NET`` is a ``.net.xml`` file, or ``resco:NAME`` for a RESCO scenario of the ``sumo-rl`` wheel
(``pip install 'perimeter-dual[networks]'``), whose ``.sumocfg`` then gives the demand and its
window unless ``--routes`` or ``--sumocfg`` does.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import sys
from pathlib import Path
from typing import Any

from perimeter_dual.cli.options import (
    EXIT_OK,
    integer_at_least,
    output_folder,
    positive_float,
    seed_number,
    worker_count,
)

__all__ = ["add_network", "network"]


def _coordinate(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--bbox takes 4 numbers (network coordinates [m]); got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"--bbox takes finite numbers; got {text!r}")
    return value


def _seconds(flag: str) -> Any:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{flag} takes a finite number of seconds; got {text!r}")
        return value

    return parse


#: A number with a minus sign, as ``float`` reads it (argparse's own pattern, ``-1`` or ``-0.5``,
#: takes ``-1e3`` or ``-inf`` for an option: ``--bbox -1e3 0 1 1`` would say "expected 4 arguments").
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


def bounded_at_least_1s(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 1.0):
        raise argparse.ArgumentTypeError(f"--cycle must be a number >= 1 s (SUMO's step); got {text!r}")
    return value


def add_network(sub: Any) -> None:
    net = sub.add_parser("network", help="import a SUMO network as a site (region, gates, demand); show a site")
    inner = net.add_subparsers(dest="network_command", required=True)
    imp = inner.add_parser(
        "import",
        help="a SUMO network, its demand and a region -> a site folder (gates counted from a SUMO run)",
        description=__doc__.splitlines()[0],
    )
    imp.add_argument("net", nargs="?", default=None, help="the network: NET.net.xml or resco:NAME")
    imp.add_argument("--routes", type=Path, nargs="+", default=None, help="route or trip files of the demand")
    imp.add_argument("--sumocfg", default=None, help="a .sumocfg naming the network, routes and time window")
    region = imp.add_mutually_exclusive_group(required=True)
    region.add_argument(
        "--bbox", type=_coordinate, nargs=4, metavar=("X0", "Y0", "X1", "Y1"), help="the region as a box [m]"
    )
    region.add_argument("--polygon", type=Path, help="the region as a GeoJSON polygon (network x, y or lon/lat)")
    region.add_argument("--edges", type=Path, help="the region as a file of edge ids, one per line")
    imp.add_argument("--out", type=Path, required=True, help="the site folder to write (new or empty)")
    imp.add_argument("--name", default="", help="the site's name (default: the network's file name)")
    imp.add_argument(
        "--min-gate-veh",
        type=integer_at_least(1, "--min-gate-veh must be an integer >= 1"),
        default=1,
        help="meter a gate when the SUMO run sent at least this many vehicles through it (default 1)",
    )
    imp.add_argument("--begin", type=_seconds("--begin"), default=None, help="start of the demand window [s]")
    imp.add_argument("--end", type=_seconds("--end"), default=None, help="end of the demand window [s]")
    imp.add_argument("--seed", type=seed_number, default=1, help="SUMO's seed for the gate run")
    imp.add_argument(
        "--signals",
        type=Path,
        nargs="+",
        default=(),
        help="signal programmes (SUMO additional files of <tlLogic>) that replace the network's own in every run",
    )
    imp.add_argument(
        "--sumo-args",
        default="",
        metavar="'OPTIONS'",
        help="SUMO options every run of the site is given, as one string (e.g. "
        "--sumo-args='--device.rerouting.probability 1 --device.rerouting.period 120'); not those the package sets",
    )
    imp._negative_number_matcher = _NEGATIVE_NUMBER  # -1e3 is a coordinate, not an option (no option looks so)
    show = inner.add_parser("show", help="a site folder's region, gates and files, checked")
    show.add_argument("site_folder", type=Path, metavar="SITE", help="the site folder")
    _add_mfd(inner)


def _add_mfd(inner: Any) -> None:
    mfd = inner.add_parser(
        "mfd",
        help="loading runs of a site's demand at several scales and seeds on SUMO -> its region's MFD "
        "(Edie's accumulation and production per cycle, loading and unloading branches, a figure)",
    )
    mfd.add_argument("site_folder", type=Path, metavar="SITE", help="the site folder (`network import` writes it)")
    mfd.add_argument("--scales", type=positive_float("--scales"), nargs="+", default=[0.5, 1.0, 1.5, 2.0])
    mfd.add_argument("--seeds", type=seed_number, nargs="+", default=[1, 2])
    mfd.add_argument(
        "--cycle",
        type=bounded_at_least_1s,
        default=96.0,
        help="measurement interval [s], at least SUMO's 1 s step",
    )
    mfd.add_argument("--workers", type=worker_count, default=2, help="SUMO runs side by side")
    mfd.add_argument("--out", type=Path, required=True, help="folder for mfd.json and mfd.png")
    mfd.add_argument("--cache", type=Path, default=None, help="loading-run cache (default: OUT/runs)")


def _request(args: argparse.Namespace) -> Any:
    from micro.site_demand import read_sumocfg
    from micro.site_import import ImportRequest, resco_file
    from micro.site_region import RegionSpec

    net, routes, begin, end = args.net, args.routes, args.begin, args.end
    cfg_name = args.sumocfg
    if net is not None and net.startswith("resco:"):
        name = net.removeprefix("resco:")
        net = str(resco_file(name, ".net.xml"))
        if cfg_name is None and routes is None:
            cfg_name = str(resco_file(name, ".sumocfg"))
    if cfg_name is not None and cfg_name.startswith("resco:"):
        cfg_name = str(resco_file(cfg_name.removeprefix("resco:"), ".sumocfg"))
    if cfg_name is not None:
        if routes is not None:
            raise ValueError("--routes and --sumocfg both give the demand: give one")
        cfg = read_sumocfg(cfg_name)
        if cfg.ignored:
            print(
                f"perimeter-dual: --sumocfg {cfg.path}: not read (outputs, reports, GUI, TraCI and the seed change "
                f"nothing the site's runs simulate; each run draws its own seed): {', '.join(cfg.ignored)}",
                file=sys.stderr,
            )
        if net is None:
            net = cfg.net
        elif cfg.net is not None and Path(net).resolve() != cfg.net:
            raise ValueError(f"NET {net} is not the network --sumocfg names ({cfg.net}): give one of them")
        routes = list(cfg.routes)
        begin = cfg.begin_s if begin is None else begin
        end = cfg.end_s if end is None else end
    if net is None:
        raise ValueError("no network: give NET.net.xml (or resco:NAME), or a --sumocfg that names one")
    spec = RegionSpec(bbox=tuple(args.bbox) if args.bbox else None, polygon=args.polygon, edges=args.edges)
    return ImportRequest(
        network=Path(net),
        routes=tuple(routes or ()),
        region=spec,
        out=args.out,
        name=args.name,
        begin_s=begin,
        end_s=end,
        min_gate_veh=args.min_gate_veh,
        seed=args.seed,
        signals=tuple(args.signals),
        sumo_args=tuple(shlex.split(args.sumo_args)),
    )


def network(args: argparse.Namespace) -> int:
    if args.network_command == "import":
        from micro.site_import import import_site

        out = import_site(_request(args), progress=lambda msg: print(msg, file=sys.stderr))
        _print_site(out)
        return EXIT_OK
    if args.network_command == "mfd":
        return _mfd(args)
    _print_site(args.site_folder)
    return EXIT_OK


def _mfd(args: argparse.Namespace) -> int:
    from calibration.site_mfd import measure_site_mfd, write_site_mfd
    from perimeter_dual.core.imported_site import load_site

    if len(set(args.scales)) != len(args.scales):
        raise ValueError("--scales names a scale more than once; name each once")
    site = load_site(args.site_folder)
    out = output_folder(args.out)
    cache = output_folder(args.cache or out / "runs", "--cache")
    mfd = measure_site_mfd(
        site,
        list(args.scales),
        list(args.seeds),
        cache=cache,
        cycle_s=args.cycle,
        workers=args.workers,
        progress=lambda msg: print(msg, file=sys.stderr),
    )
    data, figure = write_site_mfd(mfd, out)
    header = ("scale", "seed", "vehicles", "arrived", "teleports", "TTS h", "peak veh", "max P veh-km/h")
    print(" ".join(f"{h:>{w}}" for h, w in zip(header, (6, 5, 8, 8, 9, 9, 8, 14))))
    for run in mfd.runs:
        print(
            f"{run.scale:>6g} {run.seed:>5} {run.vehicles:>8} {run.arrived:>8} {run.teleports:>9} {run.tts_h:>9.1f} "
            f"{max(run.accumulation_veh):>8.0f} {max(run.production_veh_km_h):>14.0f}"
        )
    s = mfd.summary
    unloading = s["unloading_over_loading_production"]
    print(
        f"MFD of {site.name}: critical accumulation {s['critical_accumulation_veh']:.0f} veh, peak production "
        f"{s['peak_production_veh_km_h']:.0f} veh-km/h, congested branch {'yes' if s['congested_branch'] else 'no'} "
        f"(past critical, production falls to {s['lowest_production_past_critical_share']:.0%} of its peak); "
        f"unloading/loading production {'n/a' if unloading is None else f'{unloading:.2f}'}"
    )
    print(f"wrote {data} and {figure}")
    return EXIT_OK


def _print_site(folder: Path) -> None:
    """The site's summary and its gates as a table (the site is checked: files, hashes, fingerprint)."""
    from perimeter_dual.core.imported_site import load_site

    site = load_site(folder)
    print(f"site {site.name} ({site.directory}), fingerprint {site.fingerprint()}")
    print(f"  network  {site.network_path}")
    print(f"  demand   {', '.join(str(p) for p in site.demand_paths)}")
    print(
        f"  region   {len(site.region_edges)} edges, {site.region_length_km:.2f} km, {site.region_lane_km:.2f} car "
        f"lane-km (holds {site.region_storage_veh:.0f} veh at jam)"
    )
    print(f"  gates    {len(site.gates)}: {site.n_feeders} metered, {len(site.gates) - site.n_feeders} open")
    if site.sumo_args:
        print(f"  sumo     {' '.join(site.sumo_args)} (in every run)")
    if site.signal_paths:
        print(f"  signals  programmes from {', '.join(str(p) for p in site.signal_paths)} (replace the network's own)")
    print()
    signals = json.loads((site.directory / "site.json").read_text())["perimeter_signals"]
    for edge, p in signals.items():
        both = p["phases_inbound_and_outbound"]
        print(
            f"  perimeter signal at gate {edge}: inbound green {p['inbound_green_s']:g} of {p['cycle_s']:g} s "
            f"({p['inbound_green_share']:.0%}); phases green inbound and outbound at once: {both or 'none'}"
        )
    print(f"{'gate edge':<28} {'lanes':>5} {'length m':>9} {'side':<6} {'vehicles':>8}  metered  signal")
    for g in site.gates:
        signal = (g.signal[:24] + "...") if len(g.signal) > 27 else g.signal
        print(
            f"{g.edge:<28} {g.lanes:>5} {g.length_m:>9.1f} {g.side:<6} {g.vehicles:>8}  "
            f"{'yes' if g.metered else 'open':<7}  {signal}"
        )
