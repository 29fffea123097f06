"""Evaluating a method: its embeddings and its matcher, through the one evaluation pipeline.

A trained method (`from_runs`) embeds a set's submaps (descriptors cached per member checkpoint
and set) and its `match` ranks and scores them; a descriptor file from another framework gets
a method's matcher alone (`from_descriptors`). Either way the set's protocol, the per-query
table, the metrics, the intervals and the files written are those of
`ualpr.evaluation.pipeline`, so `ualpr evaluate`, the benchmark and the localiser agree.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ualpr.data.sets import EvaluationSet, find_evaluation_sets
from ualpr.errors import DataFormatError
from ualpr.evaluation.bootstrap import BootstrapOptions
from ualpr.evaluation.descriptor_file import (
    align_to_paths,
    check_informative,
    read_descriptor_file,
)
from ualpr.evaluation.pipeline import Evaluation, evaluate, write_evaluation
from ualpr.evaluation.protocols import ProtocolOptions
from ualpr.evaluation.verified import VerifiedMatcher, VerifiedSet
from ualpr.fileio import write_text_atomic
from ualpr.methods import load_method_config
from ualpr.methods.base import Method
from ualpr.methods.runs import checked_runs

Show = Callable[[Evaluation], None]


def load_method(spec: str | Path, runs: Sequence[str | Path], device: str = "cpu",
                options: Mapping[str, Any] | None = None) -> Method:
    """Method `spec` (a name or a method YAML, whose `options:` `options` override) built from
    its run folders."""
    config = load_method_config(spec)
    return config.cls.from_runs(checked_runs(config.cls, runs),
                                {**config.options, **(options or {})}, device=device)


def evaluate_method(method: Method, s: EvaluationSet, *, cache_dir: str | Path | None = None,
                    protocol: ProtocolOptions = ProtocolOptions(),
                    bootstrap: BootstrapOptions = BootstrapOptions(),
                    progress: bool = False, verified: VerifiedSet | None = None,
                    verify_k: int = 10) -> Evaluation:
    """Embed the set's submaps with the method and run the set's protocol with its matcher
    (`progress`: a bar over the embedding, named by the method and the set); `verified`: the
    set's submaps to verify the method's top `verify_k` on (`ualpr.evaluation.verified`), the
    answer being the verified one."""
    paths = s.paths()
    embeddings = method.embed_paths(s.root, paths, cache_dir=cache_dir,
                                    desc=f"{method.name} embeds {s.name}" if progress else None)
    if verified is None:
        return evaluate(s, embeddings, paths, method.match, protocol, bootstrap,
                        exact_database=not method.block_safe,
                        error_probability=method.uncertainty_is_error_probability)
    o = verified.verifier.options
    matcher = VerifiedMatcher(method.match, verified, verify_k, o.neighbours_of_top,
                              o.neighbour_span)
    evaluation = evaluate(s, embeddings.with_ids(), paths, matcher, protocol, bootstrap,
                          exact_database=True)
    evaluation.summary["verify_ms_per_query"] = verified.ms_per_query
    return evaluation


def _record(protocol: ProtocolOptions, bootstrap: BootstrapOptions,
            **arguments: Any) -> dict[str, Any]:
    """The arguments of an evaluation as `config.json` keeps them (paths as strings)."""
    def plain(v: Any) -> Any:
        return [str(x) for x in v] if isinstance(v, (list, tuple)) else v

    return {"command": "evaluate", **asdict(protocol), **asdict(bootstrap),
            **{k: plain(v) for k, v in arguments.items()}}


def evaluate_method_on_sets(
    method: Method, sets: Sequence[EvaluationSet], out: str | Path, *,
    cache_dir: str | Path | None = None, bootstrap: BootstrapOptions = BootstrapOptions(),
    arguments: Mapping[str, Any] | None = None, show: Show | None = None,
    progress: bool = False, protocols: Mapping[str, ProtocolOptions] | None = None,
    bootstraps: Mapping[str, BootstrapOptions] | None = None,
    verified: Mapping[str, VerifiedSet] | None = None, verify_k: int = 10, **protocol: Any,
) -> dict[str, dict[str, Any]]:
    """Evaluate a built method on each set; writes `out/<set>/{metrics.json, queries.csv,
    config.json}` and returns {set name: metrics}. `protocol`: the `ProtocolOptions` fields
    (k, exclude_seconds, revisit_m, boundary, positive_m) of every set, or `protocols` per set
    name; `bootstraps`: a set's own intervals instead of `bootstrap`; `verified`: per set
    name, its submaps to verify the method's answers on; `show` sees every evaluation."""
    out = Path(out)
    default = ProtocolOptions(**protocol)
    cache = Path(cache_dir) if cache_dir else out / "descriptor_cache"
    results = {}
    for s in sets:
        options = (protocols or {}).get(s.name, default)
        intervals = (bootstraps or {}).get(s.name, bootstrap)
        record = _record(options, intervals, **(arguments or {"method": method.name,
                                                               "out": str(out)}))
        evaluation = evaluate_method(method, s, cache_dir=cache, protocol=options,
                                     bootstrap=intervals, progress=progress,
                                     verified=None if verified is None else verified[s.name],
                                     verify_k=verify_k)
        results[s.name] = write_evaluation(out / s.name, evaluation, record)
        if show is not None:
            show(evaluation)
    return results


