"""MinkLoc3D speed on our sparse backend: a training step at batch 16 and inference at batch 1.

Clouds are 4096 points on the surfaces of random boxes (walls and roofs of a ground-removed
street scene), normalised to [-1, 1] as PointNetVLAD submaps, about 3,700 voxels at 0.01.
Inference also reports its first part alone: quantisation and kernel maps (`prepare`).
In the same run the script times a baseline: spconv if installed, else a naive variant of our
backend (kernel maps rebuilt in every layer, no fused top-down convolution). Timings are the
best of several repetitions (shared machines are noisy). The last line is JSON.

PointNetVLAD and TransLoc3D (default settings) are timed in the same run, beside MinkLoc3D
(`--only-minkloc3d` skips them).

    python benchmarks/bench_network.py [--repeats 5] [--profile] [--only-minkloc3d]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import resource
import sys
import time
from collections.abc import Callable

import torch

from ualpr.models.minkloc3d import MinkLoc3D


def box_clouds(batch: int, points: int = 4096, seed: int = 0) -> torch.Tensor:
    """(batch, points, 3) float32 clouds sampled on the faces (sides, top) of random boxes."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(batch):
        n_boxes = int(torch.randint(6, 14, (1,), generator=g))
        per = points // n_boxes + 1
        parts = []
        for _ in range(n_boxes):
            centre = (torch.rand(3, generator=g) * 2 - 1) * torch.tensor([10.0, 10.0, 0.0])
            size = torch.rand(3, generator=g) * torch.tensor([6.0, 6.0, 4.0]) + torch.tensor(
                [0.5, 0.5, 1.0])
            p = (torch.rand(per, 3, generator=g) - 0.5) * size
            face = torch.randint(0, 5, (per,), generator=g)  # 4 sides and the roof
            axis = torch.where(face < 2, 0, torch.where(face < 4, 1, 2))
            side = torch.where((face % 2 == 0) | (face == 4), 0.5, -0.5)
            p[torch.arange(per), axis] = side * size[axis]
            a = float(torch.rand(1, generator=g)) * math.pi
            rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                                [0.0, 0.0, 1.0]])
            parts.append(p @ rot.T + centre + torch.tensor([0.0, 0.0, float(size[2]) / 2]))
        cloud = torch.cat(parts)[:points]
        cloud = cloud - cloud.mean(0)
        out.append(cloud / cloud.abs().max())
    return torch.stack(out).float()


def best_of(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, float]:
    """Best wall-clock and best process-CPU seconds of `repeats` calls. With one thread the CPU
    time is what the call costs on an idle core, a steadier figure on a shared machine."""
    for _ in range(warmup):
        fn()
    wall = cpu = math.inf
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return wall, cpu


def peak_rss_gb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / (1024**3 if sys.platform == "darwin" else 1024**2)


def train_step_fn(model: torch.nn.Module, clouds: torch.Tensor) -> Callable[[], float]:
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-3)
    model.train()

    def step() -> float:
        opt.zero_grad(set_to_none=True)
        d = model(clouds)
        # a batch-hard-like loss on the descriptors: enough to exercise backward fully
        loss = torch.cdist(d, d).mean() + d.pow(2).mean()
        loss.backward()
        opt.step()
        return float(loss.detach())

    return step


def infer_fn(model: torch.nn.Module, clouds: torch.Tensor) -> Callable[[], None]:
    model.eval()

    def run() -> None:
        with torch.inference_mode():
            for i in range(clouds.shape[0]):
                model(clouds[i : i + 1])

    return run


def prepare_fn(model: torch.nn.Module, clouds: torch.Tensor) -> Callable[[], None]:
    """Quantisation and kernel maps alone, cloud by cloud (the part of inference before the
    forward pass)."""

    def run() -> None:
        with torch.inference_mode():
            for i in range(clouds.shape[0]):
                model.prepare(clouds[i : i + 1])

    return run


