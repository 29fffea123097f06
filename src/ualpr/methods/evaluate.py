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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ualpr.cli.options import device
from ualpr.data.sets import CrossRunSet, InSessionSet, load_cross_run_set, load_insession_set
from ualpr.embeddings import Embeddings
from ualpr.errors import UalprError
from ualpr.evaluation.bootstrap import BootstrapOptions
from ualpr.evaluation.protocols import ProtocolOptions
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
    g.add_argument("--method-device", type=device, default="cpu",
                   help="device for the networks (cpu, cuda)")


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
                  protocol: ProtocolOptions, arguments: Mapping[str, Any],
                  show: bool = False, bootstrap: BootstrapOptions = BootstrapOptions(),
                  ) -> dict[str, Any]:
    """Embed, run the set's protocol, write `ualpr evaluate`'s three outputs into `out`;
    the metrics. `arguments` is what `config.json` records as the command's arguments."""
    from ualpr.cli.evaluate import print_summary, write_outputs
    from ualpr.evaluation.bootstrap import summary_intervals
    from ualpr.evaluation.protocols import summarize

    emb, paths, matcher = method_source(method, cache)(s)
    table = protocol.run(s, emb, paths, matcher)
    summary = {**summarize(table), **summary_intervals(table, bootstrap)}
    write_outputs(out, table, summary, arguments, s)
    if show:
        print_summary(s, table, summary)
    return json.loads((out / "metrics.json").read_text())


def _record(protocol: ProtocolOptions, **arguments: Any) -> dict[str, Any]:
    """The arguments of an evaluation as `config.json` keeps them (paths as strings)."""
    def plain(v: Any) -> Any:
        return [str(x) for x in v] if isinstance(v, list) else v

    return {"command": "evaluate", **asdict(protocol),
            **{k: plain(v) for k, v in arguments.items()}}


def evaluate_method_on_sets(
    method: Method, sets: Sequence[EvaluationSet], out: str | Path, *,
    cache_dir: str | Path | None = None, bootstrap: BootstrapOptions = BootstrapOptions(),
    **protocol: Any,
) -> dict[str, dict[str, Any]]:
    """Evaluate a built method on each set; writes `out/<set>/{metrics.json, queries.csv,
    config.json}` and returns {set name: metrics}. `protocol`: k, exclude_seconds, revisit_m,
    boundary, as for `ualpr evaluate` (`ProtocolOptions`); `bootstrap`: the intervals."""
    out = Path(out)
    options = ProtocolOptions(**protocol)
    arguments = _record(options, method=method.name, out=str(out), **asdict(bootstrap))
    cache = Path(cache_dir) if cache_dir else out / "descriptor_cache"
    return {s.name: _evaluate_one(s, method, cache, out / s.name, options, arguments,
                                  bootstrap=bootstrap)
            for s in sets}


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
    bootstrap: BootstrapOptions = BootstrapOptions(),
) -> dict[str, dict[str, Any]]:
    """Evaluate method `method_spec` (name or YAML) from its runs on every set in `data`.

    Returns {set name: metrics} and writes `out/<set>/{metrics.json, queries.csv,
    config.json}` and `out/summary.json`.
    """
    protocol = ProtocolOptions(k, exclude_seconds, revisit_m, boundary)  # type: ignore[arg-type]
    return _run_on_folder(str(method_spec), [Path(r) for r in runs], Path(data), Path(out),
                          list(sets) if sets else None, protocol,
                          Path(cache_dir) if cache_dir else None, device, bootstrap=bootstrap)


def _load_method(spec: str, runs: Sequence[Path], device: str) -> Method:
    if not runs:
        raise UalprError("--method needs --runs RUN_DIR... (what `ualpr train --method` wrote)")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UalprError(f"--method-device {device}: no CUDA device is available")
    config = load_method_config(spec)
    return config.cls.from_runs(list(runs), config.options, device=device)


def _run_on_folder(spec: str, runs: list[Path], data: Path, out: Path, sets: list[str] | None,
                   protocol: ProtocolOptions, cache: Path | None, device: str,
                   show: bool = False, bootstrap: BootstrapOptions = BootstrapOptions(),
                   ) -> dict[str, dict[str, Any]]:
    method = _load_method(spec, runs, device)
    arguments = _record(protocol, method=spec, runs=runs, data=str(data), sets=sets,
                        out=str(out), cache=None if cache is None else str(cache),
                        method_device=device, **asdict(bootstrap))
    cache = cache or out / "descriptor_cache"
    results = {s.name: _evaluate_one(s, method, cache, out / s.name, protocol, arguments, show,
                                     bootstrap)
               for s in find_benchmark_sets(data, sets)}
    record = {"method": spec, "runs": [str(Path(r).resolve()) for r in runs],
              "sets": results}
    write_text_atomic(out / "summary.json", json.dumps(record, indent=2) + "\n")
    return results


def run_evaluate_command(args: argparse.Namespace) -> int:
    """The handler of `ualpr evaluate --method ...` (sets from --data, or from the pickles)."""
    from ualpr.cli.evaluate import bootstrap_options, load_set, protocol_options

    protocol = protocol_options(args)
    bootstrap = bootstrap_options(args)
    if args.descriptors is not None:
        raise UalprError("give either --descriptors or --method, not both")
    runs = list(args.runs or [])
    if args.data is not None:
        _run_on_folder(str(args.method), runs, args.data, Path(args.out), args.sets, protocol,
                       args.cache, args.method_device, show=True, bootstrap=bootstrap)
        return 0
    s = load_set(args)
    method = _load_method(str(args.method), runs, args.method_device)
    arguments = {k: v for k, v in vars(args).items() if k != "func"}
    _evaluate_one(s, method, args.cache or Path(args.out) / "descriptor_cache", Path(args.out),
                  protocol, _record(protocol, **arguments), show=True, bootstrap=bootstrap)
    return 0