def evaluate_method_on_folder(
    method_spec: str | Path, runs: Sequence[str | Path], data: str | Path, out: str | Path, *,
    sets: Sequence[str] | None = None, cache_dir: str | Path | None = None,
    device: str = "cpu", protocol: ProtocolOptions = ProtocolOptions(),
    bootstrap: BootstrapOptions = BootstrapOptions(), show: Show | None = None,
    progress: bool = False,
) -> dict[str, dict[str, Any]]:
    """Evaluate method `method_spec` (name or YAML) from its runs on every set in `data` (or
    `sets` of them). Writes `out/<set>/{metrics.json, queries.csv, config.json}` and
    `out/summary.json`; returns {set name: metrics}."""
    out = Path(out)
    method = load_method(method_spec, runs, device)
    found = find_evaluation_sets(data, list(sets) if sets else None)
    arguments = {"method": str(method_spec), "runs": [str(r) for r in runs], "data": str(data),
                 "sets": list(sets) if sets else None, "out": str(out),
                 "cache": None if cache_dir is None else str(cache_dir), "device": device}
    results = evaluate_method_on_sets(method, found, out, cache_dir=cache_dir,
                                      bootstrap=bootstrap, arguments=arguments, show=show,
                                      progress=progress, **asdict(protocol))
    record = {"method": str(method_spec), "runs": [str(Path(r).resolve()) for r in runs],
              "sets": results}
    write_text_atomic(out / "summary.json", json.dumps(record, indent=2) + "\n")
    return results


# --------------------------------------------------------------------------- descriptor files
def descriptor_method(spec: str | Path | None, arrays: Sequence[str], path: Path) -> Method:
    """The matcher for a descriptor file holding `arrays` beside its descriptors: method `spec`
    (default Standard's cosine). A file's `variance` means what a method says it means, so a
    file with one needs `spec` to be a method that reads it."""
    if spec is None:
        if arrays:
            raise DataFormatError(
                f"{path}: holds {', '.join(repr(a) for a in arrays)}; say which method's "
                "uncertainty it is (--method stun: the mean variance; --method ppe: the MLS), "
                "or --method standard to rank by cosine and ignore it")
        spec = "standard"
    config = load_method_config(spec)
    needed = [a for a in config.cls.descriptor_arrays if a not in arrays]
    if needed:
        raise DataFormatError(f"{path}: method {config.name!r} scores descriptors with "
                              f"{', '.join(repr(a) for a in needed)}, which the file lacks")
    return config.cls.from_descriptors(config.options)


def evaluate_descriptor_file(
    path: str | Path, s: EvaluationSet, method_spec: str | Path | None = None, *,
    protocol: ProtocolOptions = ProtocolOptions(),
    bootstrap: BootstrapOptions = BootstrapOptions(),
) -> Evaluation:
    """Descriptors another framework computed (`D.npz`), aligned to the set's paths and scored
    by a method's matcher (`descriptor_method`)."""
    path = Path(path)
    file_paths, embeddings = read_descriptor_file(path)
    arrays = [] if embeddings.variance is None else ["variance"]
    method = descriptor_method(method_spec, arrays, path)
    wanted = s.paths()
    embeddings = align_to_paths(path, file_paths, embeddings, wanted)
    check_informative(path, embeddings)
    return evaluate(s, embeddings, wanted, method.match, protocol, bootstrap,
                    exact_database=not method.block_safe)
