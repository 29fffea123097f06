"""`ualpr evaluate`: score descriptors on a benchmark set and write metrics.json + queries.csv.

    ualpr evaluate --database-pickle DB --query-pickle Q --descriptors D.npz --out DIR [--root R]
    ualpr evaluate --insession-pickle S --descriptors D.npz --out DIR
                   [--exclude-seconds 90 --revisit-m 10 --boundary paper|released]

The handler is three exchangeable steps: load the set(s), get embeddings for their submaps (here
from a descriptor file; a trained method is another source), run the set's protocol. Outputs go
to DIR: `metrics.json`, `queries.csv` (the per-query table every metric comes from) and
`config.json` (the arguments and the ualpr version).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ualpr import __version__
from ualpr.cli.options import seed
from ualpr.data.sets import (
    CrossRunSet,
    InSessionSet,
    check_submap_files,
    load_cross_run_set,
    load_insession_set,
)
from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import DataFormatError, UalprError
from ualpr.evaluation.bootstrap import BootstrapOptions, summary_intervals
from ualpr.evaluation.protocols import Matcher, ProtocolOptions, summarize
from ualpr.evaluation.table import QueryTable
from ualpr.fileio import check_output_dir, remove_stale_temps, write_text_atomic
from ualpr.provenance import code_hash

EvaluationSet = CrossRunSet | InSessionSet


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="evaluate descriptors on a cross-run or in-session benchmark set",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sets = p.add_argument_group("benchmark set (cross-run: both pickles; in-session: one)")
    sets.add_argument("--database-pickle", type=Path, metavar="DB",
                      help="<name>_evaluation_database.pickle of a cross-run set")
    sets.add_argument("--query-pickle", type=Path, metavar="Q",
                      help="<name>_evaluation_query.pickle of the same set")
    sets.add_argument("--insession-pickle", type=Path, metavar="S",
                      help="in-session (MulRan-style) <name>_evaluation_database.pickle")
    sets.add_argument("--root", type=Path, metavar="R",
                      help="dataset root of the pickles' relative paths; when given, every "
                           "submap file is checked to exist (and .bin sizes)")
    src = p.add_argument_group("what to evaluate")
    src.add_argument("--descriptors", type=Path, metavar="D.npz",
                     help="npz with 'paths' (as in the pickles) and 'descriptors' (M, N, L) or "
                          "(N, L) float; optional 'variance' of the same shape")
    proto = p.add_argument_group("protocol")
    proto.add_argument("--k", type=int, default=25, help="largest K of Recall@K (default 25)")
    proto.add_argument("--exclude-seconds", type=float, default=90.0,
                       help="in-session: scans this recent are neither queries nor database")
    proto.add_argument("--revisit-m", type=float, default=10.0,
                       help="in-session: revisit / correct-match radius in metres")
    proto.add_argument("--boundary", choices=("paper", "released"), default="paper",
                       help="in-session database: 'paper' (scans more than 90 s older) or "
                            "'released' (plus the released code's one boundary scan)")
    ci = p.add_argument_group("confidence intervals (paired bootstrap over queries)")
    ci.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                    help="bootstrap resamples for the 95%% intervals; 0: none (default 1000)")
    ci.add_argument("--bootstrap-seed", type=seed, default=0, metavar="S",
                    help="seed of the resamples (default 0)")
    ci.add_argument("--block-seconds", type=float, default=30.0, metavar="S",
                    help="in-session: resample blocks of this many seconds of scans, since "
                         "neighbouring scans are correlated (default 30)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    from ualpr.methods.evaluate import add_method_arguments

    add_method_arguments(p)  # --method NAME --runs RUN... [--data DIR]: a trained method
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    protocol_options(args)  # options and output place first, before anything is loaded
    bootstrap_options(args)
    check_output_dir(args.out)
    if args.cache is not None:
        check_output_dir(args.cache, "--cache")
    remove_stale_temps(args.out)
    if args.method is not None:
        from ualpr.methods.evaluate import run_evaluate_command

        return run_evaluate_command(args)
    if args.descriptors is None:
        raise UalprError("nothing to evaluate: give --descriptors D.npz or --method NAME --runs")
    protocol = protocol_options(args)
    bootstrap = bootstrap_options(args)
    evaluation_set = load_set(args)
    embeddings, paths, matcher = descriptor_source(args.descriptors)(evaluation_set)
    table = protocol.run(evaluation_set, embeddings, paths, matcher)
    summary = {**summarize(table), **summary_intervals(table, bootstrap)}
    write_outputs(args.out, table, summary, vars(args), evaluation_set)
    print_summary(evaluation_set, table, summary)
    return 0


# --------------------------------------------------------------------------- sets
def load_set(args: argparse.Namespace) -> EvaluationSet:
    """The benchmark set named on the command line (exactly one of the two forms)."""
    cross = args.database_pickle is not None or args.query_pickle is not None
    if cross and args.insession_pickle is not None:
        raise UalprError("give either --database-pickle/--query-pickle or --insession-pickle")
    require = args.root is not None
    if cross:
        if args.database_pickle is None or args.query_pickle is None:
            raise UalprError("a cross-run set needs both --database-pickle and --query-pickle")
        s: EvaluationSet = load_cross_run_set(args.database_pickle, args.query_pickle,
                                              root=args.root, require_files=require)
    elif args.insession_pickle is not None:
        s = load_insession_set(args.insession_pickle, root=args.root, require_files=require)
    else:
        raise UalprError("no benchmark set: give --database-pickle and --query-pickle, "
                         "or --insession-pickle")
    if require:
        check_submap_files(s.root, s.paths())
    return s


# --------------------------------------------------------------------------- embeddings
EmbeddingSource = Callable[[EvaluationSet], tuple[Embeddings, list[str], Matcher | None]]


def descriptor_source(path: Path) -> EmbeddingSource:
    """Embeddings read from a descriptor file, aligned to the set's paths."""

    def source(s: EvaluationSet) -> tuple[Embeddings, list[str], Matcher | None]:
        file_paths, emb = read_descriptor_file(path)
        wanted = s.paths()
        emb = align_to_paths(path, file_paths, emb, wanted)
        check_informative(path, emb)
        return emb, wanted, (None if emb.variance is None else variance_matcher)

    return source