def measure(model: torch.nn.Module, train_clouds: torch.Tensor, infer_clouds: torch.Tensor,
            repeats: int) -> dict[str, float]:
    train, train_cpu = best_of(train_step_fn(model, train_clouds), repeats)
    rss = peak_rss_gb()
    infer, infer_cpu = best_of(infer_fn(model, infer_clouds), repeats)
    n = infer_clouds.shape[0]
    out = {"train": train, "train_cpu": train_cpu, "infer_ms": infer / n * 1e3,
           "infer_cpu_ms": infer_cpu / n * 1e3, "rss": rss}
    if hasattr(model, "prepare"):
        prep, _ = best_of(prepare_fn(model, infer_clouds), repeats)
        out["prepare_ms"] = prep / n * 1e3
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--infer-clouds", type=int, default=10)
    ap.add_argument("--profile", action="store_true", help="print a torch.profiler table")
    ap.add_argument("--only-minkloc3d", action="store_true",
                    help="skip PointNetVLAD and TransLoc3D")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads (0: torch's default); on a loaded machine 1 thread is "
                         "far less noisy than 2, whose parallel regions wait for each other")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    train_clouds = box_clouds(16, seed=1)
    infer_clouds = box_clouds(args.infer_clouds, seed=2)
    model = MinkLoc3D()
    voxels = len(model.prepare(train_clouds)) / 16
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{voxels:.0f} voxels per cloud at 0.01")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        step = train_step_fn(model, train_clouds)
        step()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
    ours = measure(model, train_clouds, infer_clouds, args.repeats)
    print(f"ours:     train step b16 {ours['train']:.3f} s (CPU {ours['train_cpu']:.3f} s), "
          f"inference b1 {ours['infer_ms']:.1f} ms/cloud (CPU {ours['infer_cpu_ms']:.1f} ms; "
          f"quantisation + kernel maps {ours['prepare_ms']:.1f} ms), peak RSS {ours['rss']:.2f} GB")
    # spconv is the intended external baseline when installed, but a MinkLoc3D on spconv is not
    # written here (its CPU build fails in backward, see DESIGN.md), so say so and use ours-naive.
    if importlib.util.find_spec("spconv") is not None:
        print("note: spconv is installed but this script has no spconv MinkLoc3D; using ours-naive")
    baseline = "ours-naive (kernel maps rebuilt per layer, unfused top-down)"
    torch.manual_seed(0)
    naive = MinkLoc3D(cache_kernel_maps=False, fuse_top_down=False)
    base = measure(naive, train_clouds, infer_clouds, args.repeats)
    print(f"baseline: {baseline}: train step b16 {base['train']:.3f} s "
          f"(CPU {base['train_cpu']:.3f} s), inference b1 {base['infer_ms']:.1f} ms "
          f"(CPU {base['infer_cpu_ms']:.1f} ms)")
    others: dict[str, float] = {}
    if not args.only_minkloc3d:
        from ualpr.models import build_model

        for name in ("pointnetvlad", "transloc3d"):
            torch.manual_seed(0)
            r = measure(build_model(name), train_clouds, infer_clouds, args.repeats)
            print(f"{name + ':':<13} train step b16 {r['train']:.3f} s (CPU {r['train_cpu']:.3f} "
                  f"s), inference b1 {r['infer_ms']:.1f} ms/cloud (CPU {r['infer_cpu_ms']:.1f} "
                  f"ms), peak RSS so far {r['rss']:.2f} GB")
            others |= {f"{name}_train_step_b16_s": round(r["train"], 4),
                       f"{name}_infer_b1_ms": round(r["infer_ms"], 2)}
    print(json.dumps({
        "train_step_b16_s": round(ours["train"], 4),
        "infer_b1_ms": round(ours["infer_ms"], 2),
        "peak_rss_gb": round(ours["rss"], 3),
        "baseline": baseline,
        "baseline_train_step_b16_s": round(base["train"], 4),
        "baseline_infer_b1_ms": round(base["infer_ms"], 2),
        "threads": torch.get_num_threads(),
        "train_step_b16_cpu_s": round(ours["train_cpu"], 4),
        "infer_b1_cpu_ms": round(ours["infer_cpu_ms"], 2),
        "infer_b1_prepare_ms": round(ours["prepare_ms"], 2),
        "baseline_train_step_b16_cpu_s": round(base["train_cpu"], 4),
        "baseline_infer_b1_cpu_ms": round(base["infer_cpu_ms"], 2),
        **others,
    }))


if __name__ == "__main__":
    main()
