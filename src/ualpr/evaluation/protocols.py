"""The two evaluation protocols (REFERENCE.md, "Evaluation protocols"), producing `QueryTable`s.

Cross-run (Oxford, NUS): every ordered pair (database run m, query run n), m != n; each query of run
n with a positive in run m is matched against all of run m. In-session (MulRan): one run in time
order, each query against the scans more than `exclude_s` older. Both go through a matcher
`matcher(query: Embeddings, database: Embeddings, k) -> Matches` (by default mean member cosine),
so any method's own ranking and uncertainty are evaluated the same way. `summarize` turns a table
into the numbers of metrics.json.

Database embeddings reach the matcher with their positions and the protocol's place radius
(`Embeddings.positions`, `place_radius_m`), for scores computed from where the retrieved places
are; queries never carry positions. Unless a matcher's answer depends on the query and its
top-1 alone (`Method.block_safe`), the caller says `exact_database=True`, and the in-session
protocol matches each query against exactly its own database.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from ualpr.data.sets import (
    PAPER_POSITIVE_M,
    PAPER_REVISIT_M,
    Boundary,
    CrossRunSet,
    InSessionSet,
    heading_changes,
    insession_database_sizes,
    revisits,
)
from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import UalprError
from ualpr.evaluation import metrics
from ualpr.evaluation.retrieval import stable_topk, unit_rows
from ualpr.evaluation.table import QueryTable, error_types

Matcher = Callable[[Embeddings, Embeddings, int], Matches]
RECALL_KS = tuple(range(1, 26))


def _default_matcher() -> Matcher:
    from ualpr.evaluation.retrieval import mean_cosine_match

    return mean_cosine_match


def _k_max(num_database: int, k: int) -> int:
    """How many entries to retrieve: enough for Recall@k and Recall@1%, at most the database."""
    return min(max(k, metrics.recall_at_one_percent_k(num_database)), num_database)


def _row_index(embeddings: Embeddings, paths: list[str]) -> dict[str, int]:
    if len(paths) != len(embeddings):
        raise UalprError(f"{len(paths)} paths but {len(embeddings)} embeddings")
    index = {p: i for i, p in enumerate(paths)}
    if len(index) != len(paths):
        raise UalprError("the embeddings' paths are not unique")
    return index


def _rows_for(index: dict[str, int], wanted: list[str], what: str) -> torch.Tensor:
    missing = [p for p in wanted if p not in index]
    if missing:
        raise UalprError(
            f"{len(missing)} of {len(wanted)} {what} paths have no embedding, e.g. {missing[0]!r}"
        )
    return torch.tensor([index[p] for p in wanted], dtype=torch.long)


def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def descriptor_l1(embeddings: Embeddings) -> np.ndarray:
    """Per cloud, the L1 norm of its member-mean descriptor (the per-query table keeps it, so
    that an uncertainty that is merely a function of the norm can be found)."""
    return _numpy(embeddings.mean.double().mean(dim=0).abs().sum(dim=-1))


def _first_true(hit: np.ndarray) -> np.ndarray:
    """Per row, the index of the first True column, -1 if none."""
    if hit.shape[1] == 0:
        return np.full(hit.shape[0], -1, np.int64)
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(axis=1), first, -1).astype(np.int64)


# --------------------------------------------------------------------------- cross-run
def with_positives(s: CrossRunSet, radius: float) -> CrossRunSet:
    """The same set with every query's positives recomputed within `radius` metres."""
    trees = [cKDTree(np.array([[e.northing, e.easting] for e in db])) for db in s.database]
    positives = []
    for n, run in enumerate(s.queries):
        xy = np.array([[e.northing, e.easting] for e in run]).reshape(-1, 2)
        hits = {m: tree.query_ball_point(xy, r=radius) if len(xy) else []
                for m, tree in enumerate(trees) if m != n}
        positives.append([{m: np.sort(np.asarray(h[i], np.int64)) for m, h in hits.items()}
                          for i in range(len(run))])
    return CrossRunSet(s.name, s.root, s.database, s.queries, positives, radius)


def _is_default(matcher: Matcher | None) -> bool:
    if matcher is None:
        return True
    from ualpr.evaluation.retrieval import mean_cosine_match

    return matcher is mean_cosine_match


