"""Throughput of `ualpr generate --recording` (by default a 2 km out-and-back at 10 Hz, os1-64).

Writes the recording into a temporary folder and prints scans per second of wall-clock and of
CPU time (the CPU rate is the steadier one on a shared machine), the share of time in the ray
caster, the peak RSS (flat: scans stream to disk) and the load average it ran under. The last
line is JSON.

    .venv/bin/python benchmarks/bench_recording.py [--route out-and-back] [--length-m 2000]
        [--rate-hz 10] [--sensor os1-64] [--style oldtown] [--layout kitti]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time

from ualpr.data.synthetic import lidar
from ualpr.data.synthetic.recordings import drive_options, drive_poses, write_recording


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--route", default="out-and-back")
    p.add_argument("--length-m", type=float, default=2000.0)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--sensor", default="os1-64")
    p.add_argument("--style", default="oldtown")
    p.add_argument("--layout", default="kitti")
    args = p.parse_args(argv)
    cfg = drive_options(args.route, length_m=args.length_m, rate_hz=args.rate_hz,
                        style=args.style, sensor=args.sensor)
    cast = [0.0]
    scan = lidar.Lidar.scan

    def timed(self: lidar.Lidar, *a: object, **kw: object) -> object:
        start = time.process_time()
        try:
            return scan(self, *a, **kw)
        finally:
            cast[0] += time.process_time() - start

    lidar.Lidar.scan = timed  # type: ignore[method-assign]
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as out:
        start, cpu = time.perf_counter(), time.process_time()
        write_recording(out, args.layout, cfg)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    scans = len(drive_poses(cfg)[0])
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    print(f"{scans} scans ({args.route}, {args.length_m:g} m, {args.rate_hz:g} Hz, "
          f"{args.sensor}) in {wall:.1f} s: {scans / wall:.1f} scans/s wall, {scans / cpu:.1f} "
          f"per CPU second, {100 * cast[0] / cpu:.0f}% casting; load {load:.1f} -> "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", file=sys.stderr)
    print(json.dumps({"scans_per_s": round(scans / wall, 2), "scans_per_cpu_s":
                      round(scans / cpu, 2), "cast_share": round(cast[0] / cpu, 3),
                      "scans": scans, "peak_rss_gb": round(rss_gb, 3),
                      "load_before": round(load, 2), "seconds": round(wall, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