def read_descriptor_file(path: Path) -> tuple[list[str], Embeddings]:
    """`paths` and `descriptors` (and `variance`) of a D.npz, validated, never unpickled; every
    array's size is checked from the archive's directory and header before it is read."""
    from ualpr.data.formats import read_npz

    arrays = read_npz(path, {"paths": "US", "descriptors": "f", "variance": "f"})
    held = arrays.pop("__files__").tolist()
    missing = [key for key in ("paths", "descriptors") if key not in arrays]
    if missing:
        raise DataFormatError(f"{path}: lacks array(s) {', '.join(missing)} "
                              f"(holds {', '.join(held) or 'nothing'})")
    names, desc = arrays["paths"], arrays["descriptors"]
    if names.ndim != 1:
        raise DataFormatError(f"{path}: 'paths' must be a 1-D string array, "
                              f"found {names.dtype} {names.shape}")
    file_paths = [p.decode("utf-8", "replace") if isinstance(p, bytes) else str(p)
                  for p in names.tolist()]
    if desc.ndim not in (2, 3):
        raise DataFormatError(f"{path}: 'descriptors' must be float (M, N, L) or (N, L), "
                              f"found {desc.dtype} {desc.shape}")
    desc = desc[None] if desc.ndim == 2 else desc
    if desc.shape[1] != len(file_paths):
        raise DataFormatError(f"{path}: {len(file_paths)} paths but {desc.shape[1]} descriptors")
    if desc.shape[0] == 0 or desc.shape[2] == 0:
        raise DataFormatError(f"{path}: 'descriptors' of shape {desc.shape} hold no values")
    _check_finite(path, "descriptors", desc, file_paths)
    variance = arrays.get("variance")
    if variance is not None:
        variance = variance[None] if variance.ndim == 2 else variance
        if variance.shape != desc.shape:
            raise DataFormatError(f"{path}: 'variance' must be float of the descriptors' shape "
                                  f"{desc.shape}, found {variance.dtype} {variance.shape}")
        _check_finite(path, "variance", variance, file_paths)
        if (variance < 0).any():
            raise DataFormatError(f"{path}: 'variance' holds negative values")
    seen: dict[str, int] = {}
    for p in file_paths:
        seen[p] = seen.get(p, 0) + 1
    dup = next((p for p, n in seen.items() if n > 1), None)
    if dup is not None:
        raise DataFormatError(f"{path}: path {dup!r} appears {seen[dup]} times")
    emb = Embeddings(torch.from_numpy(np.ascontiguousarray(desc, np.float32)),
                     None if variance is None
                     else torch.from_numpy(np.ascontiguousarray(variance, np.float32)))
    return file_paths, emb


def check_informative(path: Path, emb: Embeddings) -> None:
    """Refuse descriptors that cannot rank anything: when, in every member, all the set's
    descriptors are zero or point the same way (constant vectors, one descriptor repeated),
    every cosine similarity ties and R@1 / AuROC come out as meaningless 50%."""
    mean = emb.mean.double()
    for member in mean:
        norms = member.norm(dim=1)
        nonzero = member[norms > 1e-12] / norms[norms > 1e-12, None]
        if len(nonzero) and (nonzero @ nonzero[0]).abs().min() < 1 - 1e-9:
            return
    zero = bool((mean == 0).all())
    raise DataFormatError(
        f"{path}: the descriptors of all {mean.shape[1]} submaps of the set are "
        + ("zero" if zero else "parallel (constant or repeated)")
        + "; every cosine similarity would tie, so no metric would mean anything")


