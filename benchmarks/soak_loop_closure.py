"""Hours, not minutes: verified loop closure over a long generated drive, per thousand scans.

A figure-eight through a generated old town (`ualpr generate --recording`'s route code) at
`--rate-hz` (3 Hz: two hours are about 20,000 scans), each scan simulated when the stream asks
for it (nothing is written to disk: the soak measures the loop closure, not a disk), matched by
Scan Context and verified (the shipped configuration). Per thousand scans it prints the latency
from a scan's points to its decision (p50, p99) and the process's resident memory at the end of
the thousand, then the slope of each over the drive. The map passes the exact-search limit
(2,048 entries) early; the goal is a p99 of at most 333 ms (the 3 Hz budget) in every thousand
and memory that grows only with the map (the bytes per map entry are printed).

    python benchmarks/soak_loop_closure.py [--scans 20000] [--rate-hz 3] [--write OUT.json]

Prints the table, then one JSON line (the last line).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

from ualpr.data.raw import Recording
from ualpr.data.synthetic.lidar import Lidar, Pose
from ualpr.data.synthetic.recordings import (
    DriveConfig,
    drive_poses,
    lidar_for,
    route_of,
    route_scene,
)
from ualpr.localize import Localizer
from ualpr.localize.session import loop_closure
from ualpr.localize.verified import Verifying
from ualpr.verification import Verifier, load_verify_options


def _rss_mb() -> float:
    """The resident memory now (Linux /proc), in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def lazy_drive(scans: int, rate_hz: float, speed_mps: float, sensor: str, seed: int = 0,
               ) -> Recording:
    """A generated figure-eight drive whose scans are simulated as they are read."""
    cfg = DriveConfig(route="figure-eight", length_m=scans * speed_mps / rate_hz, laps=4.0,
                      rate_hz=rate_hz, speed_mps=speed_mps, sensor=sensor)
    route = route_of(cfg)
    scene = route_scene(cfg, route, seed)
    lidar = Lidar(lidar_for(cfg))
    times, poses = drive_poses(cfg, route)

    def load(path: Path) -> np.ndarray:
        i = int(path.stem)
        pose = poses[i]
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        xyz, refl = lidar.scan(scene, Pose(pose[0, 3] - cfg.origin[0],
                                           pose[1, 3] - cfg.origin[1], yaw),
                               np.random.default_rng([seed, i]))
        return np.c_[xyz, refl].astype(np.float32)

    return Recording("soak", Path("."), "generated", times, [Path(f"{i}.bin")
                                                             for i in range(len(times))],
                     poses, loader=load)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20000)
    parser.add_argument("--rate-hz", type=float, default=3.0)
    parser.add_argument("--speed-mps", type=float, default=8.0)
    parser.add_argument("--sensor", default="vlp16")
    parser.add_argument("--write", type=Path, default=None)
    args = parser.parse_args(argv)
    rec = lazy_drive(args.scans, args.rate_hz, args.speed_mps, args.sensor)
    loc = Localizer.from_runs("scancontext", [], device="cpu")
    verifying = Verifying(Verifier(load_verify_options("default")), k=10, gravity=False)
    rss: list[float] = []
    chunk = 1000

    load = rec.loader

    def sampled(path: Path) -> np.ndarray:  # the memory at the end of every thousand scans
        i = int(path.stem)
        if i and i % chunk == 0:
            rss.append(_rss_mb())
        return load(path)

    rec.loader = sampled
    start = time.perf_counter()
    result = loop_closure(loc, rec, exclude_s=30.0, k=5, progress=False, verifying=verifying)
    seconds = time.perf_counter() - start
    rss.append(_rss_mb())
    ms = 1000.0 * result.scan_seconds
    rows = []
    for k, begin in enumerate(range(0, len(ms), chunk)):
        part = ms[begin:begin + chunk]
        rows.append({"scans": begin + len(part), "p50_ms": float(np.median(part)),
                     "p99_ms": float(np.percentile(part, 99)), "rss_mb": rss[min(k, len(rss) - 1)],
                     "map_entries": begin + len(part)})
    x = np.array([r["scans"] for r in rows], np.float64)
    slope = {key: float(np.polyfit(x, [r[key] for r in rows], 1)[0] * 1000)
             for key in ("p50_ms", "p99_ms", "rss_mb")} if len(rows) > 1 else {}
    doc = {"scans": len(ms), "rate_hz": args.rate_hz, "sensor": args.sensor,
           "hours_of_driving": len(ms) / args.rate_hz / 3600, "wall_s": seconds,
           "per_thousand": rows, "slope_per_thousand_scans": slope,
           "bytes_per_map_entry": slope.get("rss_mb", float("nan")) * 2**20 / 1000,
           "p99_max_ms": max(r["p99_ms"] for r in rows),
           "goal_p99_ms": 1000.0 / args.rate_hz}
    print(f"{doc['scans']} scans ({doc['hours_of_driving']:.2f} h at {args.rate_hz:g} Hz, "
          f"{args.sensor}), {seconds / 60:.1f} min")
    print(f"  {'scans':>7}{'p50 ms':>9}{'p99 ms':>9}{'RSS MB':>9}")
    for r in rows:
        print(f"  {r['scans']:>7}{r['p50_ms']:>9.1f}{r['p99_ms']:>9.1f}{r['rss_mb']:>9.0f}")
    if slope:
        print(f"  per thousand scans: p50 {slope['p50_ms']:+.2f} ms, p99 {slope['p99_ms']:+.2f} "
              f"ms, memory {slope['rss_mb']:+.1f} MB ({doc['bytes_per_map_entry']:.0f} bytes "
              "per map entry)")
    print(f"  worst p99 {doc['p99_max_ms']:.1f} ms (budget {doc['goal_p99_ms']:.0f} ms)")
    if args.write is not None:
        args.write.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
