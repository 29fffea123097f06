"""The deployment commands: from trained runs to loop closures on raw recordings.

    ualpr map build    --method NAME --runs RUN... --input REC --format F --out MAP
    ualpr loop-closure --method NAME --runs RUN... --input REC --format F --out DIR
                       [--exclude-seconds 30] [--threshold threshold.json]
    ualpr localize     --map MAP --input REC --format F --out DIR

Raw recordings are read by the readers of `ualpr prepare` (KITTI, MulRan, generic) and each scan
is preprocessed by the run's input recipe (docs/localization.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ualpr.cli.options import (
    HelpFormatter,
    add_device_option,
    add_quiet_option,
    config_file,
    count,
    examples,
    non_negative,
    positive,
    seed,
)
from ualpr.data.raw import FORMATS

K_DEFAULT = 5
_BUILD = "--method standard --runs runs/std --input raw/seq00 --format kitti --out maps/town"


def _recording_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input", "-i", required=True, type=Path, metavar="RECORDING",
                   help="one raw recording (a KITTI sequence, a MulRan run, a generic folder), "
                        "or a folder holding one (a KITTI root), as `ualpr prepare` takes it")
    p.add_argument("--format", required=True, choices=FORMATS, help="its layout")
    p.add_argument("--poses", type=Path, default=None,
                   help="pose file when not in its default place (KITTI poses.txt, generic CSV)")
    p.add_argument("--transform", type=Path, default=None, metavar="FILE",
                   help="a 4 x 4 rigid transform (text, '#' comments) applied to every pose: "
                        "the recording's world into the map's (e.g. from ICP)")


def _method_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--method", required=True,
                   help="a method name (standard, ensemble, ...) or a configs/methods YAML")
    p.add_argument("--runs", nargs="+", default=[], type=Path, metavar="RUN",
                   help="its run folder(s), as `ualpr train --method` wrote them (none for a "
                        "handcrafted method: scancontext)")


def _common(p: argparse.ArgumentParser) -> None:
    add_device_option(p)
    p.add_argument("--seed", type=seed, default=0, help="seed of the preprocessing")
    add_quiet_option(p, "progress bar")


def _session_args(p: argparse.ArgumentParser, radius: str, default_m: float) -> None:
    p.add_argument("--out", "-o", required=True, type=Path, metavar="DIR",
                   help="where closures.csv, route.png, summary.json and evaluation/ go")
    p.add_argument("--k", type=count, default=K_DEFAULT,
                   help="candidates per scan in closures.csv")
    p.add_argument(f"--{radius}", type=positive, default=default_m, dest="radius_m",
                   help="a closure is right within this distance of the poses, in metres (as "
                        "`ualpr evaluate`)")


def _verify_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "verification", "register every scan's candidates to it before trusting one "
        "(docs/localization.md, 'Verified loop closure')")
    g.add_argument("--verify", nargs="?", const="default", default=None, metavar="CONFIG",
                   type=config_file("verify"),
                   help="verify candidates geometrically, with a configs/verify config by name "
                        "or a YAML path (alone: default); the decision is the verified top-1, "
                        "with its relative pose")
    g.add_argument("--verify-k", type=count, default=10, metavar="N",
                   help="candidates of the method verified per scan (--k: those written)")
    g.add_argument("--verify-with", default=None, metavar="METHOD",
                   help="verify another method's candidates too (e.g. scancontext, which finds "
                        "revisits driven in reverse): a method that needs no runs")
    g.add_argument("--gravity", choices=("poses", "none"), default="poses",
                   help="level scans with the poses' roll and pitch (what an IMU gives; the "
                        "heading is never read), or not at all")
    g.add_argument("--pose-graph", type=Path, default=None, metavar="FILE",
                   help="write the accepted closures as g2o EDGE_SE3:QUAT lines")


def register(subparsers: argparse._SubParsersAction) -> None:
    m = subparsers.add_parser("map", help="build a portable map bundle from a raw recording",
                              description="Map bundles for `ualpr localize` and `ualpr.Localizer`.",
                              formatter_class=HelpFormatter,
                              epilog=examples(f"ualpr map build {_BUILD}",
                                              "ualpr map build --help"))
    msub = m.add_subparsers(dest="map_command", metavar="ACTION")
    b = msub.add_parser(
        "build", help="embed every scan of a recording into a map bundle",
        description="Embed every scan of a raw recording with a trained method (its input "
                    "recipe applied) into a portable map bundle: weights, descriptors, poses, "
                    "recipe and threshold in one folder with no absolute paths.",
        formatter_class=HelpFormatter,
        epilog=examples(f"ualpr map build {_BUILD}",
                        "ualpr map build --method ensemble --runs runs/ens --input raw/dcc "
                        "--format mulran \\\n"
                        "      --threshold cal/threshold.json --device cpu --out maps/dcc"))
    _method_args(b)
    _recording_args(b)
    b.add_argument("--out", "-o", required=True, type=Path, metavar="MAP",
                   help="the bundle folder (must not exist or be empty)")
    b.add_argument("--threshold", type=Path, default=None, metavar="FILE",
                   help="threshold.json of `ualpr calibrate` to store in the bundle")
    _common(b)
    b.set_defaults(func=build_map)
    m.set_defaults(func=lambda args: (m.print_help(), 2)[1])

    lc = subparsers.add_parser(
        "loop-closure", help="online loop closure on a raw recording",
        description="Online loop closure: each scan of a raw recording queries every earlier "
                    "scan older than --exclude-seconds (30 s by default, a robot's window; "
                    "`ualpr evaluate` takes the paper's 90 s), then joins the map. Writes "
                    "closures.csv, route.png, summary.json and, from the poses, the benchmark's "
                    "metrics in evaluation/.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr loop-closure --method ensemble --runs runs/ens --input raw/seq00 --format kitti "
            "--out lc/",
            "ualpr loop-closure --method standard --runs runs/std --input raw/dcc --format mulran "
            "\\\n      --threshold cal/threshold.json --exclude-seconds 60 --out lc/"))
    _method_args(lc)
    _recording_args(lc)
    _session_args(lc, "revisit-m", 10.0)
    lc.add_argument("--exclude-seconds", type=non_negative, default=30.0,
                    help="scans this recent (seconds) are never candidates")
    lc.add_argument("--threshold", type=Path, default=None, metavar="FILE",
                    help="threshold.json of `ualpr calibrate` (without it nothing is accepted)")
    _verify_args(lc)
    _common(lc)
    lc.set_defaults(func=run_loop_closure)

    lo = subparsers.add_parser(
        "localize", help="localise a raw recording against a map bundle",
        description="Every scan of a raw recording against a map bundle of `ualpr map build`. "
                    "Writes closures.csv, route.png, summary.json and, from the poses, the "
                    "cross-run metrics in evaluation/.",
        formatter_class=HelpFormatter,
        epilog=examples(
            "ualpr localize --map maps/town --input raw/kitti_day2 --format kitti --out loc/",
            "ualpr localize --map maps/town --input raw/day2 --format generic --transform icp.txt "
            "\\\n      --threshold cal/threshold.json --out loc/"))
    lo.add_argument("--map", required=True, type=Path, metavar="MAP", help="a map bundle")
    _recording_args(lo)
    _session_args(lo, "positive-m", 25.0)
    lo.add_argument("--threshold", type=Path, default=None, metavar="FILE",
                    help="a threshold.json replacing the bundle's")
    _common(lo)
    lo.set_defaults(func=run_localize)


# --------------------------------------------------------------------------- handlers
def _recording(args: argparse.Namespace) -> Any:
    from ualpr.data.raw import discover_recordings, read_recording, read_transform
    from ualpr.errors import DataFormatError, UalprError

    try:
        found = discover_recordings(args.format, [args.input])
    except DataFormatError:
        found = [args.input]  # no recording in it: its reader says what is wrong
    if len(found) > 1:
        shown = ", ".join(p.name for p in found[:8]) + (", ..." if len(found) > 8 else "")
        raise UalprError(f"--input {args.input}: holds {len(found)} {args.format} recordings "
                         f"({shown}); name one, e.g. --input {found[0]}")
    rec = read_recording(args.format, found[0], args.poses)
    if args.transform is not None:
        rec.poses = read_transform(args.transform) @ rec.poses
    return rec


def _localizer(args: argparse.Namespace) -> Any:
    from ualpr.devices import resolve_device
    from ualpr.localize import Localizer

    device = resolve_device(args.device)
    loc = Localizer.from_runs(args.method, args.runs, device=str(device))
    loc.seed = args.seed
    if args.threshold is not None:
        loc.set_threshold(args.threshold)
    return loc


def _source(args: argparse.Namespace, recording: Any) -> dict[str, Any]:
    return {"recording": recording.name, "format": args.format, "scans": len(recording)}


def build_map(args: argparse.Namespace) -> int:
    import numpy as np

    from ualpr.errors import UalprError
    from ualpr.fileio import check_output_dir
    from ualpr.localize.bundle import BUNDLE_JSON
    from ualpr.localize.session import add_recording

    if (args.out / BUNDLE_JSON).exists() or (args.out.exists() and not args.out.is_dir()):
        raise UalprError(f"--out {args.out}: already holds a map or a file; choose another")
    check_output_dir(args.out)  # before the embedding of every scan, not after it
    loc = _localizer(args)
    rec = _recording(args)
    add_recording(loc, rec, progress=not args.quiet and sys.stderr.isatty())
    loc.save(args.out, source=_source(args, rec))
    positions = rec.positions()
    span = np.ptp(positions, axis=0) if len(positions) else np.zeros(2)
    print(f"map of {len(loc)} scans of {rec.name} ({loc.method.name}, route spans "
          f"{span[0]:.0f} x {span[1]:.0f} m), "
          + ("uncalibrated" if loc.threshold is None else f"accept U <= {loc.threshold:.6g}"))
    print(f"  -> {args.out}")
    return 0


def _arguments(args: argparse.Namespace) -> dict[str, Any]:
    """The command's options as a session records them (its paths relative to --out)."""
    return {k: v for k, v in vars(args).items() if k != "func"}


