"""Tests that fail on bugs that matter and that earlier tests let through, each against an
independent computation: a swapped native / similarity uncertainty in the summary, Recall@1%
with K above 25, FPR@95%TPR where the TPR lands exactly on 0.95, and the released AuER when
errors sit among the most certain queries (its 0th percentile)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from ualpr.cli import main
from ualpr.data.sets import CrossRunSet, Submap
from ualpr.embeddings import Embeddings
from ualpr.evaluation.metrics import auer, fpr_at_95tpr
from ualpr.evaluation.protocols import evaluate_cross_run, summarize


def test_metrics_json_scores_the_native_uncertainty_not_the_similarity(pnv_dataset, tmp_path):
    """A descriptor file with a variance: the native U is the query's mean variance (STUN's),
    chosen here to be far from the similarity; metrics.json must score that U."""
    ds = pnv_dataset
    paths = ds.set.paths()
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(len(paths), 8)).astype(np.float32)
    variance = rng.random((len(paths), 8)).astype(np.float32)
    np.savez(tmp_path / "d.npz", paths=np.array(paths), descriptors=desc, variance=variance)
    out = tmp_path / "out"
    assert main(["evaluate", "--database-pickle", str(ds.database_pickle), "--query-pickle",
                 str(ds.query_pickle), "--descriptors", str(tmp_path / "d.npz"), "--method",
                 "stun", "--out", str(out), "--bootstrap", "0"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    # independent: brute-force top-1 by cosine per (database run, query run, query)
    row = {p: i for i, p in enumerate(paths)}
    unit = desc / np.linalg.norm(desc, axis=1, keepdims=True)
    correct, native, similarity = [], [], []
    s = ds.set
    for n, run in enumerate(s.queries):
        for i, q in enumerate(run):
            for m in range(s.num_runs):
                positives = s.positives[n][i].get(m, np.zeros(0, int))
                if m == n or len(positives) == 0:
                    continue
                db = [row[e.path] for e in s.database[m]]
                cos = unit[db] @ unit[row[q.path]]
                correct.append(int(np.argmax(cos)) in set(positives.tolist()))
                native.append(variance[row[q.path]].mean())
                similarity.append(-cos.max())
    correct = np.array(correct)
    assert 0 < correct.sum() < len(correct)
    want_native = 100 * roc_auc_score(correct, -np.array(native))
    want_similarity = 100 * roc_auc_score(correct, -np.array(similarity))
    assert abs(want_native - want_similarity) > 5  # the test can tell them apart
    assert metrics["auroc"] == pytest.approx(want_native, abs=1e-6)
    assert metrics["auroc_similarity"] == pytest.approx(want_similarity, abs=1e-4)


def test_recall_at_one_percent_retrieves_beyond_25_and_rounds_half_to_even():
    """A database of 2,650 entries: Recall@1% uses K = round(26.5) = 26 (half to even), so a
    first correct match at 0-based rank 25 counts and one at rank 26 does not."""
    size = 2650
    database = [Submap(f"db/{j}.bin", 100.0 * j, 0.0) for j in range(size)]
    first_correct = [25, 26, 0, 30]  # the one positive of each query is database entry r
    queries = [Submap(f"q/{i}.bin", 100.0 * r, 3.0) for i, r in enumerate(first_correct)]
    far = [Submap("db1/0.bin", -1e6, 0.0)]
    positives = [[], [{0: np.array([r])} for r in first_correct]]
    s = CrossRunSet("big", Path("."), [database, far], [[], queries], [[], positives[1]])
    paths = s.paths()
    # database entry j at angle j * 1e-4 from the queries' common descriptor: rank = j
    angle = {f"db/{j}.bin": j * 1e-4 for j in range(size)} | {"db1/0.bin": 3.0}
    angle |= {q.path: 0.0 for q in queries}
    theta = torch.tensor([angle[p] for p in paths], dtype=torch.float64)
    emb = Embeddings(torch.stack([torch.cos(theta), torch.sin(theta)], dim=1).float())
    table = evaluate_cross_run(s, emb, paths)
    # 26 entries retrieved (Recall@1%'s K): ranks 26 and 30 are beyond them
    assert table.first_correct_rank.tolist() == [25, -1, 0, -1]
    summary = summarize(table)
    assert summary["recall@25"] == pytest.approx(25.0)  # rank 0 only
    assert summary["recall@1%"] == pytest.approx(50.0)  # ranks 0 and 25 (K = 26, not 27)


def test_fpr_at_95tpr_when_the_tpr_lands_exactly_on_095():
    # 20 correct, 10 errors; after the 19 most certain (all correct) TPR = 19/20 = 0.95 exactly:
    # accepted there, no error is accepted yet
    correct = np.array([1] * 19 + [0] + [1] + [0] * 9, bool)
    u = np.arange(30, dtype=float)
    assert fpr_at_95tpr(correct, u) == 0.0
    # one step later the TPR passes 0.95 only after an error: FPR 1/10
    correct = np.array([1] * 18 + [0] + [1, 1] + [0] * 9, bool)
    assert fpr_at_95tpr(correct, u) == pytest.approx(10.0)


def _released_auer_loop(correct: np.ndarray, u: np.ndarray) -> float:
    """The released code's AuER written out: thresholds at the percentiles 100, 99, ..., 0."""
    rejection, error = [], []
    for q in range(100, -1, -1):
        kept = u <= np.percentile(u, q)
        error.append(float((~correct[kept]).mean()))
        rejection.append(1.0 - float(kept.mean()))
    return 100.0 * float(sum((r1 - r0) * (e1 + e0) / 2 for r0, r1, e0, e1 in
                             zip(rejection, rejection[1:], error, error[1:])))


def test_released_auer_when_errors_are_the_most_certain_queries():
    u = np.array([0.0, 1.0, 2.0, 3.0])
    correct = np.array([0, 1, 1, 1], bool)  # the most certain query is wrong
    # hand: kept 4 / 3 / 2 / 1 at rejection 0 / .25 / .5 / .75 with error 1/4, 1/3, 1/2, 1:
    # trapezoids .25 (1/4 + 1/3) / 2 + .25 (1/3 + 1/2) / 2 ... of the 101 percentile points
    hand = 100 * (0.25 * (0.25 + 1 / 3) / 2 + 0.25 * (1 / 3 + 0.5) / 2 + 0.25 * (0.5 + 1) / 2)
    assert auer(correct, u, variant="released") == pytest.approx(hand, abs=1e-9)
    rng = np.random.default_rng(4)
    n = 301  # the 1st percentile keeps 4 queries, the 0th only the most certain
    u = rng.normal(size=n)
    correct = rng.random(n) < 0.8
    order = np.argsort(u)
    correct[order[:3]] = False  # errors among the most certain
    assert auer(correct, u, variant="released") == pytest.approx(
        _released_auer_loop(correct, u), abs=1e-9)
