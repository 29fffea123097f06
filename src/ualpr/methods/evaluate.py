"""`ualpr evaluate --method NAME --runs RUN... --data DIR --out DIR`: a method on benchmark sets.

The method is one more embedding source for the evaluation core: it embeds a set's submaps
(descriptors cached per member checkpoint and set) and its `match` is the protocol's matcher,
so the per-query table carries both the method's own uncertainty and the similarity-based one,
and `metrics.json` gives every metric for both. Outputs are those of `ualpr evaluate` with a
descriptor file (`metrics.json`, `queries.csv`, `config.json`): in DIR for a set named by its
pickles, in `DIR/<set>/` for each set found with `--data`, plus `DIR/summary.json` over them.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ualpr.data.sets import CrossRunSet, InSessionSet, load_cross_run_set, load_insession_set
from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.fileio import write_text_atomic
from ualpr.methods import load_method_config
from ualpr.methods.base import Method

DB_SUFFIX = "_evaluation_database.pickle"
QUERY_SUFFIX = "_evaluation_query.pickle"
EvaluationSet = CrossRunSet | InSessionSet


def add_method_arguments(parser: argparse.ArgumentParser) -> None:
    """The options `ualpr evaluate` gains for methods."""
    g = parser.add_argument_group("an uncertainty method instead of a descriptor file")
    g.add_argument("--method", default=None, metavar="NAME|YAML",
                   help="standard, ppe, stun, dropout, ensemble, or a configs/methods/*.yaml")
    g.add_argument("--runs", nargs="+", type=Path, metavar="RUN_DIR",
                   help="the run folder(s) `ualpr train --method` wrote (ensemble: the members, "
                        "or their parent folder)")
    g.add_argument("--data", type=Path, metavar="DIR",
                   help="evaluate every set of this benchmark folder (or name pickles instead)")
    g.add_argument("--sets", nargs="+", metavar="NAME", help="with --data: only these sets")
    g.add_argument("--cache", type=Path, metavar="DIR",
                   help="descriptor cache (default: OUT/descriptor_cache)")
    g.add_argument("--method-device", default="cpu", help="device for the networks (cpu, cuda)")


def find_benchmark_sets(
    data: str | Path, names: Sequence[str] | None = None,
) -> list[EvaluationSet]:
    """The evaluation sets of a benchmark folder: `<name>_evaluation_database.pickle` with its
    `_query` pickle (cross-run) or alone (in-session); `names` restricts and orders them."""
    data = Path(data)
    if not data.is_dir():
        raise UalprError(f"--data {data}: not a folder")
    found: dict[str, EvaluationSet] = {}
    for db in sorted(data.glob(f"*{DB_SUFFIX}")):
        name = db.name.removesuffix(DB_SUFFIX)
        if names is not None and name not in names:
            continue
        query = db.with_name(f"{name}{QUERY_SUFFIX}")
        found[name] = (load_cross_run_set(db, query, name=name) if query.is_file()
                       else load_insession_set(db, name=name))
    if names is not None:
        missing = [n for n in names if n not in found]
        if missing:
            raise UalprError(f"--data {data}: no evaluation set {missing[0]!r}")
        return [found[n] for n in names]
    if not found:
        raise UalprError(f"--data {data}: no *{DB_SUFFIX} evaluation sets found")
    return list(found.values())


def method_source(
    method: Method, cache_dir: str | Path | None,
) -> Callable[[EvaluationSet], tuple[Embeddings, list[str], Any]]:
    """An embedding source for `ualpr.cli.evaluate`: the method's embeddings and matcher."""

    def source(s: EvaluationSet) -> tuple[Embeddings, list[str], Any]:
        paths = s.paths()
        return method.embed_paths(s.root, paths, cache_dir=cache_dir), paths, method.match

    return source


def _evaluate_one(s: EvaluationSet, method: Method, cache: Path | None, out: Path,
                  args: argparse.Namespace, show: bool = False) -> dict[str, Any]:
    """Embed, run the set's protocol, write A2's three outputs into `out`; the metrics."""
    from ualpr.cli.evaluate import print_summary, run_protocol, write_outputs
    from ualpr.evaluation.protocols import summarize

    emb, paths, matcher = method_source(method, cache)(s)
    table = run_protocol(s, emb, paths, matcher, args)
    summary = summarize(table)
    write_outputs(out, table, summary, _plain(args), s)
    if show:
        print_summary(s, table, summary)
    return json.loads((out / "metrics.json").read_text())