def _verifying(args: argparse.Namespace) -> Any:
    """The verification of a loop closure, from its options (None: not verifying)."""
    from ualpr.errors import UalprError
    from ualpr.localize import Localizer
    from ualpr.localize.verified import Verifying
    from ualpr.verification import Verifier, load_verify_options

    if args.verify is None:
        if args.verify_with is not None or args.pose_graph is not None:
            raise UalprError("--verify-with and --pose-graph need --verify")
        return None
    also = None
    if args.verify_with is not None:
        from ualpr.devices import resolve_device

        also = Localizer.from_runs(args.verify_with, [], device=str(resolve_device(args.device)))
        also.seed = args.seed
    verifier = Verifier(load_verify_options(args.verify), radius_m=args.radius_m)
    return Verifying(verifier, k=args.verify_k, also=also, gravity=args.gravity == "poses")


def run_loop_closure(args: argparse.Namespace) -> int:
    from ualpr.fileio import check_output_dir
    from ualpr.localize.session import loop_closure, summary_lines, write_session

    check_output_dir(args.out)
    if args.pose_graph is not None:
        check_output_dir(args.pose_graph.parent, "--pose-graph")
    verifying = _verifying(args)
    loc = _localizer(args)
    loc.place_radius_m = args.radius_m  # "another place" is beyond the revisit radius
    rec = _recording(args)
    result = loop_closure(loc, rec, exclude_s=args.exclude_seconds, k=args.k,
                          progress=not args.quiet and sys.stderr.isatty(), verifying=verifying)
    summary = write_session(args.out, result, loc, radius_m=args.radius_m,
                            arguments={"command": "loop-closure", **_arguments(args)})
    print("\n".join(summary_lines(summary, args.out)))
    if args.pose_graph is not None:
        from ualpr.localize.posegraph import write_pose_graph

        edges = write_pose_graph(args.pose_graph, result)
        print(f"  -> {args.pose_graph} ({edges} accepted closures as g2o edges)")
    return 0


def run_localize(args: argparse.Namespace) -> int:
    from ualpr.devices import resolve_device
    from ualpr.fileio import check_output_dir
    from ualpr.localize import Localizer
    from ualpr.localize.session import localize_recording, summary_lines, write_session

    check_output_dir(args.out)
    loc = Localizer.load(args.map, device=str(resolve_device(args.device)))
    loc.seed = args.seed
    if args.threshold is not None:
        loc.set_threshold(args.threshold)
    rec = _recording(args)
    result = localize_recording(loc, rec, k=args.k,
                                progress=not args.quiet and sys.stderr.isatty())
    summary = write_session(args.out, result, loc, radius_m=args.radius_m,
                            arguments={"command": "localize", **_arguments(args)})
    print("\n".join(summary_lines(summary, args.out)))
    return 0