class _AllRunsCosine:
    """Mean-cosine top-k of a query run against every database run with one matrix product.

    The default matcher, called per pair, would normalise and transpose each database run once
    per query run (22 times on Oxford). Here the unit member descriptors are laid out once as a
    padded (runs x longest run) database, so a query run costs one product and one stable top-k
    per (query, run) row, with exactly the scores and tie order of `mean_cosine_match`.
    """

    def __init__(self, embeddings: Embeddings, db_rows: list[torch.Tensor], k: int,
                 max_block: int = 1 << 24) -> None:
        mean = embeddings.mean
        if not torch.is_floating_point(mean):
            mean = mean.float()
        if not torch.isfinite(mean).all():
            raise ValueError("descriptors contain NaN or inf")
        members, n, length = mean.shape
        self.members = members
        # unit members side by side: a row product is the sum of member cosines
        self.unit = unit_rows(mean).permute(1, 0, 2).reshape(n, members * length)
        self.num_runs = len(db_rows)
        self.width = max(len(r) for r in db_rows)
        self.k = min(k, self.width)
        pad = torch.zeros(self.num_runs, self.width, self.unit.shape[1], dtype=self.unit.dtype)
        self.padding = torch.ones(self.num_runs, self.width, dtype=torch.bool)
        for m, rows in enumerate(db_rows):
            pad[m, : len(rows)] = self.unit[rows]
            self.padding[m, : len(rows)] = False
        self.db_t = pad.reshape(-1, self.unit.shape[1]).T.contiguous()
        self.chunk = max(1, max_block // (self.num_runs * self.width))

    def topk(self, query_rows: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Indices and scores (Nq, runs, k) into each database run, best first."""
        q = self.unit[query_rows]
        idx, val = [], []
        for begin in range(0, len(q), self.chunk):
            block = (q[begin : begin + self.chunk] @ self.db_t).view(-1, self.num_runs, self.width)
            if self.members > 1:
                block /= self.members
            block.masked_fill_(self.padding, float("-inf"))
            i, v = stable_topk(block.view(-1, self.width), self.k)
            idx.append(i.view(-1, self.num_runs, self.k))
            val.append(v.view(-1, self.num_runs, self.k))
        return _numpy(torch.cat(idx)).astype(np.int64), _numpy(torch.cat(val))


def evaluate_cross_run(
    s: CrossRunSet,
    embeddings: Embeddings,
    paths: list[str],
    matcher: Matcher | None = None,
    k: int = 25,
    place_radius_m: float | None = None,
) -> QueryTable:
    """The cross-run protocol: one table row per (query, database run) with a true match.

    `embeddings` hold one row per entry of `paths` (normally `s.paths()`). The top-1 is correct
    when it is among the query's positives; `first_correct_rank` is read from the top
    max(k, Recall@1% K) list. `place_radius_m` (None: the set's, else the paper's 25 m) goes
    to the matcher with the database positions.
    """
    if place_radius_m is None:
        place_radius_m = s.place_radius_m or PAPER_POSITIVE_M
    fast = _is_default(matcher)
    matcher = matcher or _default_matcher()
    index = _row_index(embeddings, paths)
    runs = range(s.num_runs)
    db_rows = [_rows_for(index, [e.path for e in s.database[m]], "database") for m in runs]
    q_rows = [_rows_for(index, [e.path for e in s.queries[n]], "query") for n in runs]
    db_xy = [np.array([[e.northing, e.easting] for e in run]).reshape(-1, 2) for run in s.database]
    db_paths = [np.array([e.path for e in run], dtype=str) for run in s.database]
    k_max = [_k_max(len(run), k) for run in s.database]
    l1 = descriptor_l1(embeddings)
    if fast:
        all_runs = _AllRunsCosine(embeddings, db_rows, max(k_max))
    else:
        db_emb = [embeddings.select(rows).with_positions(xy, place_radius_m)
                  for rows, xy in zip(db_rows, db_xy, strict=True)]
    cols: dict[str, list[np.ndarray]] = {}

    def add(**values: np.ndarray) -> None:
        for key, value in values.items():
            cols.setdefault(key, []).append(value)

    for n in runs:
        queries = s.queries[n]
        if not queries:
            continue
        q_xy = np.array([[e.northing, e.easting] for e in queries])
        q_paths = np.array([e.path for e in queries], dtype=str)
        q_times = np.array([e.timestamp for e in queries], np.float64)
        q_l1 = l1[_numpy(q_rows[n])]
        empty = np.zeros(0, np.int64)
        lists = {m: [s.positives[n][i].get(m, empty) for i in range(len(queries))]
                 for m in runs if m != n}
        if fast:
            top_all, score_all = all_runs.topk(q_rows[n])  # (Nq, R, K)
        for m, pos_lists in lists.items():
            counts = np.fromiter((len(p) for p in pos_lists), np.int64, len(pos_lists))
            evaluated = np.flatnonzero(counts > 0)
            if evaluated.size == 0:
                continue
            num_db = len(s.database[m])
            if fast:
                top = top_all[evaluated, m, : k_max[m]]
                unc = -score_all[evaluated, m, 0].astype(np.float64)
                unc_sim = unc.copy()
            else:
                found = matcher(embeddings.select(q_rows[n][torch.from_numpy(evaluated)]),
                                db_emb[m], k_max[m])
                top = _numpy(found.indices).astype(np.int64)
                unc = _numpy(found.uncertainty).astype(np.float64)
                unc_sim = _numpy(found.similarity_uncertainty).astype(np.float64)
            # positives of the evaluated queries as sorted keys row * num_db + index
            pos_keys = np.concatenate([r * num_db + pos_lists[i] for r, i in enumerate(evaluated)])
            pos_keys.sort()
            top_keys = np.arange(len(evaluated))[:, None] * num_db + top
            where = np.searchsorted(pos_keys, top_keys).clip(max=len(pos_keys) - 1)
            hit = pos_keys[where] == top_keys
            top1 = top[:, 0]
            rows = len(evaluated)
            add(
                db_run=np.full(rows, m), query_run=np.full(rows, n), query_index=evaluated,
                query_path=q_paths[evaluated], num_database=np.full(rows, num_db),
                top1_index=top1, top1_path=db_paths[m][top1],
                top1_distance_m=np.hypot(*(db_xy[m][top1] - q_xy[evaluated]).T),
                correct=hit[:, 0], has_true_match=np.ones(rows, bool),
                first_correct_rank=_first_true(hit), uncertainty=unc,
                uncertainty_similarity=unc_sim, query_time_s=q_times[evaluated],
                query_descriptor_l1=q_l1[evaluated],
            )
    return _table(s.name, "cross_run", cols)


def _table(name: str, protocol: str, cols: dict[str, list[np.ndarray]]) -> QueryTable:
    if not cols:
        return QueryTable.empty()
    data = {key: np.concatenate(parts) for key, parts in cols.items()}
    rows = len(data["correct"])
    data["set_name"] = np.full(rows, name)
    data["protocol"] = np.full(rows, protocol)
    data["error_type"] = error_types(data["correct"], data["has_true_match"])
    return QueryTable(**data)


# --------------------------------------------------------------------------- in-session
def evaluate_insession(
    s: InSessionSet,
    embeddings: Embeddings,
    paths: list[str],
    matcher: Matcher | None = None,
    exclude_s: float = 90.0,
    revisit_m: float | None = None,
    boundary: Boundary = "paper",
    k: int = 25,
    block: int = 32,
    exact_database: bool = False,
) -> QueryTable:
    """The in-session protocol: one row per query scan, in time order.

    The database of a query is a prefix of the time-sorted run, so queries are matched in blocks
    of up to `block` consecutive queries against the longest prefix of the block, retrieving
    enough extra entries to drop the too-recent ones exactly. Where a block's top-1 was such a
    too-recent scan, the query is matched again against its exact database, so the method's
    uncertainty always refers to the true top-1 (assuming it depends on the query and its top-1).
    With `exact_database` (a matcher whose uncertainty reads more than its top-1, such as the
    whole top-K or the second place) each query is matched against exactly its own database.
    """
    matcher = matcher or _default_matcher()
    if revisit_m is None:
        revisit_m = s.place_radius_m or PAPER_REVISIT_M
    if exact_database:
        block = 1
    index = _row_index(embeddings, paths)
    times = s.timestamps
    if not np.isfinite(times).all():
        raise UalprError(f"set {s.name!r}: every scan needs a timestamp for in-session evaluation")
    order = np.argsort(times, kind="stable")
    times, xy = times[order], s.positions[order]
    scan_paths = np.array(s.paths(), dtype=str)[order]
    emb = embeddings.select(_rows_for(index, scan_paths.tolist(), "scan"))
    db = emb.with_positions(xy, revisit_m)  # the same scans, as a database
    sizes = insession_database_sizes(times, exclude_s, boundary)
    queries = np.flatnonzero(sizes > 0)
    nq = len(queries)
    if nq == 0:
        return QueryTable.empty()
    c = sizes[queries]
    k_max = np.array([_k_max(int(n), k) for n in c], np.int64)
    width = int(k_max.max())
    top = np.full((nq, width), -1, np.int64)
    unc = np.zeros(nq)
    unc_sim = np.zeros(nq)
    redo = []
    start = 0
    while start < nq:
        end = min(start + block, nq)
        c_lo, c_hi = int(c[start]), int(c[end - 1])  # c is non-decreasing with time
        kk = min(c_hi, int(k_max[start:end].max()) + c_hi - c_lo)
        found = matcher(emb.select(torch.from_numpy(queries[start:end])),
                        db.select(torch.arange(c_hi)), kk)
        got = _numpy(found.indices).astype(np.int64)
        valid = got < c[start:end, None]
        # first valid entries per row, in rank order
        pick = np.argsort(~valid, axis=1, kind="stable")
        kept = np.take_along_axis(got, pick, axis=1)
        kept_valid = np.take_along_axis(valid, pick, axis=1)
        kept = np.where(kept_valid, kept, -1)[:, :width]
        top[start:end, : kept.shape[1]] = kept
        unc[start:end] = _numpy(found.uncertainty)
        unc_sim[start:end] = _numpy(found.similarity_uncertainty)
        redo.extend(start + np.flatnonzero(~valid[:, 0]))
        start = end
    redo_arr = np.array(redo, np.int64)
    for size in np.unique(c[redo_arr]) if len(redo_arr) else []:
        group = redo_arr[c[redo_arr] == size]
        found = matcher(emb.select(torch.from_numpy(queries[group])),
                        db.select(torch.arange(int(size))), int(k_max[group].max()))
        got = _numpy(found.indices).astype(np.int64)
        top[group] = -1
        top[group, : got.shape[1]] = got[:, :width]
        unc[group] = _numpy(found.uncertainty)
        unc_sim[group] = _numpy(found.similarity_uncertainty)
    # keep exactly k_max entries per query
    top[np.arange(width)[None, :] >= k_max[:, None]] = -1
    return _insession_table(s, order, sizes, queries, top, unc, unc_sim,
                            descriptor_l1(emb)[queries], revisit_m)


def _insession_table(s: InSessionSet, order: np.ndarray, sizes: np.ndarray,
                     queries: np.ndarray, top: np.ndarray, unc: np.ndarray,
                     unc_sim: np.ndarray, l1: np.ndarray, revisit_m: float) -> QueryTable:
    """The in-session rows of the `queries` (positions in the time-sorted scans `order`) given
    their answers: `top` (nq, K) time-sorted scan positions (-1: none), the native and the
    similarity-based uncertainty, and the query descriptors' L1 norms."""
    times, xy = s.timestamps[order], s.positions[order]
    scan_paths = np.array(s.paths(), dtype=str)[order]
    nq = len(queries)
    q_xy = xy[queries]
    delta = xy[top.clip(min=0)] - q_xy[:, None, :]
    dist = np.where(top >= 0, np.hypot(delta[..., 0], delta[..., 1]), np.inf)
    hit = dist <= revisit_m
    revisit = revisits(xy, sizes, revisit_m)[queries]
    top1 = top[:, 0]
    correct = hit[:, 0]
    cols = {
        "db_run": [np.zeros(nq, np.int64)], "query_run": [np.full(nq, -1)],
        "query_index": [order[queries]], "query_path": [scan_paths[queries]],
        "num_database": [sizes[queries]], "top1_index": [order[top1]],
        "top1_path": [scan_paths[top1]],
        "top1_distance_m": [dist[:, 0]], "correct": [correct], "has_true_match": [revisit],
        "first_correct_rank": [_first_true(hit)], "uncertainty": [unc],
        "uncertainty_similarity": [unc_sim], "query_time_s": [times[queries]],
        "query_descriptor_l1": [l1],
        "heading_change_deg": [heading_changes(xy, s.yaws[order], sizes, revisit_m)[queries]],
    }
    return _table(s.name, "insession", cols)


def insession_answers_table(
    s: InSessionSet, top: np.ndarray, uncertainty: np.ndarray,
    uncertainty_similarity: np.ndarray, *, exclude_s: float = 90.0,
    revisit_m: float | None = None, boundary: Boundary = "paper",
    descriptor_l1: np.ndarray | None = None,
) -> QueryTable:
    """The in-session table of answers found elsewhere (a loop closure that verified its
    candidates geometrically): per scan of `s`, in its own order, its ranked answers `top`
    (N, K) as indices into `s.scans` (-1: none) and its two uncertainties. The rows, metrics
    and intervals are then the protocol's own; an answer that is not in the scan's database
    (too recent) is an error, not a silent leak."""
    if revisit_m is None:
        revisit_m = s.place_radius_m or PAPER_REVISIT_M
    times = s.timestamps
    if not np.isfinite(times).all():
        raise UalprError(f"set {s.name!r}: every scan needs a timestamp for in-session evaluation")
    n = len(s.scans)
    top = np.asarray(top, np.int64).reshape(n, -1)
    order = np.argsort(times, kind="stable")
    position = np.empty(n, np.int64)
    position[order] = np.arange(n)
    sizes = insession_database_sizes(times[order], exclude_s, boundary)
    queries = np.flatnonzero(sizes > 0)
    if len(queries) == 0:
        return QueryTable.empty()
    ranked = np.where(top >= 0, position[top.clip(min=0)], -1)[order][queries]
    if (ranked[:, 0] < 0).any():
        raise UalprError(f"set {s.name!r}: a query with a database has no answer")
    if (ranked >= sizes[queries, None]).any():
        raise UalprError(f"set {s.name!r}: an answer lies inside its query's exclusion "
                         f"window of {exclude_s:g} s")
    l1 = (np.full(len(queries), np.nan) if descriptor_l1 is None
          else np.asarray(descriptor_l1, np.float64)[order][queries])
    return _insession_table(s, order, sizes, queries, ranked,
                            np.asarray(uncertainty, np.float64)[order][queries],
                            np.asarray(uncertainty_similarity, np.float64)[order][queries],
                            l1, revisit_m)


# --------------------------------------------------------------------------- summaries
def summarize(table: QueryTable, ks: tuple[int, ...] = RECALL_KS) -> dict[str, float | int]:
    """The numbers of metrics.json from a per-query table alone.

    Recall@K: per (database run, query run) pair over the queries with a true match, then
    averaged over pairs with equal weight (in-session: one pair, so correct revisits / revisits).
    Recall@1% uses each row's max(round(num_database / 100), 1). Uncertainty metrics pool every
    row; they are given for the native uncertainty (plain keys) and the similarity one
    (`_similarity` suffix). In-session tables with headings add R@1 and AuROC of same-direction
    and reverse revisits (`metrics.direction_split`).
    """
    out: dict[str, float | int] = {
        "num_queries": len(table),
        "num_distinct_queries": int(len(np.unique(
            np.stack([table.query_run, table.query_index], axis=1), axis=0))) if len(table) else 0,
        "num_pairs": int(len(np.unique(table.pair_ids()))),
    }
    matched = table.has_true_match
    pair = table.pair_ids()[matched]
    rank = table.first_correct_rank[matched]
    num_database = table.num_database[matched]
    nan = float("nan")
    # Recall per (database run, query run) pair, then the mean over pairs with equal weight.
    per_pair: dict[str, list[float]] = {}
    order = np.argsort(pair, kind="stable")
    for rows in np.split(order, np.flatnonzero(np.diff(pair[order])) + 1) if len(order) else []:
        for k, value in metrics.recall_at_k(rank[rows], ks).items():
            per_pair.setdefault(f"recall@{k}", []).append(value)
        per_pair.setdefault("recall@1%", []).append(
            metrics.recall_at_one_percent(rank[rows], num_database[rows]))
    for key in [*(f"recall@{k}" for k in ks), "recall@1%"]:
        out[key] = float(np.mean(per_pair[key])) if key in per_pair else nan
    for suffix, u in (("", table.uncertainty), ("_similarity", table.uncertainty_similarity)):
        if len(table) == 0:
            values = dict.fromkeys(("auroc", "auer", "auer_released", "aupr", "fpr@95tpr"), nan)
        else:
            values = metrics.uncertainty_metrics(table.correct, u)
            values["fpr@95tpr"] = values.pop("fpr_at_95tpr")
        for key, value in values.items():
            out[f"{key}{suffix}"] = value
        out[f"recall@100%precision{suffix}"] = (
            metrics.recall_at_precision(table.correct, table.has_true_match, u)
            if len(table) else nan)
        split = metrics.error_type_split(table.correct, table.has_true_match, u)
        split.update(metrics.direction_split(table.correct, table.has_true_match,
                                             table.heading_change_deg, u))
        for key, value in split.items():
            if key.startswith("num_") or (suffix and key.startswith("recall")):
                out[key] = value
            else:
                out[f"{key}{suffix}"] = value
    return out


@dataclass(frozen=True)
class ProtocolOptions:
    """The protocol settings of one evaluation (`ualpr evaluate`'s protocol flags): the largest
    K of Recall@K for both protocols, and the in-session exclusion window, revisit radius and
    database boundary. The radii default to the set's own (`place_radius`)."""

    k: int = 25
    exclude_seconds: float = 90.0
    revisit_m: float | None = None  # in-session: None = the set's radius, else the paper's
    boundary: Boundary = "paper"
    positive_m: float | None = None  # cross-run: recompute positives within this radius

    def __post_init__(self) -> None:
        # checked before any work: a negative or NaN window makes every scan its own match
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 1:
            raise UalprError(f"--k must be an integer >= 1, got {self.k!r}")
        if not (isinstance(self.exclude_seconds, (int, float))
                and np.isfinite(self.exclude_seconds) and self.exclude_seconds >= 0):
            raise UalprError(f"--exclude-seconds must be a finite number >= 0, got "
                             f"{self.exclude_seconds!r}")
        if self.revisit_m is not None and not (
                isinstance(self.revisit_m, (int, float)) and np.isfinite(self.revisit_m)
                and self.revisit_m > 0):
            raise UalprError(f"--revisit-m must be a finite number > 0, got {self.revisit_m!r}")
        if self.boundary not in ("paper", "released"):
            raise UalprError(f"--boundary must be 'paper' or 'released', got {self.boundary!r}")
        if self.positive_m is not None and not (
                isinstance(self.positive_m, (int, float)) and np.isfinite(self.positive_m)
                and self.positive_m > 0):
            raise UalprError(f"--positive-m must be a finite number > 0, got "
                             f"{self.positive_m!r}")

    def place_radius(self, s: CrossRunSet | InSessionSet) -> float:
        """The place radius of this evaluation of `s`: the option where given (`positive_m`
        cross-run, `revisit_m` in-session), else the set's own, else the paper's."""
        if isinstance(s, CrossRunSet):
            given, paper = self.positive_m, PAPER_POSITIVE_M
        else:
            given, paper = self.revisit_m, PAPER_REVISIT_M
        return float(given if given is not None else s.place_radius_m or paper)

    def run(self, s: CrossRunSet | InSessionSet, embeddings: Embeddings, paths: list[str],
            matcher: Matcher | None = None, *, exact_database: bool = False) -> QueryTable:
        """The set's protocol (cross-run or in-session) with these settings and the set's place
        radius (`place_radius`), which every matcher gets with the database positions;
        `exact_database`: match each query against exactly its own database (see
        `evaluate_insession`)."""
        radius = self.place_radius(s)
        if isinstance(s, CrossRunSet):
            if self.positive_m is not None:
                s = with_positives(s, radius)
            return evaluate_cross_run(s, embeddings, paths, matcher, k=self.k,
                                      place_radius_m=radius)
        return evaluate_insession(s, embeddings, paths, matcher, exclude_s=self.exclude_seconds,
                                  revisit_m=radius, boundary=self.boundary, k=self.k,
                                  exact_database=exact_database)
