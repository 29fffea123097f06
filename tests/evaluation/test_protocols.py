"""Protocols and summaries against plain per-pair / per-query brute-force loops."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from ualpr.data.build import build_cross_run_set
from ualpr.data.sets import InSessionSet, Submap, insession_database_sizes
from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import UalprError
from ualpr.evaluation.protocols import (
    ProtocolOptions,
    evaluate_cross_run,
    evaluate_insession,
    summarize,
)


def place_descriptors(xy: np.ndarray, members: int, dim: int, noise: float,
                      rng: np.random.Generator) -> np.ndarray:
    """Descriptors that mostly agree for nearby places: a random code per 15 m cell, plus noise."""
    cells = np.floor(xy / 15.0).astype(np.int64)
    out = np.empty((members, len(xy), dim), np.float32)
    for i, (a, b) in enumerate(cells):
        code = np.random.default_rng(abs(hash((int(a), int(b)))) % 2**32).normal(size=dim)
        out[:, i] = code + noise * rng.normal(size=(members, dim))
    return out


def numpy_matcher(query: Embeddings, database: Embeddings, k: int) -> Matches:
    """Float64 brute force: mean member cosine, ties by lower index; U = -top-1 similarity."""
    q = query.mean.double().numpy()
    d = database.mean.double().numpy()
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    sims = np.einsum("mql,mdl->qd", q, d) / q.shape[0]
    k = min(k, sims.shape[1])
    order = np.argsort(-sims, axis=1, kind="stable")[:, :k]
    scores = np.take_along_axis(sims, order, axis=1)
    u = torch.from_numpy(-scores[:, 0])
    return Matches(torch.from_numpy(order), torch.from_numpy(scores), u, u.clone())


def make_cross_run(seed: int = 0, sizes=(40, 160, 250, 60), members: int = 3):
    rng = np.random.default_rng(seed)
    runs = []
    for r, size in enumerate(sizes):
        s = np.sort(rng.uniform(0, 600, size))  # position along a 600 m road loop
        xy = np.stack([s, 5 * np.sin(s / 50)], 1) + rng.normal(0, 3, (size, 2))
        runs.append([Submap(f"run{r}/{i:06d}.bin", float(n), float(e)) for i, (n, e) in
                     enumerate(xy)])
    # queries: every third entry; database: all
    s = build_cross_run_set("toy", Path("."), runs,
                            query_filter=lambda e: int(Path(e.path).stem) % 3 == 0)
    paths = s.paths()
    xy = {e.path: (e.northing, e.easting) for run in runs for e in run}
    desc = place_descriptors(np.array([xy[p] for p in paths]), members, 16, 1.2, rng)
    return s, paths, Embeddings(torch.from_numpy(desc))


def brute_cross_run(s, paths, emb, k=25):
    """Per pair: rows (m, n, i, correct, rank, U) and per-pair Recall@K / Recall@1%."""
    row = {p: j for j, p in enumerate(paths)}
    rows, pair_recall, pair_r1p = [], [], []
    for m in range(s.num_runs):
        db = [row[e.path] for e in s.database[m]]
        k1 = max(round(len(db) / 100), 1)
        for n in range(s.num_runs):
            if m == n:
                continue
            ranks, hits1p = [], []
            for i, e in enumerate(s.queries[n]):
                pos = set(s.positives[n][i][m].tolist())
                if not pos:
                    continue
                found = numpy_matcher(emb.select([row[e.path]]), emb.select(db), len(db))
                order = found.indices[0].numpy()
                rank = next((r for r, j in enumerate(order[: max(k, k1)]) if j in pos), -1)
                hits1p.append(any(j in pos for j in order[:k1]))
                ranks.append(rank)
                rows.append((m, n, i, order[0] in pos, rank, float(found.uncertainty[0])))
            if ranks:
                ranks = np.array(ranks)
                pair_recall.append([np.mean((ranks >= 0) & (ranks < kk)) for kk in range(1, 26)])
                pair_r1p.append(np.mean(hits1p))
    return rows, 100 * np.mean(pair_recall, axis=0), 100 * np.mean(pair_r1p)


@pytest.mark.parametrize("default_matcher", [False, True])
def test_cross_run_matches_brute_force(default_matcher):
    s, paths, emb = make_cross_run()
    table = evaluate_cross_run(s, emb, paths, None if default_matcher else numpy_matcher)
    rows, recall, r1p = brute_cross_run(s, paths, emb)
    assert len(table) == len(rows)
    got = sorted(zip(table.db_run.tolist(), table.query_run.tolist(),
                     table.query_index.tolist(), table.correct.tolist(),
                     table.first_correct_rank.tolist(), strict=True))
    assert got == sorted(r[:5] for r in rows)
    assert 0.2 < table.correct.mean() < 0.95  # a test that can tell right from wrong
    want_u = {r[:3]: r[5] for r in rows}
    keys = zip(table.db_run.tolist(), table.query_run.tolist(), table.query_index.tolist(),
               strict=True)
    np.testing.assert_allclose(table.uncertainty, [want_u[key] for key in keys], atol=1e-5)
    np.testing.assert_array_equal(table.uncertainty, table.uncertainty_similarity)
    summary = summarize(table)
    assert summary["num_pairs"] == 12 and summary["num_queries"] == len(rows)
    assert summary["num_distinct_queries"] == len({(r[1], r[2]) for r in rows})
    for kk in range(1, 26):
        assert summary[f"recall@{kk}"] == pytest.approx(recall[kk - 1])
    assert summary["recall@1%"] == pytest.approx(r1p)
    correct = np.array([r[3] for r in rows])
    u = np.array([r[5] for r in rows])
    assert summary["auroc"] == pytest.approx(100 * roc_auc_score(correct, -u), abs=1e-3)
    assert summary["auroc_similarity"] == summary["auroc"]
    assert summary["num_no_match"] == 0
    assert summary["num_incorrect_match"] == int((~correct).sum())
    assert set(table.error_type.tolist()) == {"correct", "incorrect_match"}


def test_cross_run_pairs_weighted_equally_not_pooled():
    s, paths, emb = make_cross_run(seed=2)
    table = evaluate_cross_run(s, emb, paths, numpy_matcher)
    pooled = 100 * table.correct.mean()
    summary = summarize(table)
    per_pair = [table.correct[(table.db_run == m) & (table.query_run == n)].mean()
                for m, n in {(int(a), int(b)) for a, b in zip(table.db_run, table.query_run,
                                                              strict=True)}]
    assert summary["recall@1"] == pytest.approx(100 * np.mean(per_pair))
    assert summary["recall@1"] != pytest.approx(pooled)


def test_cross_run_table_fields():
    s, paths, emb = make_cross_run(seed=4)
    table = evaluate_cross_run(s, emb, paths, numpy_matcher)
    for r in range(len(table)):
        m, n, i = int(table.db_run[r]), int(table.query_run[r]), int(table.query_index[r])
        q, top = s.queries[n][i], s.database[m][int(table.top1_index[r])]
        assert table.query_path[r] == q.path and table.top1_path[r] == top.path
        assert table.num_database[r] == len(s.database[m])
        assert table.top1_distance_m[r] == pytest.approx(
            np.hypot(q.northing - top.northing, q.easting - top.easting))
        assert table.correct[r] == (int(table.top1_index[r]) in set(s.positives[n][i][m]))


def test_cross_run_positive_radius_recomputed():
    s, paths, emb = make_cross_run(seed=5)
    same = ProtocolOptions(positive_m=25.0).run(s, emb, paths, numpy_matcher)
    base = evaluate_cross_run(s, emb, paths, numpy_matcher)
    np.testing.assert_array_equal(same.correct, base.correct)
    strict = ProtocolOptions(positive_m=5.0).run(s, emb, paths, numpy_matcher)
    assert len(strict) < len(base)
    assert summarize(strict)["recall@1"] < summarize(base)["recall@1"]


def test_cross_run_missing_embedding_is_a_user_error():
    s, paths, emb = make_cross_run(seed=1)
    with pytest.raises(UalprError, match="paths but"):
        evaluate_cross_run(s, emb, paths[:-1], numpy_matcher)
    renamed = paths[:-1] + ["elsewhere.bin"]
    with pytest.raises(UalprError, match="1 of .* have no embedding"):
        evaluate_cross_run(s, emb, renamed, numpy_matcher)


# --------------------------------------------------------------------------- in-session
def make_insession(seed: int = 0, n: int = 220, members: int = 2, dt: float = 2.0):
    """A run that drives a 400 m loop twice, then leaves: revisits, near misses, no-matches."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt + rng.uniform(0, 0.5, n)
    s = np.arange(n) * 4.0
    loop = s < 800
    ang = s / 400 * 2 * np.pi
    xy = np.where(loop[:, None], np.stack([60 * np.cos(ang), 60 * np.sin(ang)], 1),
                  np.stack([60 + (s - 800), np.zeros(n)], 1)) + rng.normal(0, 2, (n, 2))
    scans = [Submap(f"S/{i:05d}.npy", float(a), float(b), float(ti))
             for i, ((a, b), ti) in enumerate(zip(xy, t, strict=True))]
    desc = place_descriptors(xy, members, 16, 1.0, rng)
    # make recent scans look alike, so the block's top-1 is often too recent (the redo path)
    desc += 0.8 * np.cumsum(rng.normal(size=(1, n, 16)), axis=1).astype(np.float32) / 6
    perm = rng.permutation(n)  # the set's scans need not be in time order
    set_ = InSessionSet("S", Path("."), [scans[i] for i in perm])
    return set_, [scans[i].path for i in range(n)], Embeddings(torch.from_numpy(desc))


