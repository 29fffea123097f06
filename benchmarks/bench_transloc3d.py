"""TransLoc3D speed on our sparse backend: a training step at batch 16 and inference at batch 1.

The same clouds as `bench_network.py` (4096 points on the faces of random boxes, normalised to
[-1, 1], quantised at 0.01), so the figures compare with MinkLoc3D's; `--compare` times MinkLoc3D
in the same run. Timings are the best of several repetitions, as wall-clock and as process CPU
time (with `--threads 1` the CPU time is what a call costs on an idle core, the steadier figure
on a shared machine). Also prints where a batch-1 inference pass spends its time (prepare, stem,
adaptive receptive field, projection + transformer, aggregation). The last line is JSON.

    python benchmarks/bench_transloc3d.py [--repeats 5] [--infer-clouds 10] [--compare]
                                          [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_network import (  # noqa: E402  (the same clouds and timers as MinkLoc3D's figures)
    best_of,
    box_clouds,
    infer_fn,
    peak_rss_gb,
    train_step_fn,
)

from ualpr.models.transloc3d import TransLoc3D  # noqa: E402


def part_times_ms(model: TransLoc3D, cloud: torch.Tensor, repeats: int) -> dict[str, float]:
    """Best-of time (ms) of each part of one batch-1 inference pass, preparation included."""
    model.eval()
    times: dict[str, float] = {}

    def timed(name: str, fn: Any, *args: Any) -> Any:
        best, out = float("inf"), None
        for _ in range(repeats):
            t = time.perf_counter()
            out = fn(*args)
            best = min(best, time.perf_counter() - t)
        times[name] = round(best * 1e3, 2)
        return out

    with torch.inference_mode():
        x = timed("prepare", model.prepare, cloud)
        s = timed("stem", model.stem, x)
        a = timed("arf", model.arf, s)
        p = timed("projection", model.projection, a)
        t = timed("transformer", model.transformer, p)
        timed("aggregation", model.aggregation, t)
    times["voxels_out"] = len(s)
    return times


def transloc3d_timings(repeats: int = 5, infer_clouds: int = 10, compare: bool = False,
                       **model_kwargs: Any) -> dict[str, Any]:
    """Training step (batch 16, s), inference (batch 1, ms per cloud), peak RSS (GB) of
    TransLoc3D(**model_kwargs) on 4096-point clouds; with `compare`, MinkLoc3D's too."""
    torch.manual_seed(0)
    train_clouds = box_clouds(16, seed=1)
    test_clouds = box_clouds(infer_clouds, seed=2)
    model = TransLoc3D(**model_kwargs)
    result: dict[str, Any] = {
        "voxels_per_cloud": round(len(model.prepare(train_clouds)) / 16),
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    result.update(_measure("", model, train_clouds, test_clouds, repeats))
    result["peak_rss_gb"] = round(peak_rss_gb(), 3)
    result["parts_b1_ms"] = part_times_ms(model, test_clouds[:1], repeats)
    if compare:
        from ualpr.models.minkloc3d import MinkLoc3D

        torch.manual_seed(0)
        result.update(_measure("minkloc3d_", MinkLoc3D(), train_clouds, test_clouds, repeats))
    return result


def _measure(prefix: str, model: torch.nn.Module, train_clouds: torch.Tensor,
             test_clouds: torch.Tensor, repeats: int) -> dict[str, float]:
    train_wall, train_cpu = best_of(train_step_fn(model, train_clouds), repeats)
    infer_wall, infer_cpu = best_of(infer_fn(model, test_clouds), repeats)
    n = test_clouds.shape[0]
    return {f"{prefix}train_step_b16_s": round(train_wall, 4),
            f"{prefix}train_step_b16_cpu_s": round(train_cpu, 4),
            f"{prefix}infer_b1_ms": round(infer_wall / n * 1e3, 2),
            f"{prefix}infer_b1_cpu_ms": round(infer_cpu / n * 1e3, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--infer-clouds", type=int, default=10)
    ap.add_argument("--compare", action="store_true", help="also time MinkLoc3D in this run")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    r = transloc3d_timings(args.repeats, args.infer_clouds, args.compare)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{r['voxels_per_cloud']} voxels per cloud at 0.01, {r['parameters'] / 1e6:.2f}M params")
    print(f"TransLoc3D: train step b16 {r['train_step_b16_s']:.3f} s "
          f"(CPU {r['train_step_b16_cpu_s']:.3f} s), inference b1 {r['infer_b1_ms']:.1f} ms/cloud "
          f"(CPU {r['infer_b1_cpu_ms']:.1f} ms), peak RSS {r['peak_rss_gb']:.2f} GB")
    parts = r["parts_b1_ms"]
    print("  b1 parts (ms): " + ", ".join(f"{k} {v}" for k, v in parts.items()))
    if args.compare:
        print(f"MinkLoc3D:  train step b16 {r['minkloc3d_train_step_b16_s']:.3f} s "
              f"(CPU {r['minkloc3d_train_step_b16_cpu_s']:.3f} s), inference b1 "
              f"{r['minkloc3d_infer_b1_ms']:.1f} ms/cloud "
              f"(CPU {r['minkloc3d_infer_b1_cpu_ms']:.1f} ms)")
    print(json.dumps(r))


if __name__ == "__main__":
    main()
