"""STUN at a small budget: which settings make its variance mean what STUN intends?

Trains STUN students from one trained Standard run (the teacher) in several settings and, on
every evaluation set of a benchmark folder, reports R@1, the native AuROC, the rank correlation
of the uncertainty with the descriptor's L1 norm (the degeneracy check: |rho| > 0.9 is a
function of the norm) and with the student's actual squared distance to the teacher (what
STUN's variance is meant to predict). Not a timing benchmark; the last line is JSON.

    python benchmarks/study_stun_variants.py --data runs/demo/data \
        --teacher runs/demo/runs/oldtown/standard --out runs/stun_study [--epochs 10]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from ualpr.data.sets import find_evaluation_sets as find_benchmark_sets
from ualpr.evaluation.bootstrap import BootstrapOptions
from ualpr.evaluation.table import QueryTable
from ualpr.methods import TrainRequest, method_class
from ualpr.methods.evaluate import evaluate_method_on_sets
from ualpr.reproducibility import prepare_cpu_math

VARIANTS = {
    "paper (from teacher, raw head, lr 1e-5)": {},
    "from teacher, unit head, lr 1e-5": {"normalized_head": True},
    "from teacher, unit head, lr 1e-3": {"normalized_head": True, "lr": 1e-3},
    "from scratch, raw head, lr 1e-3": {"init": "scratch", "lr": 1e-3},
    "from scratch, unit head, lr 1e-3 (demo)": {"init": "scratch", "lr": 1e-3,
                                                "normalized_head": True},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--teacher", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--epochs", type=int, default=10)
    args = parser.parse_args()
    prepare_cpu_math()
    sets = find_benchmark_sets(args.data)
    stun, standard = method_class("stun"), method_class("standard")
    teacher = standard.from_runs([args.teacher])
    cache = args.out / "cache"
    summary = {}
    for k, (label, options) in enumerate(VARIANTS.items()):
        run = args.out / f"variant_{k}"
        stun.train_runs(TrainRequest(data=args.data, out=run / "run", teacher=args.teacher,
                                     method_train={"epochs": args.epochs, **options}, seed=0,
                                     resume=True, progress=False))
        method = stun.from_runs([run / "run"])
        metrics = evaluate_method_on_sets(method, sets, run / "eval", cache_dir=cache,
                                          bootstrap=BootstrapOptions(resamples=0))
        rows = {}
        for s in sets:
            table = QueryTable.from_csv(run / "eval" / s.name / "queries.csv")
            t = teacher.embed_paths(s.root, s.paths(), cache_dir=cache).mean[0]
            e = method.embed_paths(s.root, s.paths(), cache_dir=cache)
            distance = ((t - e.mean[0]) ** 2).sum(-1).numpy()
            rows[s.name] = {
                "recall@1": metrics[s.name]["recall@1"], "auroc": metrics[s.name]["auroc"],
                "rho_norm": float(spearmanr(table.uncertainty,
                                            table.query_descriptor_l1).statistic),
                "rho_teacher_distance": float(spearmanr(e.variance[0].mean(-1).numpy(),
                                                        distance).statistic),
            }
        summary[label] = {
            "sets": rows,
            "mean_auroc": float(np.mean([r["auroc"] for r in rows.values()])),
            "max_abs_rho_norm": float(max(abs(r["rho_norm"]) for r in rows.values())),
            "mean_rho_teacher_distance": float(np.mean([r["rho_teacher_distance"]
                                                        for r in rows.values()])),
            "mean_recall@1": float(np.mean([r["recall@1"] for r in rows.values()])),
        }
        s = summary[label]
        print(f"{label:<42} mean AuROC {s['mean_auroc']:5.1f}  max |rho(U, L1)| "
              f"{s['max_abs_rho_norm']:.2f}  mean rho(U, |t-s|^2) "
              f"{s['mean_rho_teacher_distance']:+.2f}  mean R@1 {s['mean_recall@1']:5.1f}",
              flush=True)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
