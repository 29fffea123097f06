"""Which evidence makes `standard+learned` work: refit its error model without each feature
group (or with one more), on each evidence source alone, and with another estimator, then score
every variant on the benchmark's test sets.

    python benchmarks/ablate_learned.py OUT [--write docs/results/learned_ablation.json]

OUT is a finished benchmark folder whose config trained `standard+learned` (the demo). Nothing
is trained or embedded again: the training evidence is the run's `evidence.npz`, the test sets'
descriptors come from OUT/cache, and the test evidence from the same code the method runs
(`ualpr.methods.learned.EvidenceRecorder` through the set's protocol). The first variant is the
shipped model, so its numbers must equal the benchmark's own (checked). Figures are native
AuROC and AuER (%), and the ECE (15 equal-mass bins) of 1 - P(wrong), per test set and averaged
over the novel ones.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ualpr.evaluation import metrics
from ualpr.evaluation.protocols import ProtocolOptions
from ualpr.methods.error_model import fit_error_model
from ualpr.methods.evidence import FEATURE_GROUPS, FEATURES
from ualpr.methods.learned import EvidenceRecorder, LearnedError, read_evidence

METHOD = "standard+learned"
C = 0.01  # the shipped inverse regularisation strength (LearnedTrainOptions.c)


def test_evidence(method: LearnedError, out: Path, sets: list) -> dict[str, tuple]:
    """Per test set: evidence rows, correct, has_true_match, the shipped model's U."""
    found = {}
    for s in sets:
        paths = s.paths()
        emb = method.embed_paths(s.root, paths, cache_dir=out / "cache")
        recorder = EvidenceRecorder(method)
        table = ProtocolOptions().run(s, emb, paths, recorder, exact_database=True)
        rows = recorder.table_rows(table.uncertainty)
        found[s.name] = (rows, table.correct, method.model.p_error(rows, FEATURES))
    return found


def _hgb(x: np.ndarray, wrong: np.ndarray):
    """Gradient boosting with isotonic calibration (cross-validated), for comparison."""
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.ensemble import HistGradientBoostingClassifier

    model = CalibratedClassifierCV(HistGradientBoostingClassifier(max_iter=200, random_state=0),
                                   method="isotonic", cv=5)
    model.fit(x, wrong)
    return lambda rows: model.predict_proba(rows)[:, 1]


def variants(evidence: dict, shipped: tuple[str, ...]) -> list[tuple[str, object]]:
    """(name, predictor rows -> P(wrong)) for every variant, the shipped model first."""
    x, wrong, source = evidence["evidence"], evidence["wrong"], evidence["source"]
    names = [str(f) for f in evidence["features"]]
    if names != list(FEATURES):
        raise SystemExit(f"evidence.npz has features {names}; this ualpr computes {FEATURES}")

    def logistic(features, rows=slice(None)):
        model = fit_error_model(x[rows], wrong[rows], FEATURES, features, c=C)
        return lambda r: model.p_error(r, FEATURES)

    out = [(f"shipped: {', '.join(shipped)}", logistic(shipped))]
    for group, cols in FEATURE_GROUPS.items():
        if not set(cols) & set(shipped):
            out.append((f"shipped + {group}", logistic([*shipped, *cols])))
    for group, cols in FEATURE_GROUPS.items():
        if set(cols) & set(shipped) and set(shipped) - set(cols):
            out.append((f"shipped without {group}", logistic([f for f in shipped
                                                              if f not in cols])))
    out.append(("every feature", logistic(FEATURES)))
    folds = np.char.startswith(source.astype(str), "fold_")
    if folds.any() and (~folds).any():
        out.append(("shipped, spatial folds only", logistic(shipped, folds)))
        out.append(("shipped, in-session drive only", logistic(shipped, ~folds)))
    cols = [FEATURES.index(f) for f in shipped]
    boosted = _hgb(x[:, cols], wrong)
    out.append(("shipped features, gradient boosting + isotonic",
                lambda r: boosted(r[:, cols])))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="a finished benchmark folder (the demo's)")
    parser.add_argument("--write", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    from ualpr.data.sets import find_evaluation_sets

    results = json.loads((args.out / "results.json").read_text())
    train = next(iter(results["cells"]))
    cells = results["cells"][train][METHOD]
    run = args.out / "runs" / train / METHOD
    method = LearnedError.from_runs([run])
    sets = find_evaluation_sets(args.out / "data", list(cells))
    novel = [s for s in cells if cells[s]["novel"]]
    test = test_evidence(method, args.out, sets)
    for name, (_, correct, u) in test.items():  # the shipped model reproduces the benchmark
        if abs(metrics.auroc(correct, u) - cells[name]["auroc"]) > 1e-6:
            raise SystemExit(f"{name}: AuROC {metrics.auroc(correct, u)} differs from the "
                             f"benchmark's {cells[name]['auroc']}")
    rows = []
    for name, predict in variants(read_evidence(run), method.model.features):
        per_set = {}
        for s, (x, correct, _) in test.items():
            p = np.clip(predict(x), 0.0, 1.0)
            per_set[s] = {"auroc": metrics.auroc(correct, p), "auer": metrics.auer(correct, p),
                          "ece": metrics.expected_calibration_error(correct, 1.0 - p)}
        mean = {k: float(np.mean([per_set[s][k] for s in novel])) for k in ("auroc", "auer",
                                                                             "ece")}
        rows.append({"variant": name, "novel": mean, "sets": per_set})
        print(f"{name:40s} novel AuROC {mean['auroc']:5.1f}  AuER {mean['auer']:5.1f}  "
              f"ECE {mean['ece']:5.1f}", flush=True)
    doc = {"benchmark": results.get("benchmark"), "code": results.get("code"),
           "machine": results.get("machine"), "train": train, "novel_sets": novel,
           "variants": rows}
    if args.write:
        args.write.write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
