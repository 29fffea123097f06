"""`ualpr generate`: procedural lidar worlds as a benchmark folder (docs/worlds.md), or one
simulated raw recording in the KITTI, MulRan or generic layout (`--recording`), the demo input of
`ualpr prepare` and of loop closure on raw scans."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ualpr.cli.options import (
    HelpFormatter,
    add_quiet_option,
    config_file,
    count,
    examples,
    positive,
    seed,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "generate", help="generate procedural lidar worlds in the Oxford / MulRan formats",
        description="Generate procedural lidar worlds (configs/worlds/*.yaml) into DIR. "
                    "Re-running resumes: complete submaps are kept; CSVs, pickles and "
                    "benchmark.json are written last.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr generate --config demo --out data/demo --preview",
            "ualpr generate --config my_worlds.yaml --out data/mine --workers 4",
            "ualpr generate --recording kitti --laps 3 --out raw/kitti_sim",
            "ualpr generate --recording kitti --route out-and-back --length-m 2000 --rate-hz 10 "
            "--sensor avia --out raw/avia_2km"),
    )
    p.add_argument("--config", type=config_file("worlds"), metavar="NAME|FILE",
                   help="worlds config: a shipped one by name (demo, smoke; found from any "
                        "folder) or the path of a YAML file")
    p.add_argument("--recording", choices=("kitti", "mulran", "generic"), default=None,
                   help="instead of worlds: one simulated raw recording in this layout")
    # the recording's drive (ualpr.data.synthetic.recordings.drive_options; the choices are
    # its ROUTES, STYLES and SENSOR_PRESETS, spelt out so `ualpr --help` imports nothing more)
    rec = p.add_argument_group("with --recording")
    rec.add_argument("--route", choices=("loop", "out-and-back", "figure-eight"), default="loop",
                     help="laps of a 40 m loop road; a road out and back (revisits in "
                          "reverse); a figure eight (revisits the same way, reverse at its "
                          "crossing)")
    rec.add_argument("--length-m", type=positive, metavar="M",
                     help="metres driven (default: --laps of the loop; 2000 on the other routes)")
    rec.add_argument("--laps", type=positive, metavar="N",
                     help="laps of the loop or the figure-eight (default: 2)")
    rec.add_argument("--spacing-m", type=positive, metavar="M",
                     help="a scan every so many metres (default: 5)")
    rec.add_argument("--rate-hz", type=positive, metavar="HZ",
                     help="instead of --spacing-m: scans a second (10 like a spinning lidar)")
    rec.add_argument("--speed-mps", type=positive, metavar="V",
                     help="driving speed (default: 5 on the loop, 10 on the other routes)")
    rec.add_argument("--style", choices=("oldtown", "suburb", "campus", "riverside"),
                     help="the world an out-and-back or figure-eight drives through "
                          "(default: oldtown)")
    rec.add_argument("--sensor", choices=("vlp16", "hdl32", "os1-64", "os1-128", "avia"),
                     help="a lidar preset (default: 32 beams, 512 columns)")
    rec.add_argument("--seed", type=seed, default=0, help="the sensor noise and the parked cars "
                     "(the place stays the same)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--preview", action="store_true",
                   help="also write PNG maps and submap views to DIR/preview/")
    p.add_argument("--workers", type=count, default=2, help="processes")
    add_quiet_option(p, "progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ualpr.data.synthetic.config import load_config
    from ualpr.data.synthetic.generate import generate
    from ualpr.fileio import check_output_dir

    check_output_dir(args.out)
    if args.recording is not None:
        from ualpr.data.synthetic.recordings import drive_options, write_recording

        drive = drive_options(args.route, args.laps, args.length_m, args.spacing_m, args.rate_hz,
                              args.speed_mps, args.style, args.sensor)
        folder = write_recording(args.out, args.recording, drive, seed=args.seed)
        print(f"{folder}: a simulated {args.recording} recording (read it with "
              f"`ualpr prepare {args.recording} --input {folder}`)")
        return 0
    if args.config is None:
        from ualpr.errors import UalprError

        raise UalprError("give --config NAME|WORLDS.yaml (or --recording FORMAT)")
    config = load_config(args.config)
    start = time.perf_counter()
    summary = generate(config, args.out, workers=args.workers,
                       progress=not args.quiet and sys.stderr.isatty(),
                       preview=args.preview)
    n = sum(e["count"] for env in summary["environments"] for e in env["runs"])
    print(f"{args.out}: {len(summary['environments'])} environments, {n} submaps, "
          f"{len(summary['sets'])} sets in {time.perf_counter() - start:.1f} s")
    return 0
