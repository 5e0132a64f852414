"""`regions`: several regions.

``regions known-answer`` runs the 2013 two-region system (Geroliminis, Haddad and Ramezani)
under no control, the greedy feedback, multi-region PI and the multi-region MPC and writes its
table, JSON and figure. ``regions partition SITE`` splits an imported site's region into
regions (``--region NAME=SPEC``, SPEC one of ``bbox:X0,Y0,X1,Y1``, ``polygon:FILE.geojson``,
``edges:FILE`` or ``rest``) and writes ``partition.json`` and its figure; ``regions mfd SITE
--partition DIR`` measures every region's MFD from SUMO loading runs."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from perimeter_dual.cli.options import (
    EXIT_FAILED,
    EXIT_INCOMPLETE,
    EXIT_OK,
    integer_at_least,
    non_negative_float,
    output_folder,
    positive_float,
    seed_number,
    worker_count,
)

__all__ = ["add_regions", "regions"]


def add_regions(sub: Any) -> None:
    reg = sub.add_parser("regions", help="several regions: the multi-region model's known answer")
    inner = reg.add_subparsers(dest="regions_command", required=True)
    ka = inner.add_parser(
        "known-answer",
        help="the 2013 two-region system: no control, greedy, multi-region PI and MPC, paired over seeds",
    )
    from perimeter_dual.experiments.regions import KNOWN_ANSWER_CONTROLLERS

    ka.add_argument("--out", type=Path, required=True, help="folder for known_answer.{json,md} and accumulation.png")
    ka.add_argument("--seeds", type=seed_number, nargs="+", default=list(range(1, 11)))
    ka.add_argument(
        "--noise-sigma",
        type=non_negative_float("--noise-sigma"),
        default=0.1,
        help="lognormal demand factor per cycle and OD flow (0: the paper's deterministic demand)",
    )
    ka.add_argument("--controllers", nargs="+", choices=list(KNOWN_ANSWER_CONTROLLERS), default=None)
    part = inner.add_parser("partition", help="split an imported site's region into regions; partition.json")
    part.add_argument("site_folder", type=Path, help="a site folder written by `network import`")
    part.add_argument(
        "--region",
        dest="regions",
        action="append",
        type=region_argument,
        metavar="NAME=SPEC",
        help="a region: NAME=bbox:X0,Y0,X1,Y1 | NAME=polygon:FILE | NAME=edges:FILE | NAME=rest (repeat, in order)",
    )
    part.add_argument(
        "--find",
        type=integer_at_least(2, "--find takes a number of regions >= 2"),
        default=None,
        metavar="K",
        help="find K regions from a loading run's densities (normalized cut) instead of giving them",
    )
    part.add_argument("--scale", type=positive_float("--scale"), default=1.0, help="--find: the loading run's demand")
    part.add_argument("--seed", type=seed_number, default=101, help="--find: the loading run's seed")
    part.add_argument("--out", type=Path, required=True, help="folder for partition.json and partition.png")
    mfd = inner.add_parser("mfd", help="every region's MFD from SUMO loading runs (cached: an interrupted run resumes)")
    mfd.add_argument("site_folder", type=Path)
    mfd.add_argument("--partition", type=Path, required=True, help="a folder or file written by `regions partition`")
    mfd.add_argument("--scales", type=positive_float("--scales"), nargs="+", default=[0.5, 1.0, 1.5, 2.0])
    mfd.add_argument("--seeds", type=seed_number, nargs="+", default=[101, 102])
    mfd.add_argument("--cycle", type=positive_float("--cycle"), default=96.0, help="measurement interval [s]")
    mfd.add_argument("--workers", type=worker_count, default=2)
    mfd.add_argument(
        "--out",
        type=Path,
        required=True,
        help="folder for regions_mfd.{json,md,png}, regions_calibration.json (with 2+ seeds and scale 1) and the cache",
    )
    _add_compare_and_train(inner)


def _add_compare_and_train(inner: Any) -> None:
    cmp_ = inner.add_parser(
        "compare", help="multi-region controllers on a partition's calibrated macro plant, or on SUMO (--plant micro)"
    )
    cmp_.add_argument("site_folder", type=Path)
    cmp_.add_argument("--partition", type=Path, required=True)
    cmp_.add_argument("--calibration", type=Path, required=True, help="regions_calibration.json of `regions mfd`")
    cmp_.add_argument("--seeds", type=seed_number, nargs="+", default=list(range(1, 11)))
    cmp_.add_argument("--noise-sigma", type=non_negative_float("--noise-sigma"), default=0.1)
    cmp_.add_argument("--demand-scale", type=positive_float("--demand-scale"), default=1.0)
    cmp_.add_argument("--controllers", nargs="+", default=None, help="default: every one")
    cmp_.add_argument(
        "--plant",
        choices=("macro", "micro"),
        default="macro",
        help="macro: the calibrated model (seconds); micro: SUMO with meters on every boundary, one episode per "
        "controller and seed, resumable (--noise-sigma is the macro plant's only)",
    )
    cmp_.add_argument("--workers", type=worker_count, default=2, help="SUMO episodes at once (--plant micro)")
    cmp_.add_argument("--policy", type=Path, default=None, help="a policy of `regions train`: adds ppo-regions")
    train = inner.add_parser("train", help="PPO with one action per boundary, on a partition's calibrated macro plant")
    train.add_argument("site_folder", type=Path)
    train.add_argument("--partition", type=Path, required=True)
    train.add_argument("--calibration", type=Path, required=True, help="regions_calibration.json of `regions mfd`")
    train.add_argument("--demand-scale", type=positive_float("--demand-scale"), default=1.0)
    train.add_argument("--noise-sigma", type=non_negative_float("--noise-sigma"), default=0.1)
    train.add_argument(
        "--timesteps",
        type=integer_at_least(1, "--timesteps must be an integer >= 1"),
        default=200_000,
        help="control cycles in all",
    )
    train.add_argument(
        "--envs", type=integer_at_least(1, "--envs must be an integer >= 1"), default=16, help="episodes per batch"
    )
    train.add_argument("--seed", type=seed_number, default=1)
    train.add_argument("--out", type=Path, required=True, help="folder for policy.zip and training.json")
    cmp_.add_argument("--out", type=Path, required=True, help="folder for comparison.{json,md} and accumulation.png")


def region_argument(text: str) -> tuple[str, Any]:
    """``NAME=SPEC`` as (name, a RegionSpec or "rest"); one line naming what is allowed."""
    from micro.site_partition import REST
    from micro.site_region import RegionSpec

    allowed = "NAME=bbox:X0,Y0,X1,Y1, NAME=polygon:FILE, NAME=edges:FILE or NAME=rest"
    name, sep, spec = text.partition("=")
    if not sep or not name.strip():
        raise argparse.ArgumentTypeError(f"--region takes {allowed}; got {text!r}")
    if spec == REST:
        return name, REST
    kind, sep, value = spec.partition(":")
    if kind == "bbox" and sep:
        try:
            box = tuple(float(v) for v in value.split(","))
        except ValueError:
            box = ()
        if len(box) != 4 or not all(math.isfinite(v) for v in box):
            raise argparse.ArgumentTypeError(f"--region {name}=bbox: takes 4 finite numbers X0,Y0,X1,Y1; got {value!r}")
        try:
            return name, RegionSpec(bbox=box)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    if kind in ("polygon", "edges") and sep and value:
        return name, RegionSpec(**{kind: Path(value)})
    raise argparse.ArgumentTypeError(f"--region takes {allowed}; got {text!r}")


def regions(args: Any) -> int:
    handlers = {
        "known-answer": _known_answer, "partition": _partition, "mfd": _mfd, "compare": _compare, "train": _train,
    }  # fmt: skip
    handler = handlers[args.regions_command]
    return handler(args)


def _partition(args: Any) -> int:
    import json

    from micro.site_figure import draw_partition
    from micro.site_partition import partition_site
    from micro.site_region import read_network
    from perimeter_dual.core.imported_site import load_site
    from perimeter_dual.core.store import atomic_write_json

    site = load_site(args.site_folder)
    if (args.find is None) == (not args.regions):
        raise ValueError("regions partition takes --region NAME=SPEC (repeated) or --find K, one of the two")
    out = output_folder(args.out)
    regions = args.regions or _found_regions(site, args, out)
    partition = partition_site(site, regions)
    atomic_write_json(out / "partition.json", partition.to_dict())
    draw_partition(out / "partition.png", read_network(site.network_path), partition, title=site.name)
    for region, gates in zip(partition.regions, partition.outer_gates):
        into = sum(len(e) for _, h, e in partition.boundaries if h == partition.regions.index(region))
        print(
            f"{region.name}: {len(region.edges)} edges, {region.lane_km:.1f} car lane-km, "
            f"{len(gates)} outer gates, {into} boundary edges into it"
        )
    print(json.dumps({"partition": partition.fingerprint(), "out": str(out)}))
    return EXIT_OK


def _found_regions(site: Any, args: Any, out: Path) -> list[tuple[str, Any]]:
    """--find K: the regions the normalized cut finds, written as edge lists (region-1 ... in
    order of mean density) with their quality in found.json."""
    from micro.site_partitioner import edge_densities, find_regions, partition_quality
    from micro.site_region import RegionSpec
    from perimeter_dual.core.store import atomic_write_bytes, atomic_write_json

    print(f"regions partition: a loading run at x{args.scale:g} (seed {args.seed}) for the densities", file=sys.stderr)
    densities = edge_densities(site, args.scale, args.seed)
    found = find_regions(site, densities, args.find)
    quality = partition_quality(densities, found)
    names = [f"region-{r + 1}" for r in range(len(found))]
    for name, edges in zip(names, found):
        atomic_write_bytes(out / f"{name}.edges.txt", ("\n".join(edges) + "\n").encode())
    atomic_write_json(out / "found.json", {"scale": args.scale, "seed": args.seed, "quality": quality})
    print(f"regions partition: within-region share of the density variance {quality['within_variance_share']:.2f}")
    return [(name, RegionSpec(edges=out / f"{name}.edges.txt")) for name in names]


def _mfd(args: Any) -> int:
    from calibration.regions_mfd import measure_regions_mfd, write_regions_mfd
    from micro.site_partition import read_partition
    from perimeter_dual.core.imported_site import load_site

    site = load_site(args.site_folder)
    partition = read_partition(args.partition, site)
    out = output_folder(args.out)
    mfd = measure_regions_mfd(
        site,
        partition,
        args.scales,
        args.seeds,
        cache=out / "runs",
        cycle_s=args.cycle,
        workers=args.workers,
        progress=lambda msg: print(f"regions mfd: {msg}", file=sys.stderr),
    )
    paths = write_regions_mfd(mfd, out)
    sys.stdout.write(paths[1].read_text())
    seeds = sorted(set(args.seeds))
    if len(seeds) >= 2 and 1.0 in [float(s) for s in args.scales]:
        from calibration.regions_calibrate import calibrate_regions
        from calibration.regions_heldout import write_heldout
        from perimeter_dual.core.store import atomic_write_json

        calibration = calibrate_regions(mfd)
        atomic_write_json(out / "regions_calibration.json", calibration.to_dict())
        print(f"regions mfd: calibration written to {out / 'regions_calibration.json'}", file=sys.stderr)
        sys.stdout.write("\n" + write_heldout(mfd, calibration, out))
    else:
        print("regions mfd: no calibration (it needs 2 or more seeds and scale 1 among the scales)", file=sys.stderr)
    return EXIT_OK


def _site_calibration(args: Any) -> tuple[Any, Any, Any]:
    """The site, its partition and the partition's calibration the arguments name."""
    import json

    from calibration.regions_calibrate import RegionsCalibration
    from micro.site_partition import read_partition
    from perimeter_dual.core.imported_site import load_site

    site = load_site(args.site_folder)
    partition = read_partition(args.partition, site)
    try:
        doc = json.loads(args.calibration.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--calibration {args.calibration}: cannot be read as JSON ({exc})") from None
    return site, partition, RegionsCalibration.from_dict(doc, partition.fingerprint())


def _compare(args: Any) -> int:
    from perimeter_dual.experiments.regions_compare import default_controllers, run_regions_comparison

    site, partition, calibration = _site_calibration(args)
    out = output_folder(args.out)
    options = {"ppo-regions": {"policy": args.policy}} if args.policy is not None else {}
    controllers = args.controllers or list(default_controllers(options))
    title = f"{site.name}, regions {', '.join(r.name for r in partition.regions)}"
    if args.plant == "micro":
        return _compare_micro(args, site, partition, calibration, out, controllers, options, title)
    run_regions_comparison(
        calibration, out, seeds=args.seeds, noise_sigma=args.noise_sigma, demand_scale=args.demand_scale,
        controllers=controllers, options=options, title=title,
    )  # fmt: skip
    sys.stdout.write((out / "comparison.md").read_text())
    return EXIT_OK


def _train(args: Any) -> int:
    from perimeter_dual.rl.regions_ppo import RegionsTraining, train_regions_ppo

    _, _, calibration = _site_calibration(args)
    config = RegionsTraining(
        timesteps=args.timesteps, n_envs=args.envs, demand_scale=args.demand_scale, noise_sigma=args.noise_sigma,
        seed=args.seed,
    )  # fmt: skip
    out = output_folder(args.out)
    print(f"regions train: {config.timesteps:,} control cycles over {config.n_envs} episodes at once", file=sys.stderr)
    policy = train_regions_ppo(calibration, out, config)
    print(f"regions train: wrote {policy} and {out / 'training.json'}")
    return EXIT_OK


def _compare_micro(
    args: Any, site: Any, partition: Any, calibration: Any, out: Path, controllers, options, title: str
) -> int:
    from perimeter_dual.experiments.regions_micro import run_regions_micro_comparison

    doc = run_regions_micro_comparison(
        site, partition, calibration, out, seeds=args.seeds, demand_scale=args.demand_scale,
        controllers=controllers, options=options, workers=args.workers, title=title,
    )  # fmt: skip
    sys.stdout.write((out / "comparison.md").read_text())
    statuses = [v for run in doc["runs"].values() for v in run["status"].values()]
    failed = statuses.count("failed")
    cut = sum(v not in ("completed", "failed") for v in statuses)
    if failed or cut:
        print(
            f"regions compare: {failed + cut} of {len(statuses)} SUMO episodes did not complete ({failed} failed, "
            f"{cut} truncated or stalled; comparison.md names them); a rerun retries the failed ones",
            file=sys.stderr,
        )
    return EXIT_FAILED if failed else (EXIT_INCOMPLETE if cut else EXIT_OK)


def _known_answer(args: Any) -> int:
    from perimeter_dual.experiments.regions import KNOWN_ANSWER_CONTROLLERS, run_known_answer

    out = output_folder(args.out)
    controllers = args.controllers or list(KNOWN_ANSWER_CONTROLLERS)
    run_known_answer(out, seeds=args.seeds, noise_sigma=args.noise_sigma, controllers=controllers)
    sys.stdout.write((out / "known_answer.md").read_text())
    return EXIT_OK