def brute_insession(s, paths, emb, exclude_s=90.0, revisit_m=10.0, boundary="paper", k=25):
    row = {p: j for j, p in enumerate(paths)}
    scans = sorted(range(len(s.scans)), key=lambda i: s.scans[i].timestamp)
    out = []
    for qi in scans:
        q = s.scans[qi]
        db = [j for j in scans if q.timestamp - s.scans[j].timestamp > exclude_s]
        if not db:
            continue
        if boundary == "released":
            db = scans[: len(db) + 1]
        found = numpy_matcher(emb.select([row[q.path]]), emb.select([row[s.scans[j].path]
                                                                      for j in db]), len(db))
        order = [db[j] for j in found.indices[0].tolist()]
        close = [np.hypot(q.northing - s.scans[j].northing, q.easting - s.scans[j].easting)
                 <= revisit_m for j in order]
        k_max = max(k, max(round(len(db) / 100), 1))
        rank = next((r for r, c in enumerate(close[:k_max]) if c), -1)
        out.append(dict(index=qi, top1=order[0], correct=close[0], revisit=any(close),
                        rank=rank, num_db=len(db), u=float(found.uncertainty[0])))
    return out


class CountingMatcher:
    def __init__(self):
        self.calls = 0

    def __call__(self, q, d, k):
        self.calls += 1
        return numpy_matcher(q, d, k)


