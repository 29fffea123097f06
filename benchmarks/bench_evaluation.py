"""Cross-run evaluation at Oxford size: `evaluate_cross_run + summarize` vs a plain per-pair loop.

An Oxford-sized set is generated in memory: 23 runs of ~413 database entries along one 4.1 km loop
(~9,500 in all), ~3,000 queries in four test regions, 506 (database run, query run) pairs;
M = 5 members of 256-d float32 descriptors. The baseline is what evaluation scripts commonly do:
per pair, a scipy cKDTree on the database run's concatenated unit member descriptors, a top-k query,
then the metrics. Prints the figures, their ratio and the peak RSS; the last line is JSON with
`eval_s`, `baseline_s`, `peak_rss_gb`.

    .venv/bin/python benchmarks/bench_evaluation.py [--runs 23] [--repeat 3] [--skip-baseline]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from ualpr.data.build import build_cross_run_set
from ualpr.data.sets import CrossRunSet, Submap
from ualpr.embeddings import Embeddings
from ualpr.evaluation import metrics
from ualpr.evaluation.protocols import evaluate_cross_run, summarize

LOOP_M = 4130.0
REGIONS = ((300.0, 625.0), (1300.0, 1625.0), (2300.0, 2625.0), (3300.0, 3625.0))


def loop_xy(s: np.ndarray) -> np.ndarray:
    """A wobbly closed loop, parametrised by arc position s in metres."""
    a = 2 * np.pi * s / LOOP_M
    r = 650.0 + 80.0 * np.sin(3 * a)
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


def make_set(num_runs: int, per_run: int, members: int, dim: int, seed: int = 0
             ) -> tuple[CrossRunSet, list[str], Embeddings]:
    rng = np.random.default_rng(seed)
    runs, arcs = [], []
    for r in range(num_runs):
        n = per_run + int(rng.integers(-20, 21))
        s = np.sort(rng.uniform(0, LOOP_M, n))
        xy = loop_xy(s) + rng.normal(0, 2.0, (n, 2))
        runs.append([Submap(f"oxford/run{r:02d}/pointcloud_20m/{i}.bin", float(a), float(b))
                     for i, (a, b) in enumerate(xy)])
        arcs.append(s)
    arc = {e.path: a for run, s in zip(runs, arcs, strict=True) for e, a in zip(run, s,
                                                                             strict=True)}

    def in_test_region(e: Submap) -> bool:
        return any(lo <= arc[e.path] < hi for lo, hi in REGIONS)

    cross = build_cross_run_set("bench", Path("."), runs, query_filter=in_test_region)
    paths = cross.paths()
    codes = rng.normal(size=(int(LOOP_M // 20) + 1, dim)).astype(np.float32)
    cell = (np.array([arc[p] for p in paths]) // 20).astype(np.int64)
    desc = codes[cell][None] + 1.1 * rng.standard_normal((members, len(paths), dim),
                                                         dtype=np.float32)
    return cross, paths, Embeddings(torch.from_numpy(desc))


def baseline(s: CrossRunSet, paths: list[str], emb: Embeddings, k: int = 25) -> dict:
    """Per pair: KD-tree over the database run, top-k per query, per-pair recall, pooled AuROC."""
    row = {p: i for i, p in enumerate(paths)}
    unit = torch.nn.functional.normalize(emb.mean, dim=-1).permute(1, 0, 2)
    flat = unit.reshape(len(paths), -1).numpy().astype(np.float64)
    recalls, recall1p, correct_all, u_all = [], [], [], []
    for m in range(s.num_runs):
        db = flat[[row[e.path] for e in s.database[m]]]
        tree = cKDTree(db)
        k1 = metrics.recall_at_one_percent_k(len(db))
        for n in range(s.num_runs):
            if n == m:
                continue
            sel = [i for i in range(len(s.queries[n])) if len(s.positives[n][i][m])]
            if not sel:
                continue
            q = flat[[row[s.queries[n][i].path] for i in sel]]
            dist, idx = tree.query(q, k=min(max(k, k1), len(db)))
            ranks = []
            for r, i in enumerate(sel):
                pos = set(s.positives[n][i][m].tolist())
                ranks.append(next((j for j, d in enumerate(idx[r]) if d in pos), -1))
            ranks = np.array(ranks)
            recalls.append([np.mean((ranks >= 0) & (ranks < kk)) for kk in range(1, 26)])
            recall1p.append(np.mean((ranks >= 0) & (ranks < k1)))
            correct_all.append(ranks == 0)
            u_all.append(-(1 - dist[:, 0] ** 2 / (2 * emb.num_members)))
    correct, u = np.concatenate(correct_all), np.concatenate(u_all)
    out = {"recall@1": 100 * float(np.mean(recalls, axis=0)[0]),
           "recall@1%": 100 * float(np.mean(recall1p))}
    out.update(metrics.uncertainty_metrics(correct, u))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=23)
    parser.add_argument("--per-run", type=int, default=413)
    parser.add_argument("--members", type=int, default=5)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--skip-baseline", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(2)

    t0 = time.perf_counter()
    s, paths, emb = make_set(args.runs, args.per_run, args.members, args.dim)
    num_db = sum(len(r) for r in s.database)
    num_q = sum(len(r) for r in s.queries)
    print(f"set: {s.num_runs} runs, {num_db} database entries, {num_q} queries, "
          f"M={args.members}, L={args.dim} (generated in {time.perf_counter() - t0:.1f} s)")

    evaluate_cross_run(s, emb, paths)  # warm-up (thread pools, allocations)
    times = []
    for _ in range(args.repeat):  # the cores are shared: report the best of a few runs
        t0 = time.perf_counter()
        table = evaluate_cross_run(s, emb, paths)
        summary = summarize(table)
        times.append(time.perf_counter() - t0)
    eval_s = min(times)
    print(f"evaluate_cross_run + summarize: {eval_s:7.2f} s   (best of {args.repeat}; "
          f"median {np.median(times):.2f} s; {summary['num_pairs']} pairs, "
          f"{summary['num_queries']} rows, R@1 {summary['recall@1']:.2f}, "
          f"R@1% {summary['recall@1%']:.2f}, AuROC {summary['auroc']:.2f})")

    baseline_s = float("nan")
    if not args.skip_baseline:
        t0 = time.perf_counter()
        base = baseline(s, paths, emb)
        baseline_s = time.perf_counter() - t0
        print(f"per-pair cKDTree baseline:      {baseline_s:7.2f} s   "
              f"(R@1 {base['recall@1']:.2f}, R@1% {base['recall@1%']:.2f}, "
              f"AuROC {base['auroc']:.2f})")
        print(f"speed-up: {baseline_s / eval_s:.1f}x")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # KiB -> GiB on Linux
    print(f"peak RSS: {peak:.2f} GB")
    print(json.dumps({"eval_s": round(eval_s, 3), "baseline_s": round(baseline_s, 3),
                      "peak_rss_gb": round(peak, 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
