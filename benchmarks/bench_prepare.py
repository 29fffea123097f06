"""Throughput of `ualpr prepare` on raw scans of about 120,000 points (a 128-beam lidar).

Writes a simulated KITTI-layout recording, then times `prepare` (in-session, every scan a
submap) with `--workers` processes. The scans are read from disk, so file reading is included.
The last line is JSON with `scans_per_s` (raw scans turned into submaps per second).

    .venv/bin/python benchmarks/bench_prepare.py [--scans 60] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ualpr.data.prepare import PrepareOptions, prepare
from ualpr.data.synthetic.lidar import LidarConfig
from ualpr.data.synthetic.recordings import DriveConfig, simulate_drive, write_kitti


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=60)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    lidar = LidarConfig(beams=128, columns=1200)
    step = 2.0
    cfg = DriveConfig(radius_m=40.0, laps=(args.scans - 1) * step / (2 * np.pi * 40.0),
                      step_m=step, speed_mps=10.0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        seq = write_kitti(root / "raw", "00", simulate_drive(cfg, lidar))
        files = sorted((seq / "velodyne").glob("*.bin"))
        points = np.mean([f.stat().st_size / 16 for f in files])
        print(f"simulated {len(files)} scans of {points:,.0f} points on average "
              f"in {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        summary = prepare("kitti", [seq], root / "out",
                          PrepareOptions(name="bench", exclude_s=5.0), workers=args.workers,
                          progress=False)
        seconds = time.perf_counter() - t0
    print("\n".join(summary.lines()))
    result = {
        "scans": len(files), "points_per_scan": round(float(points)), "workers": args.workers,
        "seconds": round(seconds, 3), "scans_per_s": round(len(files) / seconds, 2),
        "submaps": summary.submaps,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
