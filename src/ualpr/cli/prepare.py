"""`ualpr prepare`: a user's raw lidar recordings to a benchmark folder (see docs/prepare.md)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ualpr.cli.options import (
    HelpFormatter,
    add_out_option,
    add_quiet_option,
    count,
    examples,
    seed,
)
from ualpr.data.raw import FORMATS


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "prepare",
        help="turn raw lidar recordings (KITTI, MulRan, generic) into a benchmark set",
        description="Turn raw scans + poses into submaps, evaluation pickles and training tuples "
        "in the standard layouts. in-session: one recording (MulRan style); cross-run: several "
        "recordings of one area (PointNetVLAD style). Re-running resumes.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr prepare --format kitti --input /data/kitti/sequences/00 --out bench/kitti00",
            "ualpr prepare --format mulran -i /data/mulran/DCC -o bench/dcc --workers 4",
            "ualpr prepare --format generic -i rec/a rec/b --protocol cross-run --name campus "
            "-o bench/x"),
    )
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="layout of the raw recordings (as loop-closure and localize take it)")
    # the earlier spelling, `ualpr prepare kitti ...`, stays as a hidden alias
    p.add_argument("positional_format", nargs="?", choices=FORMATS, metavar="FORMAT",
                   help=argparse.SUPPRESS)
    p.add_argument("--input", "-i", dest="inputs", action="extend", nargs="+", required=True,
                   metavar="PATH", help="a recording, or a folder of recordings (repeatable)")
    add_out_option(p, "output benchmark folder")
    p.add_argument("--protocol", choices=("in-session", "cross-run"), default="in-session",
                   help="in-session: one recording revisits itself; cross-run: several "
                        "recordings of one area")
    p.add_argument("--name", help="set name (default: the first input's folder name)")
    p.add_argument("--poses", type=Path, help="pose file (KITTI poses.txt or generic CSV) when "
                   "not in its default place; one recording only")
    p.add_argument("--transform", nargs="+", metavar="FILE", default=None,
                   help="cross-run: per --input, in order, a 4 x 4 transform file (text, '#' "
                        "comments) mapping that recording's world frame into the common one, "
                        "or '-' for none (recordings whose poses come from separate SLAM runs)")
    p.add_argument("--workers", type=count, default=2,
                   help="processes (output does not depend on it)")
    g = p.add_argument_group("protocol thresholds")
    g.add_argument("--exclude-seconds", type=float, default=90.0,
                   help="in-session: scans this recent are not a query's database")
    g.add_argument("--revisit-m", type=float, default=10.0,
                   help="in-session: revisit / correct-match distance")
    g.add_argument("--positive-m", type=float, default=25.0,
                   help="cross-run: positive distance")
    g.add_argument("--train-positive-m", type=float, default=10.0,
                   help="training tuples: a submap this close is a positive")
    g.add_argument("--train-negative-m", type=float,
                   help="beyond this a submap is a negative (in-session 20, cross-run 50)")
    s = p.add_argument_group("submaps")
    s.add_argument("--spacing-m", type=float,
                   help="a submap every this many metres (in-session 0 = every scan, cross-run 10)")
    s.add_argument("--accumulate-m", type=float, default=0.0,
                   help="merge the scans within this travelled distance window (0 = single scans)")
    s.add_argument("--min-range-m", type=float, default=0.1,
                   help="drop points closer to the sensor than this")
    s.add_argument("--max-range-m", type=float, default=80.0,
                   help="drop points farther from the sensor than this")
    s.add_argument("--crop-m", type=float, default=25.0, help="keep points this close")
    s.add_argument("--ground", choices=("ransac", "height", "none"), default="ransac",
                   help="how ground points are removed")
    s.add_argument("--ground-threshold-m", type=float, default=0.2,
                   help="a point this close to the ground plane is ground")
    s.add_argument("--sensor-height-m", type=float,
                   help="propose ground planes only from points below half this height")
    s.add_argument("--min-points", type=count, default=1024,
                   help="skip a submap with fewer points after ground removal and crop")
    s.add_argument("--scale", choices=("pointnetvlad", "mulran"),
                   help="in-session .npy scale; cross-run is always pointnetvlad "
                        "(default: mulran)")
    s.add_argument("--pose-tolerance-s", type=float, default=0.05,
                   help="MulRan: the largest scan-to-pose time gap matched, in seconds")
    s.add_argument("--on-bad-scan", choices=("error", "skip"), default="error",
                   help="an unreadable scan file stops the run (error) or is skipped and counted")
    s.add_argument("--seed", type=seed, default=0, help="seed of the ground fit and sampling")
    add_quiet_option(p, "progress bar")
    p.set_defaults(func=run)


def raw_format(args: argparse.Namespace) -> str:
    """`--format`, or the positional spelling of earlier versions; one of them, not two."""
    from ualpr.errors import ConfigError

    given = {f for f in (args.format, args.positional_format) if f is not None}
    if not given:
        raise ConfigError(f"--format is required ({', '.join(FORMATS)})")
    if len(given) > 1:
        raise ConfigError(f"--format {args.format} and the positional format "
                          f"{args.positional_format} disagree; give --format alone")
    return given.pop()


def run(args: argparse.Namespace) -> int:
    from ualpr.data.prepare import PrepareOptions, prepare
    from ualpr.fileio import check_output_dir

    fmt = raw_format(args)
    check_output_dir(args.out)
    name = args.name or Path(os.path.normpath(args.inputs[0])).name
    options = PrepareOptions(
        protocol=args.protocol, name=name, exclude_s=args.exclude_seconds,
        revisit_m=args.revisit_m, positive_m=args.positive_m,
        train_positive_m=args.train_positive_m, train_negative_m=args.train_negative_m,
        spacing_m=args.spacing_m, accumulate_m=args.accumulate_m,
        min_range_m=args.min_range_m, max_range_m=args.max_range_m, crop_m=args.crop_m,
        ground=args.ground, ground_threshold_m=args.ground_threshold_m,
        sensor_height_m=args.sensor_height_m, min_points=args.min_points, scale=args.scale,
        pose_tolerance_s=args.pose_tolerance_s, on_bad_scan=args.on_bad_scan, seed=args.seed,
    )
    summary = prepare(fmt, args.inputs, args.out, options, workers=args.workers,
                      poses_path=args.poses, progress=not args.quiet and sys.stderr.isatty(),
                      transforms=None if args.transform is None else
                      [None if t == "-" else Path(t) for t in args.transform])
    print("\n".join(summary.lines()))
    print(f"  summary: {summary.outputs['summary']}")
    return 0