@pytest.mark.parametrize("boundary", ["paper", "released"])
@pytest.mark.parametrize("block", [1, 5, 32])
def test_insession_matches_brute_force(boundary, block):
    s, paths, emb = make_insession()
    matcher = CountingMatcher()
    table = evaluate_insession(s, emb, paths, matcher, boundary=boundary, block=block)
    want = brute_insession(s, paths, emb, boundary=boundary)
    assert len(table) == len(want)
    assert table.query_index.tolist() == [w["index"] for w in want]
    assert table.top1_index.tolist() == [w["top1"] for w in want]
    assert table.correct.tolist() == [w["correct"] for w in want]
    assert table.has_true_match.tolist() == [w["revisit"] for w in want]
    assert table.first_correct_rank.tolist() == [w["rank"] for w in want]
    assert table.num_database.tolist() == [w["num_db"] for w in want]
    np.testing.assert_allclose(table.uncertainty, [w["u"] for w in want], atol=1e-6)
    assert (table.query_run == -1).all()
    if block > 1:
        assert matcher.calls > -(-len(want) // block)  # some queries were matched again
    revisits = table.has_true_match
    assert 0 < revisits.sum() < len(table)
    assert (table.error_type[~revisits] == "no_match").all()
    summary = summarize(table)
    assert summary["num_pairs"] == 1
    assert summary["recall@1"] == pytest.approx(100 * table.correct[revisits].mean())
    assert summary["num_no_match"] == int((~revisits).sum())
    assert summary["auroc"] == pytest.approx(
        100 * roc_auc_score(table.correct, -table.uncertainty), abs=1e-6)


def test_insession_boundary_sizes_match_released_tt():
    t = 1566535000.0 + 20.0 * np.arange(12)
    assert insession_database_sizes(t, 90, "paper").tolist() == [0] * 5 + list(range(1, 8))
    assert insession_database_sizes(t, 90, "released").tolist() == [0] * 5 + list(range(2, 9))
    with pytest.raises(ValueError, match="boundary"):
        insession_database_sizes(t, 90, "both")


def test_insession_native_uncertainty_passes_through():
    s, paths, emb = make_insession(seed=3, n=120)

    def own(q, d, k):
        found = numpy_matcher(q, d, k)
        native = torch.linalg.vector_norm(q.mean, dim=(0, 2)).double()
        return Matches(found.indices, found.scores, native, found.similarity_uncertainty)

    table = ProtocolOptions().run(s, emb, paths, own)
    norms = torch.linalg.vector_norm(emb.mean, dim=(0, 2)).double().numpy()
    row = {p: j for j, p in enumerate(paths)}
    np.testing.assert_allclose(table.uncertainty, norms[[row[p] for p in table.query_path]],
                               rtol=1e-5)
    assert not np.allclose(table.uncertainty, table.uncertainty_similarity)
    summary = summarize(table)
    assert summary["auroc"] != summary["auroc_similarity"]
    assert "auer_released_similarity" in summary and "fpr@95tpr" in summary


def test_insession_without_queries_is_empty():
    s, paths, emb = make_insession(n=20, dt=1.0)  # 20 s long: nothing is 90 s old
    table = evaluate_insession(s, emb, paths, numpy_matcher)
    assert len(table) == 0


def test_fast_all_runs_path_equals_per_pair_matcher():
    from ualpr.evaluation.retrieval import mean_cosine_match

    s, paths, emb = make_cross_run(seed=6)
    base = evaluate_cross_run(s, emb, paths, mean_cosine_match)
    r = int(np.flatnonzero((base.db_run == 2) & (base.top1_index > 0))[0])
    j = int(base.top1_index[r])
    # an exact tie: the entry before this top-1 gets the same descriptors
    row = {p: i for i, p in enumerate(paths)}
    mean = emb.mean.clone()
    mean[:, row[s.database[2][j - 1].path]] = mean[:, row[s.database[2][j].path]]
    emb = Embeddings(mean)
    fast = evaluate_cross_run(s, emb, paths, mean_cosine_match)
    slow = evaluate_cross_run(s, emb, paths, lambda q, d, k: mean_cosine_match(q, d, k))
    for name in ("db_run", "query_run", "query_index", "top1_index", "correct",
                 "first_correct_rank"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    np.testing.assert_allclose(fast.uncertainty, slow.uncertainty, atol=1e-6)
    assert fast.top1_index[r] == j - 1  # ties go to the lower index


def test_fast_path_chunking_is_invisible():
    from ualpr.evaluation.protocols import _AllRunsCosine

    s, paths, emb = make_cross_run(seed=7)
    row = {p: i for i, p in enumerate(paths)}
    db_rows = [torch.tensor([row[e.path] for e in run]) for run in s.database]
    q_rows = torch.tensor([row[e.path] for e in s.queries[1]])
    whole = _AllRunsCosine(emb, db_rows, 25).topk(q_rows)
    tiny = _AllRunsCosine(emb, db_rows, 25, max_block=1).topk(q_rows)
    np.testing.assert_array_equal(whole[0], tiny[0])
    np.testing.assert_allclose(whole[1], tiny[1], atol=1e-6)


def test_insession_heading_changes_and_direction_split_match_brute_force():
    """Each revisit's heading change is the smallest to any database scan within the radius
    (reverse: no earlier visit was driven within 90 degrees of its heading), and the summary's
    same-direction / reverse R@1 and AuROC are those of the revisits in each group."""
    s, paths, emb = make_insession()
    rng = np.random.default_rng(5)
    # headings along the loop, with noise; on the second lap every other stretch of ten scans
    # is driven the other way round
    index = {e.path: i for i, e in enumerate(sorted(s.scans, key=lambda e: e.timestamp))}
    yaw = {}
    for e in s.scans:
        i = index[e.path]
        turned = i >= 100 and (i // 10) % 2
        yaw[e.path] = (np.arctan2(e.easting, e.northing) + np.pi / 2 + np.pi * turned
                       + rng.normal(0, 0.3))
    s = InSessionSet(s.name, s.root, [Submap(e.path, e.northing, e.easting, e.timestamp,
                                             float(yaw[e.path])) for e in s.scans])
    table = evaluate_insession(s, emb, paths, numpy_matcher)
    by_path = {e.path: e for e in s.scans}
    want = []
    for path, revisit in zip(table.query_path, table.has_true_match, strict=True):
        q = by_path[path]
        db = [e for e in s.scans if q.timestamp - e.timestamp > 90.0]
        near = [(np.hypot(q.northing - e.northing, q.easting - e.easting), e) for e in db]
        near = [(d, e) for d, e in near if d <= 10.0]
        if not revisit:
            assert not near
            want.append(np.nan)
            continue
        diffs = [abs((q.yaw - e.yaw + np.pi) % (2 * np.pi) - np.pi) for _, e in near]
        want.append(np.degrees(min(diffs)))
    np.testing.assert_allclose(table.heading_change_deg, want, atol=1e-9)
    summary = summarize(table)
    h = table.heading_change_deg
    for name, rows in (("same_direction", h <= 90), ("reverse", h > 90)):
        assert summary[f"num_{name}"] == rows.sum() > 5
        assert summary[f"recall@1_{name}"] == pytest.approx(100 * table.correct[rows].mean())
        assert summary[f"auroc_{name}"] == pytest.approx(
            100 * roc_auc_score(table.correct[rows], -table.uncertainty[rows]), abs=1e-6)
        assert summary[f"auroc_{name}_similarity"] == pytest.approx(
            100 * roc_auc_score(table.correct[rows], -table.uncertainty_similarity[rows]),
            abs=1e-6)


def test_no_headings_no_direction_split():
    s, paths, emb = make_insession()
    table = evaluate_insession(s, emb, paths, numpy_matcher)
    assert np.isnan(table.heading_change_deg).all()
    assert not any("reverse" in key for key in summarize(table))


def test_answers_found_elsewhere_give_the_protocols_own_table():
    """A loop closure that ranks its candidates itself (geometric verification) hands its
    answers to `insession_answers_table`: fed the protocol's own answers, it rebuilds the
    protocol's table exactly; an answer inside the exclusion window is refused."""
    from ualpr.evaluation.protocols import insession_answers_table

    s, paths, emb = make_insession()
    table = evaluate_insession(s, emb, paths, numpy_matcher, block=1)
    index = {e.path: i for i, e in enumerate(s.scans)}
    top = np.full((len(s.scans), 1), -1, np.int64)
    unc, unc_sim = np.zeros(len(s.scans)), np.zeros(len(s.scans))
    for row in range(len(table)):
        i = index[str(table.query_path[row])]
        top[i, 0] = index[str(table.top1_path[row])]
        unc[i], unc_sim[i] = table.uncertainty[row], table.uncertainty_similarity[row]
    l1 = {p: v for p, v in zip(table.query_path, table.query_descriptor_l1, strict=True)}
    again = insession_answers_table(s, top, unc, unc_sim,
                                    descriptor_l1=np.array([l1.get(e.path, np.nan)
                                                            for e in s.scans]))
    for name in ("query_path", "top1_path", "correct", "has_true_match", "uncertainty",
                 "uncertainty_similarity", "num_database", "query_time_s", "top1_distance_m",
                 "query_descriptor_l1"):
        np.testing.assert_array_equal(getattr(again, name), getattr(table, name), err_msg=name)
    assert summarize(again)["recall@1"] == summarize(table)["recall@1"]
    first_query = index[str(table.query_path[0])]
    leak = top.copy()
    leak[first_query, 0] = first_query  # a scan cannot be its own closure
    with pytest.raises(UalprError, match="exclusion window"):
        insession_answers_table(s, leak, unc, unc_sim)