def _plain(args: argparse.Namespace) -> argparse.Namespace:
    """The arguments with lists of paths as strings, for `config.json`."""
    return argparse.Namespace(**{
        k: [str(x) for x in v] if isinstance(v, list) else v for k, v in vars(args).items()
    })


def _arguments(out: str | Path, *, k: int = 25, exclude_seconds: float = 90.0,
               revisit_m: float = 10.0, boundary: str = "paper", **extra: Any,
               ) -> argparse.Namespace:
    """The `ualpr evaluate` arguments a library call stands for (saved as `config.json`)."""
    return argparse.Namespace(command="evaluate", k=k, exclude_seconds=exclude_seconds,
                              revisit_m=revisit_m, boundary=boundary, out=Path(out), **extra)


def evaluate_method_on_sets(
    method: Method, sets: Sequence[EvaluationSet], out: str | Path, *,
    cache_dir: str | Path | None = None, **protocol: Any,
) -> dict[str, dict[str, Any]]:
    """Evaluate a built method on each set; writes `out/<set>/{metrics.json, queries.csv,
    config.json}` and returns {set name: metrics}. `protocol`: k, exclude_seconds, revisit_m,
    boundary, as for `ualpr evaluate`."""
    out = Path(out)
    args = _arguments(out, method=method.name, **protocol)
    cache = Path(cache_dir) if cache_dir else out / "descriptor_cache"
    return {s.name: _evaluate_one(s, method, cache, out / s.name, args) for s in sets}


def evaluate_method_on_folder(
    method_spec: str | Path,
    runs: Sequence[str | Path],
    data: str | Path,
    out: str | Path,
    *,
    sets: Sequence[str] | None = None,
    k: int = 25,
    exclude_seconds: float = 90.0,
    revisit_m: float = 10.0,
    boundary: str = "paper",
    cache_dir: str | Path | None = None,
    device: str = "cpu",
) -> dict[str, dict[str, Any]]:
    """Evaluate method `method_spec` (name or YAML) from its runs on every set in `data`.

    Returns {set name: metrics} and writes `out/<set>/{metrics.json, queries.csv,
    config.json}` and `out/summary.json`.
    """
    args = _arguments(
        out, k=k, exclude_seconds=exclude_seconds, revisit_m=revisit_m, boundary=boundary,
        method=str(method_spec), runs=[Path(r) for r in runs], data=Path(data),
        sets=list(sets) if sets else None, cache=Path(cache_dir) if cache_dir else None,
        method_device=device,
    )
    return _run_on_folder(args)


def _load_method(args: argparse.Namespace) -> Method:
    if not args.runs:
        raise UalprError("--method needs --runs RUN_DIR... (what `ualpr train --method` wrote)")
    config = load_method_config(args.method)
    return config.cls.from_runs(list(args.runs), config.options, device=args.method_device)


def _run_on_folder(args: argparse.Namespace, show: bool = False) -> dict[str, dict[str, Any]]:
    method = _load_method(args)
    out = Path(args.out)
    cache = args.cache or out / "descriptor_cache"
    results = {s.name: _evaluate_one(s, method, cache, out / s.name, args, show)
               for s in find_benchmark_sets(args.data, args.sets)}
    record = {"method": str(args.method), "runs": [str(Path(r).resolve()) for r in args.runs],
              "sets": results}
    write_text_atomic(out / "summary.json", json.dumps(record, indent=2) + "\n")
    return results


def run_evaluate_command(args: argparse.Namespace) -> int:
    """The handler of `ualpr evaluate --method ...` (sets from --data, or from the pickles)."""
    from ualpr.cli.evaluate import load_set

    if args.k < 1:
        raise UalprError(f"--k must be >= 1, got {args.k}")
    if args.descriptors is not None:
        raise UalprError("give either --descriptors or --method, not both")
    if args.data is not None:
        _run_on_folder(args, show=True)
        return 0
    s = load_set(args)
    method = _load_method(args)
    _evaluate_one(s, method, args.cache or Path(args.out) / "descriptor_cache", Path(args.out),
                  args, show=True)
    return 0
