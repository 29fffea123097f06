"""Localisation at robot scale: a raw scan to a decision, and top-10 search in a 1M-entry map.

Scan to decision (`decision_figures`): raw simulated scans of about 120,000 points (a 128-beam
lidar), each made into the network's cloud by the input recipe (`Localizer.prepare`: crop,
RANSAC ground removal, voxel downsampling to 4096 points, normalisation), embedded by Standard
MinkLoc3D (`configs/train/minkloc3d.yaml`, untrained weights: the time does not depend on them)
and matched with its uncertainty and decision against a 10,000-entry map (`Localizer.query`).
The figure is the median over scans after a warm-up, with each part's median; goal <= 50 ms.

Search (`search_figures`): a `SearchIndex` of `entries` 256-d descriptors (MinkLoc3D's output
size, `configs/train/minkloc3d.yaml`), M = 1, kind "auto" with its defaults, so past 50,000
entries it is a faiss IVF index with `default_nlist` / `default_nprobe`. Queries come one at a
time (batch 1), as a robot queries one scan at a time; the figure is the median per-query time.
Recall@10 is against exact search over the same map and queries.

The descriptors are structured, not uniform noise: a route of places whose descriptors drift
smoothly along it (interpolated between random anchors every `ANCHOR_EVERY` places) plus a
place-specific part, visited `VISITS` times with noise; queries are noisy copies of map entries
(a revisit). On uniform random unit vectors in 256-d all distances concentrate, any point's
"nearest neighbours" are barely nearer than the rest, and IVF recall there says nothing about a
map of places; real place descriptors cluster by place, which is what an inverted file exploits.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_localize.py [--entries 1000000] [--skip-search]

Verified scan to decision (`verified_figures`): loop closure over a recording with Scan
Context's candidates verified geometrically (`--verify`, the shipped configuration, verify-k
10 plus the time neighbours of the first three): per scan that has candidates, the wall time
from the raw scan's points to the verified decision, median and 90th percentile, and each
part's share; goal <= 100 ms on 2 cores. The recording is the development pair's HKU_1 (a
Livox Avia, `../shared/real/hku_pair`) where it is present, else a generated one.

Prints the figures, then one JSON line (the last line) merging every part's figures.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import numpy as np
import torch

from ualpr.evaluation.index import SearchIndex

VISITS = 10  # traversals of the route in the map
ANCHOR_EVERY = 10  # places between the random anchors the route's descriptors drift through
PLACE_SPREAD = 0.8  # norm of the place-specific part (the smooth part has norm ~0.7-1)
VISIT_NOISE = 0.5  # norm of the per-visit noise added to a place's descriptor
QUERY_NOISE = 0.5  # norm of the noise turning a map entry into a query


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def route_descriptors(entries: int, dim: int, queries: int, seed: int = 0,
                      chunk: int = 100_000) -> tuple[torch.Tensor, torch.Tensor]:
    """(map (entries, dim), queries (queries, dim)) float32 unit descriptors of a revisited route.

    Entry i is visit i // places of place i % places; a query is a map entry plus noise.
    """
    rng = np.random.default_rng(seed)
    places = -(-entries // VISITS)
    anchors = _unit(rng.standard_normal((places // ANCHOR_EVERY + 2, dim)))
    t = ((np.arange(places) % ANCHOR_EVERY) / ANCHOR_EVERY)[:, None]
    a = np.arange(places) // ANCHOR_EVERY
    smooth = (1 - t) * anchors[a] + t * anchors[a + 1]
    centre = _unit(smooth + PLACE_SPREAD * _unit(rng.standard_normal((places, dim)))).astype(
        np.float32)
    out = np.empty((entries, dim), dtype=np.float32)
    for begin in range(0, entries, chunk):
        end = min(begin + chunk, entries)
        noise = _unit(rng.standard_normal((end - begin, dim), dtype=np.float32))
        out[begin:end] = _unit(centre[np.arange(begin, end) % places] + VISIT_NOISE * noise)
    pick = rng.choice(entries, queries, replace=False)
    noise = _unit(rng.standard_normal((queries, dim), dtype=np.float32))
    query = _unit(out[pick] + QUERY_NOISE * noise).astype(np.float32)
    return torch.from_numpy(out), torch.from_numpy(query)


def _per_query_ms(index: SearchIndex, query: torch.Tensor, k: int) -> list[float]:
    times = []
    for i in range(query.shape[0]):
        one = query[i : i + 1]
        start = time.perf_counter()
        index.search(one, k)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes vs KiB


def search_figures(entries: int = 1_000_000, dim: int = 256, queries: int = 200, k: int = 10,
                   exact_queries: int = 20, seed: int = 0) -> dict:
    """Median per-query top-k time (batch 1) and recall@k of the default large-map index.

    Keys: `search_1m_ms`, `search_1m_recall_at_10`, `search_1m_exact_ms` (exact search of the
    same map, on the first `exact_queries` queries), `index_build_s` (add + IVF training),
    `search_nlist`, `search_nprobe`, `search_kind`, `search_entries`, `peak_rss_mb` (the
    process so far: the descriptors, the index's row buffer, the faiss index, the exact index).
    """
    data, query = route_descriptors(entries, dim, queries, seed)
    index = SearchIndex(1, dim, "auto", seed=seed)
    start = time.perf_counter()
    index.add(data)
    index.search(query[:1], k)  # the first search trains the IVF index
    build_s = time.perf_counter() - start
    times = _per_query_ms(index, query, k)
    approx, _ = index.search(query, k)

    exact = SearchIndex(1, dim, "exact")
    exact.add(data)
    del data
    truth, _ = exact.search(query, k)
    exact_times = _per_query_ms(exact, query[:exact_queries], k)
    hits = [len(set(a) & set(b)) for a, b in zip(approx.tolist(), truth.tolist(), strict=True)]
    return {
        "search_1m_ms": float(np.median(times)),
        "search_1m_recall_at_10": float(np.mean(hits) / k),
        "search_1m_exact_ms": float(np.median(exact_times)),
        "index_build_s": build_s,
        "search_nlist": index.nlist,
        "search_nprobe": index.nprobe,
        "search_kind": index.kind_in_use,
        "search_entries": len(index),
        "peak_rss_mb": _peak_rss_mb(),
    }


def decision_figures(map_entries: int = 10_000, scans: int = 12, rounds: int = 3,
                     warmup: int = 4) -> dict:
    """Median ms per raw scan from points to an accepted / rejected top-1 (see the docstring)."""
    from pathlib import Path

    from ualpr.data.recipe import InputRecipe
    from ualpr.data.synthetic.lidar import LidarConfig
    from ualpr.data.synthetic.recordings import DriveConfig, simulate_drive
    from ualpr.embeddings import Embeddings
    from ualpr.localize import Localizer
    from ualpr.methods import method_class
    from ualpr.models import build_model
    from ualpr.training import load_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs/train/minkloc3d.yaml")
    torch.manual_seed(0)
    method = method_class("standard")([build_model(cfg.model.name, **cfg.model.kwargs)])
    loc = Localizer(method, InputRecipe(source="bench_localize"))
    rng = np.random.default_rng(0)
    dim = int(method.embed(torch.rand(1, 4096, 3) * 2 - 1).mean.shape[2])
    mean = torch.from_numpy(rng.standard_normal((1, map_entries, dim)).astype(np.float32))
    loc.add_embeddings(Embeddings(mean), rng.uniform(0, 1000, (map_entries, 2)),
                       [f"e{i}" for i in range(map_entries)])
    loc.set_threshold(-0.5)
    lidar = LidarConfig(beams=128, columns=1100)  # about 120,000 points per scan
    drive = DriveConfig(radius_m=40.0, laps=scans * 4.0 / (2 * np.pi * 40.0), step_m=4.0)
    raw = [pts for _, _, pts in simulate_drive(drive, lidar)][:scans]
    parts: dict[str, list[float]] = {"preprocess": [], "network": [], "search": []}
    for r in range(rounds + 1):
        for scan in raw if r else raw[:warmup]:
            t0 = time.perf_counter()
            cloud = loc.prepare(scan, yaw=0.0)
            t1 = time.perf_counter()
            with torch.inference_mode():
                emb = loc.method.embed(torch.from_numpy(cloud)[None])
            t2 = time.perf_counter()
            hit = loc.query(emb, k=1)[0]
            t3 = time.perf_counter()
            assert hit.found
            if r:
                parts["preprocess"].append(t1 - t0)
                parts["network"].append(t2 - t1)
                parts["search"].append(t3 - t2)
    total = np.add(np.add(parts["preprocess"], parts["network"]), parts["search"])
    return {
        "scan_to_decision_ms": 1000 * float(np.median(total)),
        "scan_to_decision_p90_ms": 1000 * float(np.percentile(total, 90)),
        **{f"{k}_ms": 1000 * float(np.median(v)) for k, v in parts.items()},
        "scan_points": float(np.mean([len(s) for s in raw])), "decision_map_entries": len(loc),
        "decision_scans_timed": len(total), "threads": torch.get_num_threads(),
    }


def verified_figures(recording: str | None = None) -> dict:
    """Median and p90 ms per scan from a raw scan to its verified loop-closure decision."""
    import tempfile
    from pathlib import Path

    from ualpr.data.raw import read_recording
    from ualpr.localize import Localizer
    from ualpr.localize.session import loop_closure
    from ualpr.localize.verified import Verifying
    from ualpr.verification import Verifier, load_verify_options

    hku = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "hku_pair" / "HKU_1"
    if recording is None and hku.is_dir():
        recording, name = str(hku), "HKU_1 (Livox Avia, development pair)"
    if recording is None:
        from ualpr.data.synthetic.recordings import DriveConfig, write_recording

        folder = Path(tempfile.mkdtemp()) / "rec"
        write_recording(folder, "kitti", DriveConfig(route="out-and-back", length_m=600.0,
                                                     spacing_m=2.0, sensor="os1-64"))
        recording, name = str(folder), "generated out-and-back, os1-64"
    else:
        name = name if recording == str(hku) else recording
    rec = read_recording("kitti", recording)
    loc = Localizer.from_runs("scancontext", [], device="cpu")
    verifying = Verifying(Verifier(load_verify_options("default")), k=10)
    result = loop_closure(loc, rec, exclude_s=30.0, k=5, progress=False, verifying=verifying)
    with_candidates = np.array([h.found for h in result.hits])
    ms = 1000 * result.scan_seconds[with_candidates]
    total = sum(result.seconds.values())
    return {
        "verified_recording": name, "verified_scans_timed": int(with_candidates.sum()),
        "verified_scan_to_decision_ms": float(np.median(ms)),
        "verified_scan_to_decision_p90_ms": float(np.percentile(ms, 90)),
        "verified_candidates_per_scan": float(np.mean(
            [len(c.entries) for c in result.verified if c])),
        **{f"verified_share_{k}": v / total for k, v in result.seconds.items()},
        "threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--entries", type=int, default=1_000_000)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--skip-search", action="store_true", help="skip the map-search part")
    parser.add_argument("--skip-decision", action="store_true",
                        help="skip the scan-to-decision part")
    parser.add_argument("--skip-verified", action="store_true",
                        help="skip the verified scan-to-decision part")
    parser.add_argument("--recording", default=None,
                        help="KITTI-layout recording of the verified part (default: HKU_1)")
    args = parser.parse_args(argv)
    figures: dict = {}
    if not args.skip_search:
        search = search_figures(entries=args.entries, queries=args.queries)
        print(f"search: {search['search_entries']:,} entries, {search['search_kind']} "
              f"(nlist {search['search_nlist']}, nprobe {search['search_nprobe']}), "
              f"built in {search['index_build_s']:.1f} s")
        print(f"  top-10, one query at a time: {search['search_1m_ms']:.2f} ms median "
              f"(exact {search['search_1m_exact_ms']:.1f} ms), "
              f"recall@10 {search['search_1m_recall_at_10']:.3f}")
        figures.update(search)

    if not args.skip_decision:
        decision = decision_figures()
        print(f"scan to decision: {decision['scan_points']:,.0f}-point raw scans, map of "
              f"{decision['decision_map_entries']:,}, {decision['threads']} threads")
        print(f"  {decision['scan_to_decision_ms']:.1f} ms median per scan = preprocessing "
              f"{decision['preprocess_ms']:.1f} + network {decision['network_ms']:.1f} + "
              f"search and decision {decision['search_ms']:.2f}")
        figures.update(decision)

    if not args.skip_verified:
        verified = verified_figures(args.recording)
        print(f"verified scan to decision ({verified['verified_recording']}, Scan Context, "
              f"{verified['verified_candidates_per_scan']:.1f} candidates verified per scan): "
              f"{verified['verified_scan_to_decision_ms']:.1f} ms median, "
              f"{verified['verified_scan_to_decision_p90_ms']:.1f} ms p90 over "
              f"{verified['verified_scans_timed']} scans")
        print("  time shares: " + ", ".join(
            f"{k.removeprefix('verified_share_')} {100 * v:.0f}%" for k, v in verified.items()
            if k.startswith("verified_share_")))
        figures.update(verified)

    figures["peak_rss_mb"] = _peak_rss_mb()
    print(f"peak RSS {figures['peak_rss_mb']:.0f} MB")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