def _check_finite(path: Path, key: str, values: np.ndarray, file_paths: list[str]) -> None:
    bad = ~np.isfinite(values).all(axis=(0, 2))
    if bad.any():
        first = file_paths[int(np.flatnonzero(bad)[0])]
        raise DataFormatError(f"{path}: '{key}' hold NaN or inf for {int(bad.sum())} of "
                              f"{len(file_paths)} clouds, e.g. {first!r}")


def align_to_paths(path: Path, file_paths: list[str], emb: Embeddings,
                   wanted: list[str]) -> Embeddings:
    """The embeddings in the order of `wanted`; every wanted path must be in the file."""
    index = {p: i for i, p in enumerate(file_paths)}
    missing = [p for p in wanted if p not in index]
    if missing:
        raise DataFormatError(
            f"{path}: {len(missing)} of the set's {len(wanted)} submap paths have no descriptor "
            f"(the file holds {len(file_paths)} paths), e.g. {missing[0]!r}"
        )
    return emb.select([index[p] for p in wanted])


def variance_matcher(query: Embeddings, database: Embeddings, k: int) -> Matches:
    """Mean-cosine ranking; native uncertainty = the query's mean variance (STUN's U)."""
    from ualpr.evaluation.retrieval import mean_cosine_match

    if query.variance is None:
        raise ValueError("variance_matcher needs embeddings with a variance")
    found = mean_cosine_match(query, database, k)
    native = query.variance.mean(dim=(0, 2)).to(torch.float64)
    return Matches(found.indices, found.scores, native, found.similarity_uncertainty)


# --------------------------------------------------------------------------- protocol + outputs
def protocol_options(args: argparse.Namespace) -> ProtocolOptions:
    """The protocol flags of the command line."""
    return ProtocolOptions(args.k, args.exclude_seconds, args.revisit_m, args.boundary)


def bootstrap_options(args: argparse.Namespace) -> BootstrapOptions:
    """The interval flags of the command line."""
    return BootstrapOptions(args.bootstrap, args.bootstrap_seed, args.block_seconds)


def _json_value(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None  # undefined metric (e.g. AuROC without errors); JSON has no NaN
    if isinstance(value, (np.integer, np.floating)):
        return _json_value(value.item())
    return value


def write_outputs(out: Path, table: QueryTable, summary: dict, arguments: Mapping[str, Any],
                  s: EvaluationSet) -> None:
    """`queries.csv`, `metrics.json` and `config.json` (the `arguments` that produced them)."""
    out.mkdir(parents=True, exist_ok=True)
    protocol = "cross_run" if isinstance(s, CrossRunSet) else "insession"
    metrics = {"set": s.name, "protocol": protocol,
               **{k: _json_value(v) for k, v in summary.items()}}
    config = {
        "command": "evaluate",
        "ualpr_version": __version__,
        "code": code_hash(),
        "arguments": {k: _json_value(v) for k, v in sorted(arguments.items()) if k != "func"},
    }
    table.to_csv(out / "queries.csv")
    write_text_atomic(out / "config.json", json.dumps(config, indent=2) + "\n")
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")


_SHOWN = ("recall@1", "recall@5", "recall@1%", "auroc", "auer", "auer_released", "aupr",
          "fpr@95tpr")


def print_summary(s: EvaluationSet, table: QueryTable, summary: dict) -> None:
    protocol = "cross-run" if isinstance(s, CrossRunSet) else "in-session"
    print(f"{s.name} ({protocol}): {summary['num_queries']} queries, "
          f"{summary['num_pairs']} pairs, {summary['num_no_match']} without a true match")

    def cell(value: Any) -> str:
        return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) \
            else f"{value:.2f}"

    def interval(key: str) -> str:
        ci = summary.get(f"{key}_ci")
        if ci is None:
            return ""
        return "[n/a]" if any(v is None or math.isnan(v) for v in ci) else \
            f"[{ci[0]:.1f}, {ci[1]:.1f}]"

    level = summary.get("confidence_level")
    ci_head = f"{round(100 * level)}% CI" if level else ""
    print(f"  {'metric':<14}{'native':>10}{ci_head:>15}{'similarity':>12}{ci_head:>15}")
    for key in _SHOWN:
        sim = summary.get(f"{key}_similarity")
        sim_key = f"{key}_similarity"
        print(f"  {key:<14}{cell(summary[key]):>10}{interval(key):>15}"
              f"{'' if sim is None else cell(sim):>12}{interval(sim_key):>15}")
    if level:
        unit = (f"blocks of {summary['bootstrap_block_s']:g} s" if summary.get("bootstrap_block_s")
                else "query submaps")
        print(f"  intervals: paired bootstrap, {summary['bootstrap_resamples']} resamples of "
              f"{summary['bootstrap_units']} {unit}")
